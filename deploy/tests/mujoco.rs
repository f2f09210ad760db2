//! `--mujoco 3.17|2.2` (issue #18): every sim-running command takes it and reports it, a build
//! without the mujoco22 feature says how to get one, and with it the bundled policies run on 2.2.2.

fn cedm(args: &[&str]) -> (bool, String, String) {
    cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), args)
}

fn json(args: &[&str]) -> serde_json::Value {
    let (ok, out, err) = cedm(args);
    assert!(ok, "cedm {args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("cedm {args:?}: {e}: {out}"))
}

const DEMO: &str = "../zoo/dt-hopper-demo.f16.safetensors";
const CEDT: &str = "../zoo/hopper-medium/cedt.safetensors";

/// Each command that steps a task, short, with --json and `--mujoco M` appended.
fn commands(m: &str) -> Vec<Vec<&str>> {
    vec![
        vec![
            "rollout",
            "--policy",
            DEMO,
            "--episodes",
            "1",
            "--mujoco",
            m,
            "--json",
        ],
        vec![
            "eval",
            "--policy",
            CEDT,
            "--episodes",
            "1",
            "--threads",
            "1",
            "--mujoco",
            m,
            "--json",
        ],
        vec![
            "run",
            "--policy",
            DEMO,
            "--episodes",
            "1",
            "--mujoco",
            m,
            "--json",
        ],
        vec![
            "bench-sim",
            "--env",
            "hopper",
            "--steps",
            "10",
            "--mujoco",
            m,
            "--json",
        ],
    ]
}

#[test]
fn every_command_reports_the_mujoco_it_ran_on_3_17_by_default() {
    for mut args in commands("3.17") {
        assert_eq!(json(&args)["mujoco"], "3.17.0", "{args:?}");
        args.retain(|a| *a != "--mujoco" && *a != "3.17");
        assert_eq!(json(&args)["mujoco"], "3.17.0", "{args:?} (the default)");
    }
    let f = cedm_tests::golden_dir()
        .join("sim_hopper_long.safetensors")
        .display()
        .to_string();
    let sim = [
        "sim",
        "--env",
        "hopper",
        "--init-state",
        &f,
        "--actions",
        &f,
        "--json",
    ];
    assert_eq!(json(&sim)["mujoco"], "3.17.0");
    let (ok, out, err) = cedm(&[
        "eval",
        "--policy",
        CEDT,
        "--episodes",
        "1",
        "--threads",
        "1",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.lines()
            .next()
            .is_some_and(|l| l.contains("on MuJoCo 3.17.0")),
        "{out}"
    );
}

#[test]
fn an_unknown_mujoco_is_refused_with_the_choices() {
    let (ok, _, err) = cedm(&[
        "bench-sim",
        "--env",
        "hopper",
        "--steps",
        "10",
        "--mujoco",
        "3.0",
    ]);
    assert!(!ok);
    assert!(
        err.contains("unknown MuJoCo version '3.0'") && err.contains("3.17") && err.contains("2.2"),
        "{err}"
    );
}

#[cfg(not(feature = "mujoco22"))]
#[test]
fn mujoco_2_2_in_a_build_without_the_feature_says_how_to_get_one() {
    for args in commands("2.2") {
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{args:?}");
        assert!(
            err.contains("make setup MUJOCO22=1") && err.contains("--features mujoco22"),
            "{args:?}: {err}"
        );
    }
    eprintln!("skipped: the runs on MuJoCo 2.2.2 (built without the mujoco22 feature)");
}

#[cfg(feature = "mujoco22")]
#[test]
fn with_the_feature_every_command_runs_on_2_2_2_and_says_so() {
    if let Err(e) = cedm_sim::Locomotion::on(cedm_sim::Task::Hopper, cedm_sim::Mujoco::V22) {
        eprintln!("skipped: {e}");
        return;
    }
    // the physics really is another: Hopper's states part within a dozen periods
    // (docs/physics-versions.md), so no return of a 1000-step budget is the same to the bit
    for (a, b) in commands("3.17").into_iter().zip(commands("2.2")) {
        let (on317, on22) = (json(&a), json(&b));
        assert_eq!(on22["mujoco"], "2.2.2", "{b:?}");
        let ret = |r: &serde_json::Value| r.get("return_mean").and_then(|v| v.as_f64());
        if let (Some(x), Some(y)) = (ret(&on317), ret(&on22)) {
            assert_ne!(x, y, "{b:?}: the same return on both libraries");
        }
    }
    let d = json(&[
        "mujoco-diff",
        "--env",
        "walker2d",
        "--steps",
        "20",
        "--json",
    ]);
    assert_eq!(
        (d["a"].as_str(), d["b"].as_str()),
        (Some("3.17.0"), Some("2.2.2"))
    );
    assert_eq!(d["sequences"][0]["qpos"].as_array().map(Vec::len), Some(20));
}

/// Every bundled policy, on 2.2.2: the "done when".
#[cfg(feature = "mujoco22")]
#[test]
fn every_bundled_policy_rolls_out_and_evaluates_on_2_2_2() {
    if cedm_sim::Locomotion::on(cedm_sim::Task::Hopper, cedm_sim::Mujoco::V22).is_err() {
        eprintln!("skipped: MuJoCo 2.2.2 is not installed");
        return;
    }
    let mut n = 0;
    for dir in ["../zoo/hopper-medium", "../zoo/hopper-medium-replay"] {
        for e in std::fs::read_dir(dir).expect("zoo") {
            let p = e.expect("entry").path();
            let name = p.display().to_string();
            if !name.ends_with(".safetensors") || name.ends_with("heldout.safetensors") {
                continue;
            }
            let r = json(&[
                "rollout",
                "--policy",
                &name,
                "--episodes",
                "1",
                "--mujoco",
                "2.2",
                "--json",
            ]);
            assert!(
                r["episodes"][0]["steps"].as_u64().is_some_and(|s| s > 0),
                "{name}"
            );
            let r = json(&[
                "eval",
                "--policy",
                &name,
                "--episodes",
                "1",
                "--threads",
                "1",
                "--mujoco",
                "2.2",
                "--json",
            ]);
            assert!(
                r["metrics"]["w1"].as_f64().is_some_and(f64::is_finite),
                "{name}"
            );
            n += 1;
        }
    }
    assert_eq!(n, 8, "the zoo's trained policies");
    let r = json(&[
        "rollout",
        "--policy",
        DEMO,
        "--episodes",
        "1",
        "--mujoco",
        "2.2",
        "--json",
    ]);
    assert_eq!(r["mujoco"], "2.2.2");
}

/// `cedm sim` from `qvel` (Hopper: nq 6, nv 6, 3 actuators) through 5 zero actions, run in
/// `dir`: (success, stdout, stderr).
fn sim_in(dir: &std::path::Path, qvel: f64, json: bool) -> (bool, String, String) {
    let state = dir.join(format!("state-{qvel:e}.safetensors"));
    let mut w = cedm_tensorfile::Writer::new();
    w.f64("qpos", &[6], &[0.0, 1.25, 0.0, 0.0, 0.0, 0.0])
        .f64("qvel", &[6], &[qvel; 6])
        .f64("actions", &[5, 3], &[0.0; 15]);
    std::fs::write(&state, w.to_bytes().expect("bytes")).expect("write");
    let s = state.to_str().expect("utf8");
    let mut args = vec!["sim", "--env", "hopper", "--init-state", s, "--actions", s];
    if json {
        args.push("--json");
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cedm"))
        .args(&args)
        .current_dir(dir)
        .output()
        .expect("cedm runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// A state of 1e300 made MuJoCo warn "the simulation is unstable" and reset itself, and `cedm
/// sim` exited 0 with a 300-digit return from the reset pose, leaving MUJOCO_LOG.TXT in the
/// folder it ran in. Now the step is an error naming it, MuJoCo's warnings are captured (no log
/// file), and a sane state reports its 0 warnings.
#[test]
fn an_unstable_simulation_is_an_error_and_leaves_no_log_file() {
    let dir = std::env::temp_dir().join(format!("cedm-unstable-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let (ok, out, err) = sim_in(&dir, 1e300, false);
    assert!(!ok, "a state of 1e300 was accepted: {out}");
    assert!(
        err.contains("the simulation is unstable at step 0")
            && err.contains("bad_qvel")
            && err.contains("start from a plausible state"),
        "{err}"
    );
    assert!(
        !dir.join("MUJOCO_LOG.TXT").exists(),
        "MuJoCo wrote MUJOCO_LOG.TXT into the working folder"
    );
    let (ok, out, err) = sim_in(&dir, 0.0, true);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert_eq!(v["warnings"]["total"], 0, "{}", v["warnings"]);
    assert_eq!(v["warnings"]["kinds"], serde_json::json!({}));
    assert_eq!(v["rewards"].as_array().map(Vec::len), Some(5));
    let _ = std::fs::remove_dir_all(&dir);
}
