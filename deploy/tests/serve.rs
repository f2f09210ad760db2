//! `cedm serve` end to end from Rust: over stdio, replies to good and bad messages, and the
//! served actions of a recorded episode equal `cedm replay --feed own` (the server sees
//! observations and rewards only, so its context holds its own actions); over UDP, one session
//! per peer address and port, the length limit, retries and why a peer has no episode. More
//! transports and the Python client: exporter/tests/test_serve.py.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Duration;

/// The documented limit on a message, header included (docs/protocol.md): held here, not read
/// from the code, so a changed limit or comparison fails.
const LIMIT: usize = 16 * 1024;

fn zoo(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo")
        .join(name)
        .display()
        .to_string()
}

struct Server {
    child: Child,
    stdin: Option<ChildStdin>,
    stdout: ChildStdout,
}

impl Server {
    fn start() -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_cedm"))
            .args([
                "serve",
                "--policy",
                &zoo("dt-hopper-demo.f16.safetensors"),
                "--stdio",
            ])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("cedm serve starts");
        // a watchdog, so a server that stops answering fails the test instead of hanging it
        let pid = child.id().to_string();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(120));
            let _ = Command::new("kill").arg(&pid).status();
        });
        Server {
            stdin: child.stdin.take(),
            stdout: child.stdout.take().expect("stdout"),
            child,
        }
    }

    /// Send one message (framed here) and return the reply's kind and payload.
    fn ask(&mut self, msg: &[u8]) -> (u8, Vec<u8>) {
        self.send(&(msg.len() as u32).to_le_bytes());
        self.send(msg);
        self.reply()
    }

    fn send(&mut self, bytes: &[u8]) {
        let w = self.stdin.as_mut().expect("stdin open");
        w.write_all(bytes).expect("write");
        w.flush().expect("flush");
    }

    /// The next reply's kind and payload.
    fn reply(&mut self) -> (u8, Vec<u8>) {
        let mut len = [0u8; 4];
        self.stdout.read_exact(&mut len).expect("a reply");
        let mut reply = vec![0u8; u32::from_le_bytes(len) as usize];
        self.stdout
            .read_exact(&mut reply)
            .expect("the reply's bytes");
        assert!(reply.len() >= 4 && reply[0] == 1, "{reply:?}");
        (reply[1], reply[4..].to_vec())
    }

    /// The error code of an ERROR reply to `msg`.
    fn error_code(&mut self, msg: &[u8]) -> u16 {
        self.error(msg).0
    }

    /// The error code and text of an ERROR reply to `msg`.
    fn error(&mut self, msg: &[u8]) -> (u16, String) {
        let reply = self.ask(msg);
        error_of(reply)
    }
}

/// The code and text of an ERROR reply's (kind, payload).
fn error_of((kind, p): (u8, Vec<u8>)) -> (u16, String) {
    assert_eq!(kind, 0xFF, "expected an error reply, got kind {kind:#x}");
    assert!(p.len() > 2, "the error has a text");
    (
        u16::from_le_bytes([p[0], p[1]]),
        String::from_utf8_lossy(&p[2..]).into_owned(),
    )
}

fn msg(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut m = vec![1, kind, 0, 0];
    m.extend_from_slice(payload);
    m
}

fn feed(action: &[f32]) -> Vec<u8> {
    let p: Vec<u8> = action.iter().flat_map(|v| v.to_le_bytes()).collect();
    msg(4, &p)
}

fn step(obs: &[f32], last_reward: f64) -> Vec<u8> {
    let mut p = last_reward.to_le_bytes().to_vec();
    obs.iter()
        .for_each(|v| p.extend_from_slice(&v.to_le_bytes()));
    msg(3, &p)
}

#[test]
fn stdio_answers_bad_messages_and_serves_the_replay_actions() {
    let traj = cedm_tests::read_arrays(
        &std::fs::read(zoo("hopper-demo.trajectory.safetensors")).expect("trajectory"),
    );
    let (obs, _) = &traj["observations"];
    let (rewards, _) = &traj["rewards"];
    let steps = rewards.len().min(200);
    let mut s = Server::start();

    let (kind, hello) = s.ask(&msg(1, &[]));
    assert_eq!(kind, 0x81);
    let dim = |i: usize| u32::from_le_bytes(hello[4 * i..4 * i + 4].try_into().expect("u32"));
    assert_eq!((dim(0), dim(1)), (11, 3));

    assert_eq!(s.error_code(&[1, 1]), 1, "short");
    assert_eq!(s.error_code(&[]), 1, "empty");
    assert_eq!(s.error_code(&[7, 1, 0, 0]), 2, "version");
    assert_eq!(s.error_code(&msg(0x55, &[])), 3, "kind");
    assert_eq!(s.error_code(&msg(1, &[0])), 4, "HELLO with a payload");
    assert_eq!(s.error_code(&step(&obs[..11], 0.0)), 6, "step before reset");
    let (code, text) = s.error(&feed(&[0.0; 3]));
    assert_eq!(
        (code, text.as_str()),
        (6, "FEED before RESET: send RESET first")
    );
    assert_eq!(s.ask(&msg(2, &[])).0, 0x82);
    assert_eq!(s.error_code(&step(&obs[..10], 0.0)), 4, "short observation");
    assert_eq!(s.error_code(&step(&obs[..12], 0.0)), 4, "long observation");
    assert_eq!(s.error_code(&msg(3, &[0; 20_000])), 5, "too long");
    // the limit itself is a message (of the wrong length for a STEP); one byte more is not
    assert_eq!(s.error_code(&msg(3, &[0; LIMIT - 4])), 4, "at the limit");
    let (code, text) = s.error(&msg(3, &[0; LIMIT - 3]));
    assert_eq!(code, 5, "one byte over: {text}");
    assert!(text.contains(&format!("{} bytes", LIMIT + 1)), "{text}");
    let mut nan = obs[..11].to_vec();
    nan[4] = f32::NAN;
    assert_eq!(s.error_code(&step(&nan, 0.0)), 7, "non-finite");

    // after all that, the episode is untouched: step 0 is still step 0
    let mut served = Vec::new();
    for t in 0..steps {
        if t == 1 {
            // a fed action far outside the tanh range is refused where it is fed, named,
            // and the context keeps the served action
            let (code, text) = s.error(&feed(&[0.0, 3e38, 0.0]));
            assert_eq!(code, 7, "{text}");
            assert!(
                text.contains(
                    "action[1] = 300000000000000000000000000000000000000 is outside [-1, 1]"
                ),
                "{text}"
            );
        }
        let r = if t == 0 { 0.0 } else { rewards[t - 1] as f64 };
        let (kind, p) = s.ask(&step(&obs[t * 11..(t + 1) * 11], r));
        assert_eq!(kind, 0x83);
        assert_eq!(
            u32::from_le_bytes(p[..4].try_into().expect("t")) as usize,
            t
        );
        served.extend(
            p[4..]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("f32"))),
        );
    }
    let (ok, out, err) = cedm_tests::run(
        env!("CARGO_BIN_EXE_cedm"),
        &[
            "replay",
            "--policy",
            &zoo("dt-hopper-demo.f16.safetensors"),
            "--trajectory",
            &zoo("hopper-demo.trajectory.safetensors"),
            "--feed",
            "own",
            "--json",
        ],
    );
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let want: Vec<f32> = v["actions"].as_array().expect("rows")[..steps]
        .iter()
        .flat_map(|r| {
            r.as_array()
                .expect("row")
                .iter()
                .map(|x| x.as_f64().expect("f") as f32)
        })
        .collect();
    assert_eq!(served, want);

    drop(s.stdin.take()); // end of input: the server exits cleanly
    assert!(s.child.wait().expect("exit").success());
}

/// A stream length over the limit is answered at once, before its bytes are sent (the server
/// used to read them all first: 4 GiB for 0xFFFFFFFF); the bytes are then skipped and the
/// session goes on. A length no message can have closes the stream, said in the reply.
#[test]
fn stdio_answers_a_long_length_before_its_bytes_and_closes_on_an_absurd_one() {
    let mut s = Server::start();
    s.send(&20_000u32.to_le_bytes());
    let (code, text) = error_of(s.reply());
    assert_eq!(code, 5, "{text}");
    s.send(&[7; 20_000]);
    assert_eq!(s.ask(&msg(1, &[])).0, 0x81, "in step after the skip");
    // the reply's id is the request's
    let w = s.stdin.as_mut().expect("stdin");
    w.write_all(&4u32.to_le_bytes()).expect("write");
    w.write_all(&[1, 2, 0x34, 0x12]).expect("write");
    w.flush().expect("flush");
    let mut reply = [0u8; 8];
    s.stdout.read_exact(&mut reply).expect("the RESET_OK");
    assert_eq!(reply, [4, 0, 0, 0, 1, 0x82, 0x34, 0x12]);

    s.send(&u32::MAX.to_le_bytes());
    let (code, text) = error_of(s.reply());
    assert_eq!(code, 5, "{text}");
    assert!(text.contains("out of step"), "{text}");
    assert!(
        !s.child.wait().expect("exit").success(),
        "the stream was closed"
    );
}

/// An episode that ran out says so to the next STEP and FEED, which are refused until a RESET.
#[test]
fn after_the_episode_ended_step_and_feed_are_told_so_until_reset() {
    let mut s = Server::start();
    let (_, hello) = s.ask(&msg(1, &[]));
    let max_ep_len = u32::from_le_bytes(hello[12..16].try_into().expect("u32"));
    assert_eq!(s.ask(&msg(2, &[])).0, 0x82);
    for _ in 0..max_ep_len {
        assert_eq!(s.ask(&step(&[0.0; 11], 0.0)).0, 0x83);
    }
    assert_eq!(s.error_code(&step(&[0.0; 11], 0.0)), 8, "episode_over");
    for m in [step(&[0.0; 11], 0.0), feed(&[0.0; 3])] {
        let (code, text) = s.error(&m);
        assert_eq!(code, 6, "{text}");
        assert!(text.contains("after the episode ended"), "{text}");
    }
    assert_eq!(s.ask(&msg(2, &[])).0, 0x82);
    assert_eq!(s.ask(&step(&[0.0; 11], 0.0)).0, 0x83);
}

/// `cedm serve --udp` on a free loopback port, killed when dropped.
struct Udp {
    child: Child,
    port: u16,
}

impl Udp {
    fn start() -> Udp {
        let port = UdpSocket::bind("127.0.0.1:0")
            .and_then(|s| s.local_addr())
            .expect("a free port")
            .port();
        let mut child = Command::new(env!("CARGO_BIN_EXE_cedm"))
            .args([
                "serve",
                "--policy",
                &zoo("dt-hopper-demo.f16.safetensors"),
                "--udp",
                &format!("127.0.0.1:{port}"),
            ])
            .stderr(Stdio::piped())
            .spawn()
            .expect("cedm serve starts");
        let mut line = String::new();
        let mut err = BufReader::new(child.stderr.take().expect("stderr"));
        while !line.contains("listening") {
            line.clear();
            assert!(
                err.read_line(&mut line).expect("stderr") > 0,
                "no listening line"
            );
        }
        // keep draining stderr so the server never blocks on it
        std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
        Udp { child, port }
    }

    /// A client socket of its own (its own port on the same host).
    fn peer(&self) -> UdpSocket {
        let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
        s.set_read_timeout(Some(Duration::from_secs(20)))
            .expect("timeout");
        s.connect(("127.0.0.1", self.port)).expect("connect");
        s
    }
}

impl Drop for Udp {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn ask_udp(s: &UdpSocket, m: &[u8]) -> (u8, Vec<u8>) {
    s.send(m).expect("send");
    let mut buf = vec![0u8; 1 << 16];
    let n = s.recv(&mut buf).expect("a reply in time");
    assert!(n >= 4 && buf[0] == 1, "{:?}", &buf[..n]);
    (buf[1], buf[4..n].to_vec())
}

/// Sessions are per address and port: a second client on the same host has its own, so it
/// cannot STEP in the first one's episode; a peer evicted from a full table is told so.
#[test]
fn udp_sessions_are_per_port_and_an_evicted_peer_is_told() {
    let server = Udp::start();
    let (a, b) = (server.peer(), server.peer());
    assert_eq!(ask_udp(&a, &msg(2, &[])).0, 0x82);
    let (code, text) = error_of(ask_udp(&b, &step(&[0.0; 11], 0.0)));
    assert_eq!(
        (code, text.as_str()),
        (6, "STEP before RESET: send RESET first")
    );
    let (kind, p) = ask_udp(&a, &step(&[0.0; 11], 0.0));
    assert_eq!(
        (kind, &p[..4]),
        (0x83, &0u32.to_le_bytes()[..]),
        "a's own step 0"
    );

    // 256 newer peers fill the table: a's session goes to one of them
    let others: Vec<UdpSocket> = (0..256).map(|_| server.peer()).collect();
    for o in &others {
        assert_eq!(ask_udp(o, &msg(1, &[])).0, 0x81);
    }
    let (code, text) = error_of(ask_udp(&a, &step(&[0.0; 11], 0.0)));
    assert_eq!(code, 6, "{text}");
    assert!(text.contains("was evicted, 256 peers were live"), "{text}");
}

/// Over UDP: the limit itself is a message, one byte more is too long and the length said is
/// the datagram's own; a stream length prefix is named as one; a repeated request id gets the
/// same reply without stepping twice.
#[test]
fn udp_limits_prefixes_and_retries() {
    let server = Udp::start();
    let s = server.peer();
    assert_eq!(ask_udp(&s, &msg(2, &[])).0, 0x82);
    assert_eq!(error_of(ask_udp(&s, &msg(3, &vec![0; LIMIT - 4]))).0, 4);
    for n in [LIMIT + 1, 60_000] {
        let (code, text) = error_of(ask_udp(&s, &msg(3, &vec![0; n - 4])));
        assert_eq!(code, 5, "{text}");
        assert!(text.contains(&format!("a message of {n} bytes")), "{text}");
    }
    let mut framed = 4u32.to_le_bytes().to_vec();
    framed.extend_from_slice(&msg(1, &[]));
    let (code, text) = error_of(ask_udp(&s, &framed));
    assert_eq!(code, 2);
    assert!(text.contains("starts with a length prefix"), "{text}");

    assert_eq!(ask_udp(&s, &msg(2, &[])).0, 0x82);
    let with_id = |mut m: Vec<u8>, id: u16| {
        m[2..4].copy_from_slice(&id.to_le_bytes());
        m
    };
    let t_of = |(kind, p): (u8, Vec<u8>)| {
        assert_eq!(kind, 0x83);
        u32::from_le_bytes(p[..4].try_into().expect("t"))
    };
    let first = ask_udp(&s, &with_id(step(&[0.0; 11], 0.0), 7));
    let again = ask_udp(&s, &with_id(step(&[0.0; 11], 0.0), 7));
    assert_eq!(first, again, "a retry gets the same reply");
    assert_eq!(t_of(first), 0);
    assert_eq!(t_of(ask_udp(&s, &with_id(step(&[0.0; 11], 0.0), 8))), 1);
    assert_eq!(
        t_of(ask_udp(&s, &step(&[0.0; 11], 0.0))),
        2,
        "id 0: no retry"
    );
    assert_eq!(t_of(ask_udp(&s, &step(&[0.0; 11], 0.0))), 3);
}

/// SIGINT or SIGTERM stops a UDP server as it stops a unix one: the datagrams already received
/// are answered, it says it stopped and exits 0 (it used to die at once, answering nothing).
#[test]
fn udp_stops_on_a_signal_answering_what_was_received() {
    for sig in ["-INT", "-TERM"] {
        let mut server = Udp::start();
        let a = server.peer();
        assert_eq!(ask_udp(&a, &msg(2, &[])).0, 0x82);
        // queued, then the signal: each still gets its reply
        let sent = 20;
        for _ in 0..sent {
            a.send(&step(&[0.0; 11], 0.0)).expect("send");
        }
        let pid = server.child.id().to_string();
        assert!(
            Command::new("kill")
                .args([sig, &pid])
                .status()
                .expect("kill")
                .success()
        );
        let mut buf = vec![0u8; 1 << 16];
        let mut answered = 0;
        while answered < sent {
            let n = a
                .recv(&mut buf)
                .expect("a reply to each datagram sent before the signal");
            assert!(n >= 4 && buf[0] == 1);
            answered += 1;
        }
        let status = server.child.wait().expect("the server stops");
        assert!(status.success(), "{sig}: {status}");
    }
}

/// `--unix PATH` where something already is: a regular file, a folder, a socket a server
/// answers on and one nothing listens on are told apart, and only the last is suggested for
/// removal (the others are the user's, or in use) (#29 item 12f).
#[test]
fn unix_tells_apart_what_is_at_its_path() {
    use std::os::unix::net::UnixListener;
    let tmp = std::env::temp_dir().join(format!("cedm-serve-unix-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let file = tmp.join("notes.txt");
    std::fs::write(&file, "mine").expect("file");
    let folder = tmp.join("folder");
    std::fs::create_dir_all(&folder).expect("folder");
    let live = tmp.join("live.sock");
    let _listening = UnixListener::bind(&live).expect("bind");
    let stale = tmp.join("stale.sock");
    drop(UnixListener::bind(&stale).expect("bind"));
    for (path, says, may_remove) in [
        (
            &file,
            "is a file, not a socket; choose a path where nothing is",
            false,
        ),
        (
            &folder,
            "is a folder; give the path of a socket to create",
            false,
        ),
        (&live, "a server is listening on --unix", false),
        (&stale, "is a socket nothing listens on", true),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_cedm"))
            .args(["serve", "--policy", &zoo("dt-hopper-demo.f16.safetensors")])
            .arg("--unix")
            .arg(path)
            .stdin(Stdio::null())
            .output()
            .expect("cedm runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{path:?}: {err}");
        assert!(err.contains(says), "{path:?}: {err}");
        assert_eq!(err.contains("remove"), may_remove, "{path:?}: {err}");
    }
    assert!(file.exists() && folder.is_dir() && live.exists() && stale.exists());
    std::fs::remove_dir_all(&tmp).ok();
}

/// Input that ends inside a frame (in its length prefix, or before the bytes it announced) is
/// said on stderr and the stdio server exits non-zero; an end between frames stays clean
/// (#29 item 12i).
#[test]
fn stdio_input_ending_mid_frame_is_an_error() {
    for (input, says) in [
        (vec![4u8, 0], "after 2 of the 4 bytes of a length prefix"),
        (
            vec![4u8, 0, 0, 0, 1],
            "after 1 of the 4 bytes its length prefix announced",
        ),
        (Vec::new(), ""),
    ] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_cedm"))
            .args([
                "serve",
                "--policy",
                &zoo("dt-hopper-demo.f16.safetensors"),
                "--stdio",
            ])
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("cedm serve starts");
        let mut stdin = child.stdin.take().expect("stdin");
        stdin.write_all(&input).expect("write");
        drop(stdin);
        let out = child.wait_with_output().expect("exit");
        let err = String::from_utf8_lossy(&out.stderr);
        if says.is_empty() {
            assert!(out.status.success(), "a clean end: {err}");
        } else {
            assert!(!out.status.success(), "{input:?} exited 0: {err}");
            assert!(
                err.contains("ended mid-frame") && err.contains(says),
                "{err}"
            );
        }
    }
}
