//! `cedm run` end to end on the bundled demo policy (untrained: its Hopper episodes are short).

use std::path::PathBuf;

fn cedm(args: &[&str]) -> (bool, String, String) {
    cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), args)
}

fn demo() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo/dt-hopper-demo.f16.safetensors")
        .display()
        .to_string()
}

fn run_json(extra: &[&str]) -> serde_json::Value {
    let p = demo();
    let mut args = vec!["run", "--policy", &p, "--json"];
    args.extend_from_slice(extra);
    let (ok, out, err) = cedm(&args);
    assert!(ok, "{err}");
    serde_json::from_str(&out).expect("json")
}

#[test]
fn two_episodes_unpaced_report_every_figure() {
    let v = run_json(&["--episodes", "2"]);
    let eps = v["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 2);
    let steps: u64 = eps
        .iter()
        .map(|e| e["steps"].as_u64().expect("steps"))
        .sum();
    assert_eq!(v["steps"].as_u64(), Some(steps));
    assert_eq!(v["realtime"], false);
    assert!(v["jitter"].is_null());
    let l = &v["step_latency"];
    let (p50, p99, max) = (
        l["p50_us"].as_f64().expect("p50"),
        l["p99_us"].as_f64().expect("p99"),
        l["max_us"].as_f64().expect("max"),
    );
    assert!(0.0 < p50 && p50 <= p99 && p99 <= max, "{l}");
    assert!(v["rss_kib"].as_u64().is_some_and(|k| k > 0));
    assert!(v["weight_bytes"].as_u64().is_some_and(|b| b > 0));
    assert!(v["episode_state_bytes"].as_u64().is_some_and(|b| b > 0));
    assert_eq!(v["hz"].as_f64(), Some(125.0)); // Hopper: 4 x 2 ms
}

#[test]
fn realtime_paces_at_the_control_period() {
    let start = std::time::Instant::now();
    let v = run_json(&["--realtime", "--budget-us", "1000000"]);
    let steps = v["steps"].as_u64().expect("steps");
    // the schedule holds step k until start + k * 8 ms, so the run takes at least (steps-1) * 8 ms
    assert!(
        start.elapsed().as_secs_f64() >= (steps - 1) as f64 * 0.008,
        "{steps} steps"
    );
    assert!(v["missed_deadlines"].as_u64().is_some());
    assert!(v["jitter"]["p50_us"].as_f64().is_some());
    // a faster rate is taken from --hz
    let v = run_json(&["--realtime", "--hz", "500", "--budget-us", "1000000"]);
    assert_eq!(v["hz"].as_f64(), Some(500.0));
}

#[test]
fn injected_faults_are_counted_and_end_the_episode_cleanly() {
    // every observation NaN: each step holds the last action, and 5 in a row end the episode
    let v = run_json(&[
        "--inject-nan-every",
        "1",
        "--max-faults",
        "5",
        "--episodes",
        "2",
    ]);
    for e in v["episodes"].as_array().expect("episodes") {
        assert_eq!(e["end"], "faults", "{e}");
        assert_eq!(e["faults"]["observation"].as_u64(), Some(5));
        assert_eq!(e["steps"].as_u64(), Some(5));
    }
    assert_eq!(v["faults"]["observation"].as_u64(), Some(10));
    // every third one: faults never come 2 in a row, so the episode ends on its own
    let v = run_json(&[
        "--inject-nan-every",
        "3",
        "--max-faults",
        "2",
        "--safe-action",
        "zero",
        "--budget-us",
        "1000000", // no over-budget fault from a stall of this loaded machine
    ]);
    let e = &v["episodes"][0];
    assert_ne!(e["end"], "faults", "{e}");
    let steps = e["steps"].as_u64().expect("steps");
    assert_eq!(e["faults"]["observation"].as_u64(), Some(steps / 3));
    // a budget no step can meet: every step is over it, the safe action is used
    let v = run_json(&["--budget-us", "1", "--max-faults", "3"]);
    assert_eq!(v["episodes"][0]["end"], "faults");
    assert_eq!(v["faults"]["over_budget"].as_u64(), Some(3));
}

#[test]
fn bad_flags_are_refused_with_what_to_give() {
    let p = demo();
    for (flags, says) in [
        (vec!["--realtime", "--hz", "0"], "--hz 0"),
        (vec!["--realtime", "--hz", "NaN"], "--hz NaN"),
        (vec!["--realtime", "--hz", "1e9"], "at most 10000 Hz"),
        (vec!["--hz", "100"], "add --realtime"),
        (vec!["--episodes", "0"], "--episodes 0"),
        (vec!["--episodes", "1000000000"], "give 1 to 100000"),
        (vec!["--episodes", "99999999999999999999999"], "too large"),
        (vec!["--budget-us", "0"], "--budget-us 0"),
        (vec!["--max-faults", "0"], "--max-faults 0"),
        (vec!["--safe-action", "panic"], "hold, zero"),
        (vec!["--env", "walker2d"], "walker2d has 17"),
    ] {
        let mut args = vec!["run", "--policy", &p];
        args.extend_from_slice(&flags);
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{flags:?} was accepted");
        assert!(err.contains(says), "{flags:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
