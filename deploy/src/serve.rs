//! `cedm serve`: one policy, many episodes, over stdio, a unix stream socket or UDP on
//! loopback, in the message format of protocol.rs (docs/protocol.md).
//!
//! Each client has its own [`Session`] (a `Policy` over the one shared `Model`): per connection
//! on a unix socket, per peer address on UDP (a bounded table, idle entries expire), the one
//! client on stdio. Bad messages get an ERROR reply and the server keeps serving; a client that
//! goes away takes its session with it.

use std::collections::HashMap;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, bail};
use cedm_models::{CondData, Model};
use cedm_runtime::{Conditioning, Policy, SequenceModel, StepError};

use crate::files::load_model;
use crate::protocol::{self, Code, MAX_MESSAGE, Request, kind};

/// Unix connections served at once; one more is told `Busy` and closed.
const MAX_CONNECTIONS: usize = 64;
/// UDP peers with a live session; a new peer beyond this takes the least recently seen one's.
const MAX_PEERS: usize = 256;

/// `cedm serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The policy .safetensors.
    #[arg(long)]
    policy: PathBuf,
    /// Serve one client on stdin/stdout (length-prefixed messages); exits at end of input.
    #[arg(long, conflicts_with_all = ["udp", "unix"])]
    stdio: bool,
    /// Serve UDP datagrams on this loopback address (one message per datagram).
    #[arg(long, value_name = "127.0.0.1:PORT", conflicts_with = "unix")]
    udp: Option<SocketAddr>,
    /// Serve a unix stream socket at this path (length-prefixed messages).
    #[arg(long, value_name = "PATH")]
    unix: Option<PathBuf>,
    /// Seconds after which a silent UDP peer's episode is dropped.
    #[arg(long, default_value_t = 60)]
    idle_timeout_s: u64,
}

/// One client's episode state and reply buffer.
struct Session<'m> {
    model: &'m Model,
    policy: Policy<'m, Model>,
    obs: Vec<f32>,
    act: Vec<f32>,
    /// Whether RESET has started an episode that has not ended.
    active: bool,
}

impl<'m> Session<'m> {
    fn new(model: &'m Model) -> Self {
        let spec = model.spec();
        Session {
            model,
            policy: model.policy(),
            obs: vec![0.0; spec.state_dim],
            act: vec![0.0; spec.act_dim],
            active: false,
        }
    }

    /// Answer one message into `out`.
    fn handle(&mut self, msg: &[u8], out: &mut Vec<u8>) {
        if let Err((code, text)) = self.answer(msg, out) {
            protocol::error(out, code, &text);
        }
    }

    fn answer(&mut self, msg: &[u8], out: &mut Vec<u8>) -> Result<(), (Code, String)> {
        match protocol::decode(msg)? {
            Request::Hello => self.hello(out),
            Request::Reset { target } => {
                let cond = match (target, self.model.conditioning()) {
                    (None, c) => c,
                    (Some(t), Conditioning::ReturnToGo { scale, .. }) => {
                        Conditioning::ReturnToGo { target: t, scale }
                    }
                    (Some(_), Conditioning::Histogram { .. }) => {
                        return Err((
                            Code::Conditioning,
                            "this policy is histogram-conditioned: RESET it without a target return"
                                .into(),
                        ));
                    }
                };
                self.policy
                    .set_conditioning(cond)
                    .map_err(|e| (Code::Conditioning, e.to_string()))?;
                self.active = true;
                protocol::begin(out, kind::RESET_OK);
            }
            Request::Step { last_reward, obs } => {
                if !self.active {
                    return Err((
                        Code::NoEpisode,
                        "STEP before RESET: send RESET first".into(),
                    ));
                }
                protocol::read_f32s(obs, &mut self.obs, "the observation")?;
                let t = self.policy.t() as u32;
                match self.policy.step(&self.obs, last_reward) {
                    Ok(a) => self.act.copy_from_slice(a),
                    Err(
                        e @ (StepError::TargetExhausted { .. } | StepError::EpisodeOver { .. }),
                    ) => {
                        self.active = false;
                        return Err((Code::EpisodeOver, e.to_string()));
                    }
                    Err(e) => return Err((Code::Refused, e.to_string())),
                }
                protocol::begin(out, kind::ACTION);
                out.extend_from_slice(&t.to_le_bytes());
                self.act
                    .iter()
                    .for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
            }
            Request::Feed { action } => {
                if !self.active {
                    return Err((
                        Code::NoEpisode,
                        "FEED before RESET: send RESET first".into(),
                    ));
                }
                protocol::read_f32s(action, &mut self.act, "the fed action")?;
                self.policy
                    .feed_action(&self.act)
                    .map_err(|e| (Code::Refused, e.to_string()))?;
                protocol::begin(out, kind::FEED_OK);
            }
        }
        Ok(())
    }

    fn hello(&self, out: &mut Vec<u8>) {
        let spec = self.model.spec();
        let (cond, n_bins, target) = match &self.model.common().cond {
            CondData::ReturnToGo { target, .. } => (0u8, 0u32, *target),
            CondData::Histogram { n_bins, .. } => (1, *n_bins as u32, f64::NAN),
        };
        protocol::begin(out, kind::HELLO_OK);
        for v in [
            spec.state_dim,
            spec.act_dim,
            spec.context_len,
            spec.max_ep_len,
        ] {
            out.extend_from_slice(&(v as u32).to_le_bytes());
        }
        out.extend_from_slice(&[cond, 0, 0, 0]);
        out.extend_from_slice(&n_bins.to_le_bytes());
        out.extend_from_slice(&target.to_le_bytes());
        out.extend_from_slice(self.model.config().arch.name().as_bytes());
    }
}

pub fn run(a: &Args) -> Result<()> {
    let model = load_model(&a.policy)?;
    if a.stdio {
        let mut r = io::stdin().lock();
        let mut w = io::stdout().lock();
        serve_stream(&model, &mut r, &mut w).context("serving stdio")?;
        return Ok(());
    }
    if let Some(addr) = a.udp {
        if !addr.ip().is_loopback() {
            bail!(
                "--udp {addr}: serve on a loopback address (127.0.0.1:PORT); the protocol has no authentication"
            );
        }
        if a.idle_timeout_s == 0 {
            bail!("--idle-timeout-s 0: give at least one second");
        }
        return serve_udp(&model, addr, Duration::from_secs(a.idle_timeout_s));
    }
    if let Some(path) = &a.unix {
        return serve_unix(&model, path);
    }
    bail!("choose a transport: --stdio, --udp 127.0.0.1:PORT or --unix PATH")
}

/// Read one length-prefixed message into `buf`. `Ok(false)` at a clean end of input; a prefix
/// over the limit is answered by the caller after its bytes are skipped here.
fn read_frame(r: &mut impl Read, buf: &mut Vec<u8>) -> io::Result<Option<usize>> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        other => other?,
    }
    let n = u32::from_le_bytes(len) as usize;
    if n > MAX_MESSAGE {
        // skip it to stay in step with the stream; the caller answers TooLong
        io::copy(&mut r.take(n as u64), &mut io::sink())?;
        buf.clear();
        return Ok(Some(n));
    }
    buf.resize(n, 0);
    r.read_exact(buf)?;
    Ok(Some(n))
}

fn write_frame(w: &mut impl Write, msg: &[u8]) -> io::Result<()> {
    w.write_all(&(msg.len() as u32).to_le_bytes())?;
    w.write_all(msg)?;
    w.flush()
}

/// Serve one client on a byte stream until it ends: a clean end, or a broken connection.
fn serve_stream(model: &Model, r: &mut impl Read, w: &mut impl Write) -> io::Result<()> {
    let mut session = Session::new(model);
    let (mut msg, mut out) = (Vec::with_capacity(1024), Vec::with_capacity(1024));
    loop {
        let n = match read_frame(r, &mut msg) {
            Ok(Some(n)) => n,
            Ok(None) => return Ok(()),
            Err(e) if gone(&e) => return Ok(()),
            Err(e) => return Err(e),
        };
        if n > MAX_MESSAGE {
            protocol::error(
                &mut out,
                Code::TooLong,
                &format!(
                    "a message of {n} bytes is over the limit of {MAX_MESSAGE}; it was skipped"
                ),
            );
        } else {
            session.handle(&msg, &mut out);
        }
        match write_frame(w, &out) {
            Err(e) if gone(&e) => return Ok(()),
            other => other?,
        }
    }
}

/// The peer went away (mid-episode or not): its session just ends.
fn gone(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::UnexpectedEof
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionAborted
    )
}

fn serve_unix(model: &Model, path: &PathBuf) -> Result<()> {
    if path.exists() {
        bail!(
            "{} exists; remove it (a socket left by a server that was killed) or choose another --unix path",
            path.display()
        );
    }
    let listener =
        UnixListener::bind(path).with_context(|| format!("binding {}", path.display()))?;
    eprintln!("cedm serve: listening on {}", path.display());
    let live = AtomicUsize::new(0);
    std::thread::scope(|s| {
        for conn in listener.incoming() {
            let Ok(mut conn) = conn else { continue };
            if live.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
                live.fetch_sub(1, Ordering::SeqCst);
                let mut out = Vec::new();
                protocol::error(
                    &mut out,
                    Code::Busy,
                    &format!("{MAX_CONNECTIONS} clients are connected; try again later"),
                );
                let _ = write_frame(&mut conn, &out);
                continue;
            }
            let live = &live;
            s.spawn(move || {
                if let Err(e) = serve_connection(model, conn) {
                    eprintln!("cedm serve: a connection ended with {e}");
                }
                live.fetch_sub(1, Ordering::SeqCst);
            });
        }
    });
    Ok(())
}

fn serve_connection(model: &Model, conn: UnixStream) -> io::Result<()> {
    let mut r = io::BufReader::new(conn.try_clone()?);
    let mut w = conn;
    serve_stream(model, &mut r, &mut w)
}

fn serve_udp(model: &Model, addr: SocketAddr, idle: Duration) -> Result<()> {
    let sock = UdpSocket::bind(addr).with_context(|| format!("binding udp {addr}"))?;
    eprintln!(
        "cedm serve: listening on udp {}",
        sock.local_addr().unwrap_or(addr)
    );
    sock.set_read_timeout(Some(Duration::from_secs(1)))?;
    let mut peers: HashMap<SocketAddr, (Session<'_>, Instant)> = HashMap::new();
    // one byte more than the limit, to tell a long datagram from one exactly at it
    let mut buf = vec![0u8; MAX_MESSAGE + 1];
    let mut out = Vec::with_capacity(1024);
    let mut swept = Instant::now();
    loop {
        // at most once a second, busy or not: drop the peers silent for longer than `idle`
        let now = Instant::now();
        if now.duration_since(swept) >= Duration::from_secs(1) {
            peers.retain(|_, (_, seen)| now.duration_since(*seen) < idle);
            swept = now;
        }
        let (n, peer) = match sock.recv_from(&mut buf) {
            Ok(x) => x,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            // on Linux a previous reply to a closed port can surface here; the server goes on
            Err(_) => continue,
        };
        let msg = &buf[..n];
        if !peers.contains_key(&peer) && peers.len() >= MAX_PEERS {
            let oldest = peers.iter().min_by_key(|(_, (_, t))| *t).map(|(a, _)| *a);
            if let Some(o) = oldest {
                peers.remove(&o);
            }
        }
        let (session, seen) = peers
            .entry(peer)
            .or_insert_with(|| (Session::new(model), Instant::now()));
        *seen = Instant::now();
        session.handle(msg, &mut out);
        let _ = sock.send_to(&out, peer);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_frames_skip_a_long_message_and_stay_in_step() {
        let mut input = Vec::new();
        input.extend_from_slice(&((MAX_MESSAGE + 10) as u32).to_le_bytes());
        input.extend(std::iter::repeat_n(7u8, MAX_MESSAGE + 10));
        input.extend_from_slice(&4u32.to_le_bytes());
        input.extend_from_slice(&[1, 1, 0, 0]);
        let mut r = &input[..];
        let mut buf = Vec::new();
        assert_eq!(
            read_frame(&mut r, &mut buf).unwrap(),
            Some(MAX_MESSAGE + 10)
        );
        assert_eq!(read_frame(&mut r, &mut buf).unwrap(), Some(4));
        assert_eq!(buf, [1, 1, 0, 0]);
        assert_eq!(read_frame(&mut r, &mut buf).unwrap(), None);
    }
}
