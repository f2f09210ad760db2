//! `cedm serve`: one policy, many episodes, over stdio, a unix stream socket or UDP on
//! loopback, in the message format of protocol.rs (docs/protocol.md).
//!
//! Each client has its own [`Session`] (a `Policy` over the one shared `Model`): per connection
//! on a unix socket, per peer address (IP and port) on UDP (a bounded table, idle entries
//! expire), the one client on stdio. Bad messages get an ERROR reply and the server keeps
//! serving; a client that goes away takes its session with it. `--unix` stops on SIGINT or
//! SIGTERM: it answers what its clients have sent, then removes its socket.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, UdpSocket};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, bail};
use cedm_models::{CondData, Model};
use cedm_runtime::{Conditioning, Policy, SequenceModel, StepError};

use crate::files::load_model;
use crate::interrupt;
use crate::protocol::{self, Code, MAX_MESSAGE, Request, kind};

/// Unix connections served at once; one more is told `Busy` and closed.
const MAX_CONNECTIONS: usize = 64;
/// UDP peers with a live session; a new peer beyond this takes the least recently seen one's.
const MAX_PEERS: usize = 256;
/// UDP socket buffer bytes per peer of the table: room for a few requests of every peer at
/// once (a datagram of a STEP costs the kernel about 1 KiB on loopback, headers and slack
/// included), so a burst of the whole table is queued, not dropped.
const UDP_BUFFER_PER_PEER: usize = 4 * 1024;
/// Departed UDP peers remembered, so that a peer whose session expired or was evicted is told
/// which instead of "STEP before RESET".
const MAX_GONE: usize = 4 * MAX_PEERS;
/// A stream length prefix above this is no message at all (the largest a policy needs is under
/// 300 bytes): the stream is out of step, and the connection is closed after the `too_long`.
const OUT_OF_STEP: usize = 1 << 20;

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

/// Why a session has no episode to STEP or FEED: what `no_episode` says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum NoEpisode {
    /// No RESET yet.
    Fresh,
    /// The episode reached its end (`episode_over` was answered).
    Ended,
    /// UDP: this peer's previous session was dropped after this long without a message.
    Expired(Duration),
    /// UDP: this peer's previous session was taken by a new peer when the table was full.
    Evicted,
}

impl NoEpisode {
    fn text(self, what: &str) -> String {
        match self {
            NoEpisode::Fresh => format!("{what} before RESET: send RESET first"),
            NoEpisode::Ended => {
                format!("{what} after the episode ended (episode_over): send RESET for a new one")
            }
            NoEpisode::Expired(idle) => format!(
                "{what} on a new session: this peer's session expired after {} s without a \
                 message (--idle-timeout-s) and its episode was dropped; send RESET",
                idle.as_secs()
            ),
            NoEpisode::Evicted => format!(
                "{what} on a new session: this peer's session was evicted, {MAX_PEERS} peers \
                 were live and a new one came; send RESET (or use fewer peers at once)"
            ),
        }
    }
}

/// One client's episode state.
struct Session<'m> {
    model: &'m Model,
    policy: Policy<'m, Model>,
    obs: Vec<f32>,
    act: Vec<f32>,
    /// `None` while a RESET's episode goes on; otherwise why there is none.
    no_episode: Option<NoEpisode>,
}

impl<'m> Session<'m> {
    fn new(model: &'m Model, why: NoEpisode) -> Self {
        let spec = model.spec();
        Session {
            model,
            policy: model.policy(),
            obs: vec![0.0; spec.state_dim],
            act: vec![0.0; spec.act_dim],
            no_episode: Some(why),
        }
    }

    /// Answer one message into `out`; the reply carries the request's id.
    fn handle(&mut self, msg: &[u8], out: &mut Vec<u8>) {
        if let Err((code, text)) = self.answer(msg, out) {
            protocol::error(out, code, &text);
        }
        protocol::set_id(out, protocol::request_id(msg));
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
                self.no_episode = None;
                protocol::begin(out, kind::RESET_OK);
            }
            Request::Step { last_reward, obs } => {
                if let Some(why) = self.no_episode {
                    return Err((Code::NoEpisode, why.text("STEP")));
                }
                protocol::read_f32s(obs, &mut self.obs, "the observation")?;
                let t = self.policy.t() as u32;
                match self.policy.step(&self.obs, last_reward) {
                    Ok(a) => self.act.copy_from_slice(a),
                    // a model fault ends the episode as its end does: that step is in the
                    // window (runtime's `Policy::step`)
                    Err(
                        e @ (StepError::TargetExhausted { .. }
                        | StepError::EpisodeOver { .. }
                        | StepError::ModelOutput { .. }
                        | StepError::AfterModelFault),
                    ) => {
                        self.no_episode = Some(NoEpisode::Ended);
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
                if let Some(why) = self.no_episode {
                    return Err((Code::NoEpisode, why.text("FEED")));
                }
                protocol::read_f32s(action, &mut self.act, "the fed action")?;
                // the runtime's rule, as the C ABI's: a value outside [-1, 1] is refused there
                self.policy.feed_action(&self.act).map_err(|e| match e {
                    StepError::EpisodeEnded => (Code::NoEpisode, e.to_string()),
                    e => (Code::Refused, e.to_string()),
                })?;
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
        // every reply goes to stdout: refused before serving into nothing
        crate::out::stdout_is_open()?;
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

/// The next frame of a stream.
#[derive(Debug, PartialEq, Eq)]
enum Frame {
    /// A message, now in the buffer.
    Message,
    /// A length over [`MAX_MESSAGE`]: its bytes are still in the stream, so that the caller
    /// answers before it skips them (or closes, past [`OUT_OF_STEP`]).
    TooLong(usize),
}

/// Read one length-prefixed message into `buf`; `None` at a clean end of input (between
/// frames). An input that ends inside a frame (in its length prefix or its bytes) is an error of
/// kind `InvalidData` that says where, not a clean end: the last message went unanswered.
fn read_frame(r: &mut impl Read, buf: &mut Vec<u8>) -> io::Result<Option<Frame>> {
    let mut len = [0u8; 4];
    match fill(r, &mut len)? {
        0 => return Ok(None),
        4 => {}
        k => {
            return Err(mid_frame(format!(
                "after {k} of the 4 bytes of a length prefix"
            )));
        }
    }
    let n = u32::from_le_bytes(len) as usize;
    if n > MAX_MESSAGE {
        return Ok(Some(Frame::TooLong(n)));
    }
    buf.resize(n, 0);
    let k = fill(r, buf)?;
    if k < n {
        return Err(mid_frame(format!(
            "after {k} of the {n} bytes its length prefix announced"
        )));
    }
    Ok(Some(Frame::Message))
}

/// Read into `buf` until it is full or the input ends; the bytes read.
fn fill(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut k = 0;
    while k < buf.len() {
        match r.read(&mut buf[k..]) {
            Ok(0) => break,
            Ok(n) => k += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(k)
}

/// The error of an input that ended inside a frame, `where_` in it.
fn mid_frame(where_: String) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidData,
        format!(
            "the input ended mid-frame, {where_}: that message was not answered; send whole \
             frames (a 4-byte little-endian length, then that many bytes; docs/protocol.md)"
        ),
    )
}

/// Skip the `n` bytes of a message too long to read, to stay in step with the stream.
fn skip(r: &mut impl Read, n: usize) -> io::Result<()> {
    let skipped = io::copy(&mut r.take(n as u64), &mut io::sink())?;
    if skipped < n as u64 {
        return Err(mid_frame(format!(
            "after {skipped} of the {n} bytes of a message over the limit"
        )));
    }
    Ok(())
}

fn write_frame(w: &mut impl Write, msg: &[u8]) -> io::Result<()> {
    w.write_all(&(msg.len() as u32).to_le_bytes())?;
    w.write_all(msg)?;
    w.flush()
}

/// Serve one client on a byte stream until it ends: a clean end, or a broken connection.
fn serve_stream(model: &Model, r: &mut impl Read, w: &mut impl Write) -> io::Result<()> {
    let mut session = Session::new(model, NoEpisode::Fresh);
    let (mut msg, mut out) = (Vec::with_capacity(1024), Vec::with_capacity(1024));
    loop {
        let frame = match read_frame(r, &mut msg) {
            Ok(Some(f)) => f,
            Ok(None) => return Ok(()),
            Err(e) if gone(&e) => return Ok(()),
            Err(e) => return Err(e),
        };
        let too_long = match frame {
            Frame::Message => {
                session.handle(&msg, &mut out);
                None
            }
            Frame::TooLong(n) if n > OUT_OF_STEP => {
                let text = format!(
                    "a length prefix of {n} bytes is no message (the limit is {MAX_MESSAGE}): \
                     the stream is out of step (a missing or doubled length prefix?), so the \
                     connection is closed; reconnect and frame each message once"
                );
                protocol::error(&mut out, Code::TooLong, &text);
                let _ = write_frame(w, &out);
                return Err(io::Error::new(io::ErrorKind::InvalidData, text));
            }
            Frame::TooLong(n) => {
                let text = format!(
                    "a message of {n} bytes is over the limit of {MAX_MESSAGE}; its bytes are \
                     skipped"
                );
                protocol::error(&mut out, Code::TooLong, &text);
                Some(n)
            }
        };
        // answered before a long message's bytes are skipped: the client need not send them all
        match write_frame(w, &out) {
            Err(e) if gone(&e) => return Ok(()),
            other => other?,
        }
        if let Some(n) = too_long {
            match skip(r, n) {
                Err(e) if gone(&e) => return Ok(()),
                other => other?,
            }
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

/// Whether `--unix PATH` may be bound: nothing there. Else what is there, told apart, since
/// only one of them may be removed: a regular file or a folder is the user's (never suggested
/// for deletion); a socket a server answers on is in use; only a socket nothing listens on (left
/// by a server that was killed) is suggested for removal.
fn unix_path_is_free(path: &Path) -> Result<()> {
    use std::os::unix::fs::FileTypeExt;
    let p = path.display();
    let meta = match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => bail!("cannot look at --unix {p} ({e}); choose another --unix path"),
        Ok(m) => m,
    };
    let kind = meta.file_type();
    if kind.is_dir() {
        bail!(
            "--unix {p} is a folder; give the path of a socket to create, such as {}",
            path.join("cedm.sock").display()
        );
    }
    if !kind.is_socket() {
        bail!(
            "--unix {p} is a file, not a socket; choose a path where nothing is, such as {p}.sock"
        );
    }
    match UnixStream::connect(path) {
        Ok(_) => {
            bail!("a server is listening on --unix {p}; stop it, or choose another --unix path")
        }
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => bail!(
            "--unix {p} is a socket nothing listens on (left by a server that was killed); \
             remove it (rm {p}) or choose another --unix path"
        ),
        Err(e) => bail!(
            "--unix {p} is a socket this process cannot connect to ({e}); choose another \
             --unix path"
        ),
    }
}

fn serve_unix(model: &Model, path: &Path) -> Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    unix_path_is_free(path)?;
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])
        .context("installing the SIGINT and SIGTERM handlers")?;
    let listener =
        UnixListener::bind(path).with_context(|| format!("binding {}", path.display()))?;
    eprintln!("cedm serve: listening on {}", path.display());
    let (stop, live) = (AtomicBool::new(false), AtomicUsize::new(0));
    // a second handle on each live connection, to stop its reading at a signal
    let conns: Mutex<HashMap<u64, UnixStream>> = Mutex::new(HashMap::new());
    std::thread::scope(|s| {
        let handle = signals.handle();
        let stop = &stop;
        s.spawn(move || {
            let mut seen = 0;
            for sig in signals.forever() {
                seen += 1;
                if seen == 1 {
                    eprintln!(
                        "cedm serve: signal {sig}: answering what was sent, then stopping \
                         (again to stop at once)"
                    );
                    stop.store(true, Ordering::SeqCst);
                    // wake the accept below with a connection of its own
                    let _ = UnixStream::connect(path);
                } else {
                    let _ = std::fs::remove_file(path);
                    std::process::exit(128 + sig);
                }
            }
        });
        let mut next = 0u64;
        for conn in listener.incoming() {
            if stop.load(Ordering::SeqCst) {
                break;
            }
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
            let id = next;
            next += 1;
            if let Ok(c) = conn.try_clone() {
                lock(&conns).insert(id, c);
            }
            let (live, conns) = (&live, &conns);
            s.spawn(move || {
                if let Err(e) = serve_connection(model, conn) {
                    eprintln!("cedm serve: a connection ended: {e}");
                }
                lock(conns).remove(&id);
                live.fetch_sub(1, Ordering::SeqCst);
            });
        }
        // stopping: no more reading, so each connection answers the requests already sent
        // (still queued on its socket), then reads its end and returns
        for c in lock(&conns).values() {
            let _ = c.shutdown(Shutdown::Read);
        }
        handle.close();
    });
    drop(listener);
    std::fs::remove_file(path).with_context(|| format!("removing {}", path.display()))?;
    eprintln!("cedm serve: stopped; removed {}", path.display());
    Ok(())
}

/// The guard of `m`; a connection thread that panicked leaves the map usable.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn serve_connection(model: &Model, conn: UnixStream) -> io::Result<()> {
    let mut r = io::BufReader::new(conn.try_clone()?);
    let mut w = conn;
    serve_stream(model, &mut r, &mut w)
}

/// One UDP peer: its session, when it was last heard, and its last reply (sent again, without
/// running the request twice, when a retry repeats the request's id).
struct Peer<'m> {
    session: Session<'m>,
    seen: Instant,
    id: u16,
    reply: Vec<u8>,
}

/// Remember why peer `a` lost its session, forgetting the oldest departure past [`MAX_GONE`].
fn depart(
    gone: &mut HashMap<SocketAddr, (NoEpisode, Instant)>,
    a: SocketAddr,
    why: NoEpisode,
    now: Instant,
) {
    if gone.len() >= MAX_GONE
        && let Some(oldest) = gone.iter().min_by_key(|(_, (_, t))| *t).map(|(a, _)| *a)
    {
        gone.remove(&oldest);
    }
    gone.insert(a, (why, now));
}

/// A UDP socket on `addr` with buffers for a burst of the whole peer table.
fn udp_socket(addr: SocketAddr) -> Result<UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let sock = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))
        .context("making a UDP socket")?;
    let want = MAX_PEERS * UDP_BUFFER_PER_PEER;
    // the kernel caps a request at net.core.rmem_max / wmem_max; what it granted is read back
    let _ = sock.set_recv_buffer_size(want);
    let _ = sock.set_send_buffer_size(want);
    sock.bind(&addr.into())
        .with_context(|| format!("binding udp {addr}"))?;
    let got = sock.recv_buffer_size().unwrap_or(0);
    if got < want {
        eprintln!(
            "cedm serve: note: the UDP receive buffer is {got} bytes, below the {want} that a \
             burst of {MAX_PEERS} peers needs, so such a burst may drop requests (clients retry); \
             raise it with `sysctl -w net.core.rmem_max={want}`"
        );
    }
    Ok(sock.into())
}

/// Serve datagrams until SIGINT or SIGTERM: then the datagrams already received are answered
/// (those the socket holds), and the server stops, as the unix one does; a second signal stops
/// it at once.
fn serve_udp(model: &Model, addr: SocketAddr, idle: Duration) -> Result<()> {
    interrupt::watch()?;
    let sock = udp_socket(addr)?;
    eprintln!(
        "cedm serve: listening on udp {}",
        sock.local_addr().unwrap_or(addr)
    );
    sock.set_read_timeout(Some(Duration::from_secs(1)))?;
    // keyed by address and port: two clients on one host are two sessions
    let mut peers: HashMap<SocketAddr, Peer<'_>> = HashMap::new();
    // why the peers that lost their session lost it, for their next STEP or FEED
    let mut gone: HashMap<SocketAddr, (NoEpisode, Instant)> = HashMap::new();
    // any datagram fits (the largest UDP payload is 65,507 bytes): a long one's length is known
    let mut buf = vec![0u8; 1 << 16];
    let mut swept = Instant::now();
    let mut stopping = false;
    loop {
        if interrupt::requested() && !stopping {
            eprintln!(
                "cedm serve: signal: answering the datagrams already received, then stopping \
                 (again to stop at once)"
            );
            stopping = true;
            // what is queued is there at once; the first wait with nothing means it is answered
            sock.set_read_timeout(Some(Duration::from_millis(20)))?;
        }
        // at most once a second, busy or not: drop the peers silent for longer than `idle`
        let now = Instant::now();
        if now.duration_since(swept) >= Duration::from_secs(1) {
            peers.retain(|a, p| {
                let keep = now.duration_since(p.seen) < idle;
                if !keep {
                    depart(&mut gone, *a, NoEpisode::Expired(idle), now);
                }
                keep
            });
            swept = now;
        }
        let (n, peer) = match sock.recv_from(&mut buf) {
            Ok(x) => x,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                if stopping {
                    break;
                }
                continue;
            }
            // on Linux a previous reply to a closed port can surface here; the server goes on
            Err(_) => continue,
        };
        let msg = &buf[..n];
        let now = Instant::now();
        if !peers.contains_key(&peer) && peers.len() >= MAX_PEERS {
            let oldest = peers.iter().min_by_key(|(_, p)| p.seen).map(|(a, _)| *a);
            if let Some(o) = oldest {
                peers.remove(&o);
                depart(&mut gone, o, NoEpisode::Evicted, now);
            }
        }
        let p = match peers.entry(peer) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(e) => {
                let why = gone.remove(&peer).map_or(NoEpisode::Fresh, |(w, _)| w);
                e.insert(Peer {
                    session: Session::new(model, why),
                    seen: now,
                    id: 0,
                    reply: Vec::with_capacity(1024),
                })
            }
        };
        p.seen = now;
        // a retry (the id of the request last answered, not 0) gets that reply again
        let id = protocol::request_id(msg);
        if id == 0 || id != p.id || p.reply.is_empty() {
            p.session.handle(msg, &mut p.reply);
            p.id = id;
        }
        let _ = sock.send_to(&p.reply, peer);
    }
    eprintln!("cedm serve: stopped");
    Ok(())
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
        // the long one is reported before its bytes are read, then skipped
        assert_eq!(
            read_frame(&mut r, &mut buf).unwrap(),
            Some(Frame::TooLong(MAX_MESSAGE + 10))
        );
        skip(&mut r, MAX_MESSAGE + 10).unwrap();
        assert_eq!(read_frame(&mut r, &mut buf).unwrap(), Some(Frame::Message));
        assert_eq!(buf, [1, 1, 0, 0]);
        assert_eq!(read_frame(&mut r, &mut buf).unwrap(), None);
    }

    /// An end inside a frame is an error that says where; an end between frames is clean.
    #[test]
    fn an_end_mid_frame_is_no_clean_end() {
        let mut buf = Vec::new();
        for (input, says) in [
            (&[3u8][..], "after 1 of the 4 bytes of a length prefix"),
            (&[8, 0, 0, 0, 1, 2, 3][..], "after 3 of the 8 bytes"),
        ] {
            let e = read_frame(&mut &input[..], &mut buf).expect_err("mid-frame");
            assert_eq!(e.kind(), io::ErrorKind::InvalidData);
            assert!(e.to_string().contains(says), "{e}");
            assert!(!gone(&e), "not a peer that went away: {e}");
        }
        assert_eq!(read_frame(&mut &[][..], &mut buf).ok(), Some(None));
    }

    /// A frame of exactly `MAX_MESSAGE` bytes is read; one byte more is too long.
    #[test]
    fn the_limit_itself_is_a_message() {
        for (n, want) in [
            (MAX_MESSAGE, Frame::Message),
            (MAX_MESSAGE + 1, Frame::TooLong(MAX_MESSAGE + 1)),
        ] {
            let mut input = (n as u32).to_le_bytes().to_vec();
            input.resize(4 + n, 0);
            let mut buf = Vec::new();
            assert_eq!(read_frame(&mut &input[..], &mut buf).unwrap(), Some(want));
        }
    }
}
