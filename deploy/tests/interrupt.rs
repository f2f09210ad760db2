//! Ctrl-C (SIGINT) or SIGTERM during a command that runs episodes: it reports the episodes it
//! finished, marked as interrupted (text and `--json`), says so on stderr and exits 130. It used
//! to die at once, printing nothing: a `run --realtime` interrupted after 9 of 10 episodes
//! reported none of them.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn zoo(rel: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo")
        .join(rel)
        .display()
        .to_string()
}

/// `cedm ARGS` signalled with `sig` after `wait`: (exit code, stdout, stderr).
fn interrupted(args: &[&str], sig: &str, wait: Duration) -> (Option<i32>, String, String) {
    let child = Command::new(env!("CARGO_BIN_EXE_cedm"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cedm starts");
    let start = Instant::now();
    while start.elapsed() < wait {
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args([sig, &pid])
            .status()
            .expect("kill")
            .success()
    );
    let out = child.wait_with_output().expect("cedm ends");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The report of an interrupted command: exit 130, `interrupted: true`, only finished episodes
/// (none cut short), and the count on stderr that the JSON holds.
fn check(cmd: &str, code: Option<i32>, out: &str, err: &str, asked: usize) {
    assert_eq!(code, Some(130), "{cmd}: {err}");
    let v: serde_json::Value =
        serde_json::from_str(out).unwrap_or_else(|e| panic!("{cmd}: {e}: {out:?} {err}"));
    assert_eq!(v["interrupted"], true, "{cmd}");
    let eps = v["episodes"].as_array().expect("episodes");
    assert!(eps.len() < asked, "{cmd}: {} episodes", eps.len());
    for e in eps {
        assert_ne!(e["end"], "interrupted", "{cmd}: {e}");
        assert!(e["steps"].as_u64().is_some_and(|s| s > 0), "{cmd}: {e}");
    }
    let said = format!(
        "interrupted (SIGINT or SIGTERM) after {} of {asked} episodes",
        eps.len()
    );
    assert!(err.contains(&said), "{cmd}: {err}");
}

#[test]
fn rollout_run_and_eval_report_what_they_finished() {
    let p = zoo("hopper-medium/dt.safetensors");
    let asked = 100_000;
    let n = asked.to_string();
    for (cmd, sig) in [("rollout", "-INT"), ("run", "-TERM"), ("eval", "-INT")] {
        let mut args = vec![cmd, "--policy", &p, "--episodes", &n, "--json"];
        if cmd == "eval" {
            args.extend(["--threads", "2"]);
        }
        let (code, out, err) = interrupted(&args, sig, Duration::from_secs(3));
        check(cmd, code, &out, &err, asked);
    }
    // the text says it too
    let (code, out, err) = interrupted(
        &["rollout", "--policy", &p, "--episodes", &n],
        "-INT",
        Duration::from_secs(2),
    );
    assert_eq!(code, Some(130), "{err}");
    assert!(
        out.contains("interrupted: the episodes above are those finished"),
        "{out}"
    );
}

/// A paced run stopped part-way: the episodes that ended are reported (the demo policy's
/// episodes are a few dozen steps, 8 ms each at Hopper's rate).
#[test]
fn a_paced_run_interrupted_reports_its_finished_episodes() {
    let p = zoo("dt-hopper-demo.f16.safetensors");
    let (code, out, err) = interrupted(
        &[
            "run",
            "--policy",
            &p,
            "--realtime",
            "--episodes",
            "1000",
            "--json",
        ],
        "-INT",
        Duration::from_secs(3),
    );
    check("run --realtime", code, &out, &err, 1000);
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert!(
        !v["episodes"].as_array().expect("episodes").is_empty(),
        "3 s of 8 ms steps finish an episode: {err}"
    );
}

/// `datagen` keeps nothing until it is done (the dataset is written whole): a signal during its
/// training says so, leaves no file at --out and exits 130.
#[test]
fn datagen_interrupted_says_nothing_was_written() {
    let dir = std::env::temp_dir().join(format!("cedm-datagen-int-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let out = dir.join("d.safetensors");
    let cache = dir.join("ars");
    let (code, _, err) = interrupted(
        &[
            "datagen",
            "--env",
            "hopper",
            "--level",
            "medium",
            "--cache",
            &cache.display().to_string(),
            "--out",
            &out.display().to_string(),
        ],
        "-INT",
        Duration::from_secs(2),
    );
    assert_eq!(code, Some(130), "{err}");
    assert!(
        err.contains("interrupted (SIGINT or SIGTERM): nothing was written to"),
        "{err}"
    );
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&dir);
}
