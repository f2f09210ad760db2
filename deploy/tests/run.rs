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
    run_json_err(extra).0
}

/// The report, and what the run said on stderr.
fn run_json_err(extra: &[&str]) -> (serde_json::Value, String) {
    let p = demo();
    let mut args = vec!["run", "--policy", &p, "--json"];
    args.extend_from_slice(extra);
    let (ok, out, err) = cedm(&args);
    assert!(ok, "{err}");
    (serde_json::from_str(&out).expect("json"), err)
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
    // a faster rate is taken from --hz, and the run says what it paces at before it starts
    let (v, err) = run_json_err(&["--realtime", "--hz", "500", "--budget-us", "1000000"]);
    assert_eq!(v["hz"].as_f64(), Some(500.0));
    assert!(
        err.contains("pacing at 500 Hz: one step every 2.0 ms"),
        "{err}"
    );
}

/// A step that overruns the next deadline is a missed one: with a 2.5 ms stall after every
/// policy step at 1000 Hz, each step but an episode's last (which ends it) misses the next.
/// Each step stalls past the next deadline, so every step after the first misses one: by more
/// than a period (2.5 ms at 1 kHz) and by less (2.5 ms at 400 Hz, a period of 2.5 ms: the
/// stall plus the step overruns it by the step's own time, well under a period). A count that
/// only saw overruns longer than a period passed the first case alone.
#[test]
fn every_overrun_is_a_missed_deadline() {
    for hz in ["1000", "400"] {
        let v = run_json(&[
            "--realtime",
            "--hz",
            hz,
            "--inject-stall-us",
            "2500",
            "--budget-us",
            "1000000",
            "--episodes",
            "2",
        ]);
        let mut total = 0;
        for e in v["episodes"].as_array().expect("episodes") {
            assert_ne!(e["end"], "faults", "{e}");
            let steps = e["steps"].as_u64().expect("steps");
            assert!(steps > 1, "{e}");
            assert_eq!(
                e["missed_deadlines"].as_u64(),
                Some(steps - 1),
                "{hz} Hz: {e}"
            );
            total += steps - 1;
        }
        assert_eq!(v["missed_deadlines"].as_u64(), Some(total));
    }
}

/// `--safe-action zero` applies zeros where `hold` applies the last action again: with a fault
/// every third step (after real actions) the two runs part ways.
#[test]
fn the_safe_action_is_the_one_asked_for() {
    let with = |safe: &str| {
        run_json(&[
            "--inject-nan-every",
            "3",
            "--max-faults",
            "2",
            "--budget-us",
            "1000000",
            "--safe-action",
            safe,
        ])
    };
    let (hold, zero) = (with("hold"), with("zero"));
    assert_eq!(hold["safe_action"], "hold");
    assert_eq!(zero["safe_action"], "zero");
    let (h, z) = (&hold["episodes"][0], &zero["episodes"][0]);
    assert!(h["faults"]["observation"].as_u64() > Some(0), "{h}");
    // the first fault is at step 3, so both episodes are the same until then and differ after
    assert_ne!(h["return"], z["return"], "hold {h}\nzero {z}");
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
        (vec!["--realtime", "--hz", "1e9"], "1 to 10000 Hz"),
        (
            vec!["--realtime", "--hz", "0.01"],
            "--hz 0.01: give a control rate of 1 to 10000 Hz",
        ),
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

fn zoo(rel: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo")
        .join(rel)
        .display()
        .to_string()
}

/// `run` is `rollout`'s closed loop with a controller's hook: unpaced and given no budget, no
/// step is over budget however slow it is (here each is made 7 ms, past the 6 ms a paced run
/// would allow), so its episodes are `rollout`'s for the same seed, step for step. A DT (its
/// return-to-go takes every reward) and a CEDC, two episodes each. (An unpaced run used to hold
/// its steps to the paced budget, so a loaded machine changed its returns.)
#[test]
fn run_gives_rollouts_episodes_when_no_fault_fires() {
    for policy in [
        zoo("hopper-medium/dt.safetensors"),
        zoo("hopper-medium-replay/cedc.safetensors"),
    ] {
        let common = [
            "--policy",
            &policy,
            "--episodes",
            "2",
            "--seed",
            "11",
            "--json",
        ];
        let json = |cmd: &str, extra: &[&str]| -> serde_json::Value {
            let mut args = vec![cmd];
            args.extend_from_slice(&common);
            args.extend_from_slice(extra);
            let (ok, out, err) = cedm(&args);
            assert!(ok, "{args:?}: {err}");
            serde_json::from_str(&out).expect("json")
        };
        let run = json("run", &["--inject-slow-step-us", "7000"]);
        let rollout = json("rollout", &[]);
        assert!(run["budget_us"].is_null(), "{policy}: {}", run["budget_us"]);
        assert_eq!(run["faults"]["over_budget"].as_u64(), Some(0), "{policy}");
        assert_eq!(run["faults"]["observation"].as_u64(), Some(0), "{policy}");
        assert_eq!(run["faults"]["model_output"].as_u64(), Some(0), "{policy}");
        let (r, o) = (&run["episodes"], &rollout["episodes"]);
        assert_eq!(r.as_array().map(Vec::len), Some(2), "{policy}");
        for i in 0..2 {
            for key in ["seed", "steps", "return", "normalized", "end"] {
                assert_eq!(r[i][key], o[i][key], "{policy} episode {i} {key}");
            }
        }
        // the episodes ran, for long enough that a difference would show
        assert!(r[0]["steps"].as_u64() > Some(100), "{policy}: {r}");
    }
}

/// `weight_bytes` is what the loaded model holds: every tensor as f32 and, on x86-64, each
/// layer's copy packed into 32-column panels with its bias, `ceil(N / 32) (K + 1) 32` floats
/// for a `K x N` layer. The reference here is computed from the file alone, counting every 2-D
/// weight but the embedding tables as a layer (the models leave the state and return heads
/// unloaded, and hold a few KiB of normalisation and config: 1.5% below it for the demo, 0.7%
/// for the CEDT); the old figure, the tensors alone, is 39% and 45% below it.
#[test]
fn weight_bytes_count_the_packed_copies() {
    for rel in [
        "dt-hopper-demo.f16.safetensors",
        "hopper-medium/cedt.safetensors",
    ] {
        let policy = zoo(rel);
        let bytes = std::fs::read(&policy).expect("policy");
        let file = cedm_tensorfile::File::parse(&bytes).expect("parse");
        let (mut tensors, mut packed) = (0usize, 0usize);
        for (name, t) in file.tensors() {
            let shape = t.shape();
            tensors += shape.iter().product::<usize>() * 4;
            let table = name.contains("embed_timestep") || name.contains(".wte.");
            if let ([a, b], true, false) = (shape, name.ends_with(".weight"), table) {
                // GPT-2's Conv1D layers are stored [in, out], nn.Linear's [out, in]
                let (k, n) = if name.starts_with("transformer.h.") {
                    (*a, *b)
                } else {
                    (*b, *a)
                };
                packed += n.div_ceil(32) * (k + 1) * 32 * 4;
            }
        }
        let want = if cfg!(target_arch = "x86_64") {
            tensors + packed
        } else {
            tensors
        };
        let (ok, out, err) = cedm(&[
            "run",
            "--policy",
            &policy,
            "--json",
            "--budget-us",
            "10000000",
        ]);
        assert!(ok, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).expect("json");
        let held = v["weight_bytes"].as_u64().expect("weight_bytes") as f64;
        let off = (held - want as f64).abs() / want as f64;
        assert!(
            off < 0.03,
            "{rel}: weight_bytes {held}, {want} from the file ({off:.4} off)"
        );
    }
}
