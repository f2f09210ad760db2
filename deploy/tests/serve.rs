//! `cedm serve --stdio` end to end from Rust: replies to good and bad messages, and the served
//! actions of a recorded episode equal `cedm replay --feed own` (the server sees observations and
//! rewards only, so its context holds its own actions). More transports: exporter/tests/test_serve.py.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Duration;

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
        let w = self.stdin.as_mut().expect("stdin open");
        w.write_all(&(msg.len() as u32).to_le_bytes())
            .expect("write");
        w.write_all(msg).expect("write");
        w.flush().expect("flush");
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
        let (kind, p) = self.ask(msg);
        assert_eq!(kind, 0xFF, "expected an error reply, got kind {kind:#x}");
        assert!(p.len() > 2, "the error has a text");
        u16::from_le_bytes([p[0], p[1]])
    }
}

fn msg(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut m = vec![1, kind, 0, 0];
    m.extend_from_slice(payload);
    m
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
    assert_eq!(s.error_code(&step(&obs[..11], 0.0)), 6, "step before reset");
    assert_eq!(s.ask(&msg(2, &[])).0, 0x82);
    assert_eq!(s.error_code(&step(&obs[..10], 0.0)), 4, "short observation");
    assert_eq!(s.error_code(&step(&obs[..12], 0.0)), 4, "long observation");
    assert_eq!(s.error_code(&msg(3, &[0; 20_000])), 5, "too long");
    let mut nan = obs[..11].to_vec();
    nan[4] = f32::NAN;
    assert_eq!(s.error_code(&step(&nan, 0.0)), 7, "non-finite");

    // after all that, the episode is untouched: step 0 is still step 0
    let mut served = Vec::new();
    for t in 0..steps {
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
