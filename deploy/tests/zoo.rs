//! The bundled, trained policies in the loop: each reaches its card's score, a rollout is the
//! same for any thread count, a CEDT follows the target it is given, and EACE is what its
//! definition says.

use std::path::PathBuf;

use cedm_runtime::metrics::w1;
use serde_json::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn cedm(args: &[&str]) -> (bool, String, String) {
    cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), args)
}

fn eval(args: &[&str]) -> Value {
    let mut a = vec!["eval", "--json"];
    a.extend_from_slice(args);
    let (ok, out, err) = cedm(&a);
    assert!(ok, "cedm {a:?}: {err}");
    serde_json::from_str(&out).expect("eval prints JSON")
}

fn cards() -> serde_json::Map<String, Value> {
    let text = std::fs::read_to_string(root().join("zoo/cards.json")).expect("zoo/cards.json");
    match serde_json::from_str(&text).expect("cards parse") {
        Value::Object(m) => m,
        _ => panic!("cards.json is not an object"),
    }
}

fn path(rel: &str) -> String {
    root().join(rel).display().to_string()
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("a number")
}

/// Normalised return within 5 points and W1 within 0.1 of the card's check run. On the machine
/// that wrote the cards the rollouts are bit-identical; the margin covers other CPUs' rounding.
#[test]
fn every_bundled_policy_reaches_its_card() {
    let cards = cards();
    for required in [
        "hopper-medium-replay/dt",
        "hopper-medium-replay/cedt",
        "hopper-medium/dt",
        "hopper-medium/cedt",
        "hopper-medium-replay/dc",
        "hopper-medium-replay/cedc",
        "hopper-medium-replay/dmamba",
        "hopper-medium-replay/cedmamba",
    ] {
        if !cards.contains_key(required) {
            eprintln!("note: {required} is not in the zoo yet");
        }
    }
    assert!(!cards.is_empty(), "the zoo has no cards");
    for (key, c) in &cards {
        let check = &c["check"];
        let episodes = check["episodes"].to_string();
        let seed = check["seed"].to_string();
        let r = eval(&[
            "--policy",
            &path(c["policy"].as_str().expect("policy")),
            "--episodes",
            &episodes,
            "--seed",
            &seed,
        ]);
        let (n, n_card) = (f(&r["normalized_mean"]), f(&check["normalized_mean"]));
        let (w, w_card) = (f(&r["metrics"]["w1"]), f(&check["w1"]));
        eprintln!("{key}: normalised {n:.2} (card {n_card:.2}), W1 {w:.4} (card {w_card:.4})");
        assert!(
            (n - n_card).abs() <= 5.0,
            "{key}: normalised {n} vs card {n_card}"
        );
        assert!((w - w_card).abs() <= 0.1, "{key}: W1 {w} vs card {w_card}");
        // a trained policy: better than the random-weight demo, which falls within 20 steps
        let mean_len: f64 = r["episodes"]
            .as_array()
            .expect("episodes")
            .iter()
            .map(|e| f(&e["steps"]))
            .sum::<f64>()
            / f(&check["episodes"]);
        assert!(mean_len > 50.0, "{key}: episodes last {mean_len} steps");
    }
}

/// A report less what depends on the machine and the thread count: the step latencies, and the
/// threads themselves.
fn without_latency(mut v: Value) -> Value {
    if let Value::Object(m) = &mut v {
        m.remove("step_latency");
        m.remove("threads");
    }
    v
}

#[test]
fn a_rollout_is_bit_identical_for_a_seed_whatever_the_thread_count() {
    let p = path("zoo/hopper-medium-replay/cedt.safetensors");
    let args = |t: &'static str| {
        [
            "--policy",
            p.as_str(),
            "--episodes",
            "3",
            "--seed",
            "7",
            "--threads",
            t,
        ]
    };
    let one = without_latency(eval(&args("1")));
    let two = without_latency(eval(&args("2")));
    let again = without_latency(eval(&args("2")));
    assert_eq!(one, two);
    assert_eq!(two, again);
    // and a different seed is a different rollout
    let other = without_latency(eval(&[
        "--policy",
        p.as_str(),
        "--episodes",
        "3",
        "--seed",
        "8",
    ]));
    assert_ne!(one["episodes"], other["episodes"]);
}

/// The paper's claim in one test: a CEDT given its own target tracks that target's histogram
/// more closely than when it is given a mismatched one (a held-out median episode's), measured
/// against its own target in both cases.
#[test]
fn a_cedt_tracks_the_target_it_is_given() {
    let p = path("zoo/hopper-medium-replay/cedt.safetensors");
    let own = eval(&["--policy", &p, "--episodes", "10", "--seed", "0"]);
    let target: Vec<f64> =
        serde_json::from_value(own["histogram"]["target"].clone()).expect("target");
    let edges: Vec<f64> = serde_json::from_value(own["histogram"]["edges"].clone()).expect("edges");
    let width = edges[1] - edges[0];
    let probs = |r: &Value| -> Vec<f64> {
        let c: Vec<f64> =
            serde_json::from_value(r["histogram"]["rollout"].clone()).expect("counts");
        let s: f64 = c.iter().sum();
        c.iter().map(|v| v / s).collect()
    };
    let w_own = w1(&probs(&own), &target, width);
    assert!((w_own - f(&own["metrics"]["w1"])).abs() < 1e-12);
    for median in ["heldout:5", "heldout:7", "heldout:9"] {
        let other = eval(&[
            "--policy",
            &p,
            "--episodes",
            "10",
            "--seed",
            "0",
            "--target",
            median,
        ]);
        let w_other = w1(&probs(&other), &target, width);
        eprintln!("W1 to the best target: conditioned on it {w_own:.4}, on {median} {w_other:.4}");
        assert!(
            w_own + 0.05 < w_other,
            "conditioned on its own target W1 {w_own}, on {median} {w_other}"
        );
    }
}

#[test]
fn targets_are_checked_and_explained() {
    let p = path("zoo/hopper-medium-replay/cedt.safetensors");
    for (target, says) in [
        ("heldout:10", "held-out targets"),
        ("velocity:abc", "not a finite number"),
        ("velocity:1:-2", "negative"),
        ("/nonexistent/file.safetensors", "nonexistent"),
    ] {
        let (ok, _, err) = cedm(&[
            "eval",
            "--policy",
            &p,
            "--episodes",
            "1",
            "--target",
            target,
        ]);
        assert!(!ok && err.contains(says), "{target}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    let dt = path("zoo/hopper-medium-replay/dt.safetensors");
    let (ok, _, err) = cedm(&[
        "eval",
        "--policy",
        &dt,
        "--episodes",
        "1",
        "--target",
        "velocity:1.5",
    ]);
    assert!(!ok && err.contains("histogram kind"), "{err}");
    let (ok, _, err) = cedm(&["eval", "--policy", &dt, "--episodes", "0"]);
    assert!(!ok && err.contains("--episodes 0"), "{err}");
    let (ok, _, err) = cedm(&[
        "eval",
        "--policy",
        &dt,
        "--env",
        "walker2d",
        "--episodes",
        "1",
    ]);
    // both the name and the dims differ: the dims, which --force-env cannot help, are named
    assert!(
        !ok && err.contains("acts on 11-dim observations") && err.contains("choose --env hopper"),
        "{err}"
    );
    // a whole dataset is not one target
    let held = path("zoo/hopper-medium-replay/cedt.heldout.safetensors");
    let (ok, _, err) = cedm(&["eval", "--policy", &p, "--episodes", "1", "--target", &held]);
    assert!(!ok && err.contains("10 episodes"), "{err}");
}

#[test]
fn a_velocity_target_and_the_plot() {
    let p = path("zoo/hopper-medium-replay/cedt.safetensors");
    let dir = std::env::temp_dir().join(format!("cedm-zoo-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let svg = dir.join("fig2.svg");
    let r = eval(&[
        "--policy",
        &p,
        "--episodes",
        "2",
        "--target",
        "velocity:1.0:0.2",
        "--plot",
        &svg.display().to_string(),
    ]);
    assert!(
        r["target"]["name"]
            .as_str()
            .expect("name")
            .contains("velocity 1")
    );
    let target: Vec<f64> =
        serde_json::from_value(r["histogram"]["target"].clone()).expect("target");
    assert!((target.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    let text = std::fs::read_to_string(&svg).expect("the plot is written");
    assert!(text.starts_with("<svg") && text.contains("rollout") && text.contains("target"));
    // an existing plot is not overwritten without --force
    let (ok, _, err) = cedm(&[
        "eval",
        "--policy",
        &p,
        "--episodes",
        "1",
        "--plot",
        &svg.display().to_string(),
    ]);
    assert!(!ok && err.contains("--force"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// EACE recomputed here, from its definition (alpha 10, delta 0.1, 10 bins), over the
/// teacher-forced `cedm replay` actions of one held-out episode, equals what `cedm eace` reports
/// for a file holding that episode alone: for a CEDT (conditioned on rows) and for a DT, whose
/// return-to-go follows the rewards (replay feeds `rewards[t-1]` before step `t`; EACE feeding
/// `rewards[t]` moves it by 1e-4, far beyond this test's 1e-9).
#[test]
fn eace_is_its_definition_over_replayed_actions() {
    eace_by_definition("zoo/hopper-medium-replay/cedt.safetensors");
    eace_by_definition("zoo/hopper-medium-replay/dt.safetensors");
}

fn eace_by_definition(policy: &str) {
    let p = path(policy);
    // each policy's held-out episodes lie beside it: <kind>.heldout.safetensors
    let held = policy.replace(".safetensors", ".heldout.safetensors");
    let bytes = std::fs::read(path(&held)).expect("the policy's heldout file");
    let a = cedm_tests::read_arrays(&bytes);
    let (term, tout) = (&a["terminals"].0, &a["timeouts"].0);
    let end = (0..term.len())
        .find(|&i| term[i] > 0.0 || tout[i] > 0.0)
        .expect("an episode")
        + 1;
    let (s, act) = (a["observations"].1[1], a["actions"].1[1]);
    let mut flags = vec![0u8; end];
    flags[end - 1] = 1;
    let dir = std::env::temp_dir().join(format!("cedm-eace-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let file = dir.join("episode.safetensors");
    let mut w = cedm_tensorfile::Writer::new();
    w.f32("observations", &[end, s], &a["observations"].0[..end * s])
        .f32("actions", &[end, act], &a["actions"].0[..end * act])
        .f32("rewards", &[end], &a["rewards"].0[..end])
        .u8("timeouts", &[end], &flags)
        .u8("terminals", &[end], &vec![0u8; end]);
    std::fs::write(&file, w.to_bytes().expect("serialises")).expect("write");
    let f_ = file.display().to_string();
    // the policy's own target is held-out episode 0 (the best), so replay conditions on it too
    let (ok, out, err) = cedm(&[
        "replay",
        "--policy",
        &p,
        "--trajectory",
        &f_,
        "--feed",
        "recorded",
        "--json",
    ]);
    assert!(ok, "{err}");
    let r: Value = serde_json::from_str(&out).expect("json");
    let pred = r["actions"].as_array().expect("actions");
    assert_eq!(pred.len(), end);
    let (mut n, mut conf, mut acc) = ([0f64; 10], [0f64; 10], [0f64; 10]);
    for (t, row) in pred.iter().enumerate() {
        let e2: f64 = row
            .as_array()
            .expect("row")
            .iter()
            .enumerate()
            .map(|(j, v)| (f(v) - a["actions"].0[t * act + j] as f64).powi(2))
            .sum();
        let c = (-10.0 * e2).exp();
        let k = ((c * 10.0).floor() as usize).min(9);
        n[k] += 1.0;
        conf[k] += c;
        acc[k] += f64::from(e2.sqrt() < 0.1);
    }
    let want: f64 = (0..10)
        .filter(|&k| n[k] > 0.0)
        .map(|k| n[k] / end as f64 * (conf[k] / n[k] - acc[k] / n[k]).abs())
        .sum();
    let (ok, out, err) = cedm(&[
        "eace",
        "--policy",
        &p,
        "--dataset",
        &f_,
        "--episodes",
        "all",
        "--json",
    ]);
    assert!(ok, "{err}");
    let e: Value = serde_json::from_str(&out).expect("json");
    assert_eq!(f(&e["steps"]) as usize, end);
    eprintln!(
        "EACE over {end} steps: cedm eace {}, from replay {want}",
        e["eace"]
    );
    assert!(
        (f(&e["eace"]) - want).abs() < 1e-9,
        "cedm eace {} vs {want}",
        e["eace"]
    );
    assert!(want > 0.0);
    let (ok, _, err) = cedm(&[
        "eace",
        "--policy",
        &p,
        "--dataset",
        &path("zoo/hopper-demo.trajectory.safetensors"),
    ]);
    assert!(!ok && err.contains("terminals"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `--target heldout:I` is held-out episode I: the length and return `eval` reports for it are
/// those of episode I of the held-out file that training wrote beside the policy (the
/// same order), for a best one and a median one at either end (an index off by one gives the
/// neighbour's, or the range check at heldout:9).
#[test]
fn heldout_i_is_episode_i_of_the_heldout_file() {
    let p = path("zoo/hopper-medium-replay/cedt.safetensors");
    let bytes =
        std::fs::read(path("zoo/hopper-medium-replay/cedt.heldout.safetensors")).expect("heldout");
    let a = cedm_tests::read_arrays(&bytes);
    let (term, tout, rew) = (&a["terminals"].0, &a["timeouts"].0, &a["rewards"].0);
    let mut bounds = Vec::new();
    let mut start = 0;
    for i in 0..rew.len() {
        if term[i] > 0.0 || tout[i] > 0.0 {
            bounds.push((start, i + 1));
            start = i + 1;
        }
    }
    assert_eq!(bounds.len(), 10);
    for i in [1, 5, 9] {
        let v = eval(&[
            "--policy",
            &p,
            "--target",
            &format!("heldout:{i}"),
            "--episodes",
            "1",
            "--threads",
            "1",
        ]);
        let (b0, b1) = bounds[i];
        let ret: f64 = rew[b0..b1].iter().map(|&r| r as f64).sum();
        let t = &v["target"];
        assert_eq!(
            t["steps"].as_u64(),
            Some((b1 - b0) as u64),
            "heldout:{i}: {t}"
        );
        assert!(
            (f(&t["return"]) - ret).abs() < 1e-3,
            "heldout:{i}: {t}, episode {i} of the file returns {ret}"
        );
    }
}
