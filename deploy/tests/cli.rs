//! The `cedm` binary end to end: JSON outputs against golden files, and clear refusals.

use cedm_tests::{golden_dir, max_diff, read_arrays};

fn cedm(args: &[&str]) -> (bool, String, String) {
    cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), args)
}

/// A JSON array of rows of numbers, flattened to f32.
fn flat_rows(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .expect("rows")
        .iter()
        .flat_map(|r| {
            r.as_array()
                .expect("row")
                .iter()
                .map(|x| x.as_f64().expect("number") as f32)
        })
        .collect()
}

/// A Hopper dataset of 1500 two-step episodes at `path`: enough for the zoo policies' held-out
/// indices to exist, not their episodes. Its path, as a string.
fn two_step_episodes(path: &std::path::Path) -> String {
    let mut w = cedm_tensorfile::Writer::new();
    let n = 3000;
    let ends: Vec<u8> = (0..n).map(|i| (i % 2) as u8).collect();
    w.f32("observations", &[n, 11], &vec![0.1; n * 11])
        .f32("actions", &[n, 3], &vec![0.0; n * 3])
        .f32("rewards", &[n], &vec![1.0; n])
        .u8("terminals", &[n], &ends)
        .u8("timeouts", &[n], &vec![0; n])
        .meta("dataset", serde_json::json!({"env": "hopper"}));
    std::fs::write(path, w.to_bytes().expect("bytes")).expect("write");
    path.display().to_string()
}

fn g(name: &str) -> String {
    golden_dir().join(name).display().to_string()
}

#[test]
fn sim_json_reproduces_gymnasium_and_stops_at_termination() {
    let f = g("sim_hopper_long.safetensors");
    let (ok, out, err) = cedm(&[
        "sim",
        "--env",
        "hopper",
        "--init-state",
        &f,
        "--actions",
        &f,
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let golden = read_arrays(&std::fs::read(&f).expect("golden"));
    let (obs, shape) = &golden["observations"];
    let rows = v["observations"].as_array().expect("rows");
    assert_eq!(rows.len(), shape[0], "T+1 observation rows");
    assert_eq!(
        v["rewards"].as_array().expect("rewards").len(),
        shape[0] - 1
    );
    let term = v["terminated"].as_array().expect("terminated");
    assert_eq!(term.last(), Some(&serde_json::Value::Bool(true)));
    let flat = flat_rows(&v["observations"]);
    assert_eq!(flat.len(), obs.len());
    let worst = max_diff(&flat, obs).0;
    assert!(worst < 1e-6, "{worst}");
    assert!(
        v["x_velocity"]
            .as_array()
            .is_some_and(|x| x.len() == shape[0] - 1)
    );
}

#[test]
fn replay_json_matches_the_golden_actions() {
    let (ok, out, err) = cedm(&[
        "replay",
        "--policy",
        &g("cedt_hopper.f32.policy.safetensors"),
        "--trajectory",
        &g("cedt_hopper.trajectory.safetensors"),
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let golden = read_arrays(&std::fs::read(g("cedt_hopper.golden.safetensors")).expect("golden"));
    let expected = &golden["expected_recorded"].0;
    let got = flat_rows(&v["actions"]);
    assert_eq!(got.len(), expected.len());
    let worst = max_diff(&got, expected).0;
    assert!(worst <= 1e-5, "{worst}");
}

#[test]
fn bad_inputs_get_clear_errors_not_panics() {
    let f = g("sim_hopper_long.safetensors");
    for (args, needle) in [
        (
            vec!["sim", "--env", "ant", "--init-state", &f, "--actions", &f],
            "invalid value 'ant' for '--env <ENV>'",
        ),
        (
            vec![
                "sim",
                "--env",
                "walker2d",
                "--init-state",
                &f,
                "--actions",
                &f,
            ],
            "6 actuators",
        ),
        (
            vec!["inspect", "/nonexistent/policy.safetensors"],
            "No such file",
        ),
        (vec!["inspect", &f], "no __metadata__"),
        (
            vec![
                "rollout",
                "--policy",
                &g("dt_halfcheetah.f32.policy.safetensors"),
                "--env",
                "hopper",
            ],
            "choose --env halfcheetah",
        ),
    ] {
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{args:?} succeeded");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

#[test]
fn rollout_runs_a_policy_closed_loop_and_reports_d4rl_scores() {
    let (ok, out, err) = cedm(&[
        "rollout",
        "--policy",
        &g("dt_hopper.f16.policy.safetensors"),
        "--episodes",
        "2",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let eps = v["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 2);
    let rets: Vec<f64> = eps
        .iter()
        .map(|e| e["return"].as_f64().expect("return"))
        .collect();
    let mean = (rets[0] + rets[1]) / 2.0;
    let std = ((rets[0] - mean).powi(2) + (rets[1] - mean).powi(2)) / 2.0;
    assert!((v["return_mean"].as_f64().expect("mean") - mean).abs() < 1e-9);
    assert!((v["return_std"].as_f64().expect("std") - std.sqrt()).abs() < 1e-9);
    for e in eps {
        let ret = e["return"].as_f64().expect("return");
        let norm = e["normalized"].as_f64().expect("score");
        assert!((norm - 100.0 * (ret + 20.272305) / (3234.3 + 20.272305)).abs() < 1e-9);
        assert!(e["steps"].as_u64().expect("steps") >= 1);
    }
}

/// The text summary: a count that agrees with its noun, and the return's spread.
#[test]
fn rollout_text_says_mean_and_std() {
    let p = g("dt_hopper.f16.policy.safetensors");
    let (ok, out, err) = cedm(&["rollout", "--policy", &p, "--episodes", "1"]);
    assert!(ok, "{err}");
    assert!(
        out.contains("1 episode of hopper (MuJoCo 3.17.0): return "),
        "{out}"
    );
    assert!(out.contains(" ± 0.00, D4RL-normalised score "), "{out}");
}

#[test]
fn inspect_handles_all_six_kinds() {
    for (stem, arch) in [
        ("dt_hopper", "dt"),
        ("cedt_hopper", "cedt"),
        ("dc_hopper", "dc"),
        ("cedc_walker2d", "cedc"),
        ("dmamba_hopper", "dmamba"),
        ("cedmamba_halfcheetah", "cedmamba"),
    ] {
        let p = g(&format!("{stem}.f16.policy.safetensors"));
        let (ok, out, err) = cedm(&["inspect", &p, "--json"]);
        assert!(ok, "{stem}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).expect("json");
        assert_eq!(v["config"]["arch"], arch);
        assert!(v["parameters"].as_u64().is_some_and(|n| n > 10_000));
        let (ok, out, _) = cedm(&["inspect", &p]);
        assert!(ok && out.contains(&format!("{arch} on")), "{out}");
        // words, not Rust's Debug forms (`Relu`, `Some(Cdt)`, `[128, 11]` stays a shape)
        assert!(
            ["activation=relu\n", "activation=gelu\n"]
                .iter()
                .any(|a| out.contains(a)),
            "{out}"
        );
        for debug in ["Some(", "None", "Relu", "Cdt"] {
            assert!(!out.contains(debug), "{stem}: {debug} in {out}");
        }
        let (ok, flag_out, err) = cedm(&["inspect", "--policy", &p]);
        assert!(ok, "{err}");
        assert_eq!(flag_out, out, "--policy and the positional path agree");
    }
}

fn zoo(rel: &str) -> String {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo")
        .join(rel)
        .display()
        .to_string()
}

/// Classes of wrong input found by trying the binary as a new user would: each is refused
/// before any long work, with the problem and the fix named, and no panic.
#[test]
fn wrong_inputs_are_refused_with_the_fix() {
    let held = zoo("hopper-medium-replay/cedt.heldout.safetensors");
    let demo = zoo("dt-hopper-demo.f16.safetensors");
    let cheetah = g("dt_halfcheetah.f32.policy.safetensors");
    let tmp = std::env::temp_dir().join(format!("cedm-cli-wrong-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let cache = tmp.join("ars").display().to_string();
    let under_a_file = format!("{demo}/x.safetensors");
    let medium_out = tmp.join("m.safetensors").display().to_string();
    // a Hopper dataset without cedm metadata (an import), for the dims check of data info
    let bare = tmp.join("bare.safetensors");
    let mut w = cedm_tensorfile::Writer::new();
    let n = 4;
    w.f32("observations", &[n, 11], &vec![0.5; n * 11])
        .f32("rewards", &[n], &vec![1.0; n])
        .u8("terminals", &[n], &[0, 0, 0, 1])
        .u8("timeouts", &[n], &[0; 4]);
    std::fs::write(&bare, w.to_bytes().expect("bytes")).expect("write");
    let bare = bare.display().to_string();
    let tmp_dir = tmp.display().to_string();
    // 1500 two-step Hopper episodes: enough for the zoo policy's held-out indices, not its
    // episodes
    let many = two_step_episodes(&tmp.join("many.safetensors"));
    let replay_policy = zoo("hopper-medium-replay/cedt.safetensors");
    let medium_held = zoo("hopper-medium/cedt.heldout.safetensors");
    let mut cases: Vec<(Vec<&str>, &str)> = vec![
        // huge or zero step counts
        (
            vec![
                "bench",
                "--policy",
                &demo,
                "--steps",
                "18446744073709551615",
            ],
            "give at most 10000000 each",
        ),
        (
            vec!["bench-sim", "--env", "hopper", "--steps", "0"],
            "--steps must be at least 1",
        ),
        // EACE over other episodes than the policy held out: another run's held-out file, a
        // dataset whose episodes at those indices are not the recorded ones
        (
            vec![
                "eace",
                "--policy",
                &replay_policy,
                "--dataset",
                &medium_held,
            ],
            "of another run, but this policy held out",
        ),
        (
            vec!["eace", "--policy", &replay_policy, "--dataset", &many],
            "has 2 steps and return 2.0, but the policy's held-out episode",
        ),
        // a target that is none of the forms; a core the process may not run on
        (
            vec!["eval", "--policy", &replay_policy, "--target", "worst"],
            "worst is no file; a target is best, heldout:I",
        ),
        (
            vec!["bench", "--policy", &demo, "--core", "4096"],
            "this process may run on cores",
        ),
        // a velocity target beyond the bins would be one edge bin
        (
            vec![
                "eval",
                "--policy",
                &replay_policy,
                "--target",
                "velocity:1e9",
            ],
            "lies outside the policy's x-velocity bins",
        ),
        // outputs refused before any work: not an .svg, a folder
        (
            vec!["eval", "--policy", &demo, "--plot", "x.png"],
            "write an .svg file",
        ),
        (
            vec![
                "datagen", "--env", "hopper", "--level", "random", "--out", &tmp_dir, "--force",
            ],
            "is a folder; give a file path",
        ),
        // a dataset's dims against the env it is said to be from
        (
            vec!["data", "info", &bare, "--env", "halfcheetah"],
            "holds 11-dim observations, but halfcheetah has 17; pass --env hopper",
        ),
        // a policy where a dataset goes, and a dataset where a policy goes, on every command
        (
            vec!["data", "info", &demo],
            "is no dataset: it is a policy file; pass it as --policy",
        ),
        (
            vec!["sim", "--dataset", &demo],
            "is no dataset: it is a policy file; pass it as --policy",
        ),
        (
            vec!["inspect", "--policy", &held],
            "it is a dataset (D4RL keys), not a policy",
        ),
        (
            vec!["bench", "--policy", &held],
            "it is a dataset (D4RL keys), not a policy",
        ),
        (
            vec!["serve", "--policy", &held, "--stdio"],
            "it is a dataset (D4RL keys), not a policy",
        ),
        // a dataset where one episode is expected
        (
            vec!["replay", "--policy", &demo, "--trajectory", &held],
            "10 episodes",
        ),
        // a file made for one env, named for another
        (
            vec!["data", "info", &held, "--env", "walker2d"],
            "made for hopper",
        ),
        (
            vec!["rollout", "--policy", &demo, "--env", "walker2d"],
            "the policy acts on 11-dim observations with 3 actions, walker2d has 17 and 6; choose --env hopper",
        ),
        // a file of one kind passed as another, named for what it is
        (
            vec!["rollout", "--policy", &held],
            "it is a dataset (D4RL keys), not a policy; pass it as --dataset",
        ),
        (
            vec!["eace", "--policy", &demo, "--dataset", &demo],
            "it is a policy file; pass it as --policy",
        ),
        (
            vec!["eace", "--policy", &cheetah, "--dataset", &held],
            "was recorded in hopper (11-dim observations), but the policy was made for halfcheetah (17-dim observations, 6 actions): it is a dataset of another env, and no flag makes it fit",
        ),
        (
            vec!["rollout", "--policy", &demo, "--env", "ant"],
            "[possible values: halfcheetah, hopper, walker2d]",
        ),
        (
            vec![
                "rollout",
                "--policy",
                &demo,
                "--episodes",
                "18446744073709551615",
            ],
            "1 to 100000",
        ),
        (
            vec!["rollout", "--policy", &demo, "--episodes", "0"],
            "1 to 100000",
        ),
        // a seed whose episodes' seed + i would wrap past 2^64
        (
            vec![
                "rollout",
                "--policy",
                &demo,
                "--seed",
                "18446744073709551615",
            ],
            "give a --seed of at most 18446744073709451615",
        ),
        // an output that cannot be written, refused before training
        (
            vec![
                "datagen",
                "--env",
                "hopper",
                "--level",
                "medium",
                "--transitions",
                "100",
                "--cache",
                &cache,
                "--out",
                &under_a_file,
            ],
            "cannot create",
        ),
        // too few ARS iterations: medium and expert would not be distinct
        (
            vec![
                "datagen",
                "--env",
                "hopper",
                "--level",
                "medium",
                "--transitions",
                "100",
                "--iterations",
                "2",
                "--cache",
                &cache,
                "--out",
                &medium_out,
            ],
            "not below the expert",
        ),
    ];
    // the env check, one place for rollout, eval and run: the dims first (--force-env cannot
    // help), then the name (--force-env overrides it)
    for cmd in ["rollout", "eval", "run"] {
        cases.push((
            vec![cmd, "--policy", &demo, "--env", "walker2d", "--force-env"],
            "the policy acts on 11-dim observations with 3 actions, walker2d has 17 and 6",
        ));
        cases.push((
            vec![cmd, "--policy", &cheetah, "--env", "walker2d"],
            "the policy was made for halfcheetah, not walker2d; pass --force-env",
        ));
    }
    for (args, says) in cases {
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{args:?} succeeded");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    assert!(!tmp.join("m.safetensors").exists());
    std::fs::remove_dir_all(&tmp).ok();
}

/// A broken trajectory's message leads with what is broken: a NaN is named with its tensor and
/// index, without the policy's dims before it (which are said only when the shape is wrong).
#[test]
fn a_broken_trajectory_is_refused_naming_the_tensor() {
    let tmp = std::env::temp_dir().join(format!("cedm-cli-traj-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let policy = g("cedt_hopper.f32.policy.safetensors");
    let traj = std::fs::read(g("cedt_hopper.trajectory.safetensors")).expect("trajectory");
    let nan = cedm_tests::rebuild(&traj, |w| {
        let x = w.get_mut("observations").expect("observations");
        x.data[4 * 24..4 * 25].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let wide = cedm_tests::rebuild(&traj, |w| {
        let x = w.get_mut("actions").expect("actions");
        x.shape = vec![x.shape[0] * x.shape[1]];
    });
    for (bytes, says, not) in [
        (
            nan,
            "'observations' holds NaN or Inf at flat index 24 (row 2); the file is broken",
            "expects",
        ),
        (wide, "'actions' has shape [", "NaN"),
    ] {
        let f = tmp.join("t.safetensors");
        std::fs::write(&f, bytes).expect("write");
        let (ok, _, err) = cedm(&[
            "replay",
            "--policy",
            &policy,
            "--trajectory",
            f.to_str().expect("utf8"),
        ]);
        assert!(!ok && err.contains(says) && !err.contains(not), "{err}");
        if says.contains("shape") {
            assert!(
                err.contains("expected [T, 3] (the policy expects 3-dim actions)"),
                "{err}"
            );
        }
    }
    std::fs::remove_dir_all(&tmp).ok();
}

// ---- issue #17's messages: each says what is true and what to do ----

/// The messages a new user met that named the wrong fix, or said nothing: each now names the
/// problem and what works.
#[test]
fn messages_name_the_problem_and_what_works() {
    let demo = zoo("dt-hopper-demo.f16.safetensors");
    let cedt = zoo("hopper-medium-replay/cedt.safetensors");
    let dt = zoo("hopper-medium/dt.safetensors");
    let exported = g("dt_hopper.f32.policy.safetensors");
    let tmp = std::env::temp_dir().join(format!("cedm-cli-msgs-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    // one recorded episode without rewards
    let no_rewards = tmp.join("no-rewards.safetensors");
    let mut w = cedm_tensorfile::Writer::new();
    w.f32("observations", &[50, 11], &vec![0.1; 50 * 11]);
    std::fs::write(&no_rewards, w.to_bytes().expect("bytes")).expect("write");
    let no_rewards = no_rewards.display().to_string();
    // 1500 two-step episodes: the zoo policy's held-out indices exist, its episodes do not
    let many = two_step_episodes(&tmp.join("many.safetensors"));
    for (args, says, not) in [
        // the bundled demo has no bins: eval says what runs it instead
        (
            vec!["eval", "--policy", &demo],
            "`cedm rollout` and `cedm run` run it and report its returns",
            "re-export",
        ),
        // an exported policy has no held-out targets (it said "0 held-out targets (0..0)")
        (
            vec!["eval", "--policy", &exported, "--target", "heldout:0"],
            "heldout:0: this policy carries no held-out targets (only `python -m cedm_export train` writes them",
            "0..0",
        ),
        // a FILE target without rewards for a DT: the rewards are missing, not a velocity
        (
            vec!["eval", "--policy", &dt, "--target", &no_rewards],
            "the file has no 'rewards' tensor to sum: give a recorded episode with its rewards",
            "for a velocity target",
        ),
        (
            vec!["eval", "--policy", &dt, "--target", "velocity:1"],
            "a velocity target has none: use a histogram kind",
            "rewards' tensor",
        ),
        // eval has no --episodes all: it names the command that has
        (
            vec![
                "eval",
                "--policy",
                &cedt,
                "--eace-dataset",
                &many,
                "--episodes",
                "1",
            ],
            "or `cedm eace --episodes all` (eval's --eace-dataset takes the held-out episodes only)",
            "or --episodes all",
        ),
        (
            vec!["eace", "--policy", &cedt, "--dataset", &many],
            "or --episodes all",
            "`cedm eace",
        ),
        (
            vec!["eval", "--policy", &cedt, "--threads", "5000"],
            "--threads 5000: give 1 to 1024 threads",
            "panicked",
        ),
    ] {
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!err.contains(not), "{args:?}: {err}");
    }
    std::fs::remove_dir_all(&tmp).ok();
}

/// eval reports the threads that ran (no more than its episodes), and a target mostly outside
/// the policy's bins gets a note in the text and the JSON.
#[test]
fn eval_reports_its_threads_and_a_target_outside_the_bins() {
    let cedt = zoo("hopper-medium-replay/cedt.safetensors");
    let base = ["eval", "--policy", &cedt, "--episodes", "2"];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        let (ok, out, err) = cedm(&a);
        assert!(ok, "{a:?}: {err}");
        out
    };
    let out = with(&["--threads", "1000", "--target", "velocity:0:1000", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert_eq!(v["threads"].as_u64(), Some(2), "{}", v["threads"]);
    let note = v["target"]["note"].as_str().expect("a note");
    assert!(
        note.contains("of the 1000 steps of target velocity 0 m/s (std 1000) have an x-velocity outside the policy's bins"),
        "{note}"
    );
    let text = with(&["--threads", "1000", "--target", "velocity:0:1000"]);
    assert!(
        text.contains("\nnote: ") && text.contains(" steps on 2 threads\n"),
        "{text}"
    );
    // the policy's own target lies inside its bins: no note
    let v: serde_json::Value = serde_json::from_str(&with(&["--json"])).expect("json");
    assert!(v["target"].get("note").is_none(), "{}", v["target"]);
    // a recorded episode with half its x-velocities (observation 5) far outside: a note too
    let tmp = std::env::temp_dir().join(format!("cedm-cli-outside-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let file = tmp.join("half-outside.safetensors");
    let mut obs = vec![0.1f32; 40 * 11];
    (0..40).for_each(|t| obs[t * 11 + 5] = if t % 2 == 0 { 100.0 } else { 0.5 });
    let mut w = cedm_tensorfile::Writer::new();
    w.f32("observations", &[40, 11], &obs)
        .f32("rewards", &[40], &[1.0; 40]);
    std::fs::write(&file, w.to_bytes().expect("bytes")).expect("write");
    let out = with(&["--target", file.to_str().expect("utf8"), "--json"]);
    std::fs::remove_dir_all(&tmp).ok();
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let note = v["target"]["note"]
        .as_str()
        .expect("a note for a FILE target");
    assert!(note.starts_with("20 of the 40 steps of target "), "{note}");
}

/// `bench` says when the kernels asked for are not the ones that ran, and when its p99.9 is the
/// maximum for lack of samples.
#[test]
fn bench_says_which_kernels_ran_and_when_p999_is_the_max() {
    let demo = zoo("dt-hopper-demo.f16.safetensors");
    let (ok, out, err) = cedm(&[
        "bench",
        "--policy",
        &demo,
        "--steps",
        "50",
        "--warmup",
        "0",
        "--kernels",
        "avx512-bf16",
    ]);
    if err.contains("this CPU cannot run the avx512-bf16 kernels") {
        eprintln!("note: no AVX512-BF16 here; the kernel note is not checked");
    } else {
        assert!(ok, "{err}");
        assert!(
            err.contains("--kernels avx512-bf16 changes only bf16-stored weights")
                && err.contains("it runs the avx512 kernels"),
            "{err}"
        );
        assert!(out.contains("avx512 kernels"), "{out}");
    }
    let (ok, out, err) = cedm(&["bench", "--policy", &demo, "--steps", "50", "--warmup", "0"]);
    assert!(ok, "{err}");
    assert!(out.contains("(the max: under 1000 samples)"), "{out}");
    let (ok, out, err) = cedm(&[
        "bench", "--policy", &demo, "--steps", "1000", "--warmup", "0",
    ]);
    assert!(ok, "{err}");
    assert!(!out.contains("the max: under"), "{out}");
    assert!(!err.contains("note:"), "{err}");
}

// ---- every subcommand into a closed pipe (`cedm ... | head -c1`) -------------------------------

/// Runs `cedm args` with its stdout a pipe whose reading end is closed before the command
/// writes (as `| head -c1` leaves it once it has its byte), `stdin` on its standard input; the
/// status and stderr.
fn into_closed_pipe(args: &[&str], stdin: &[u8]) -> (std::process::ExitStatus, String) {
    use std::io::Write as _;
    use std::process::{Command, Stdio};
    let mut child = Command::new(env!("CARGO_BIN_EXE_cedm"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cedm starts");
    drop(child.stdout.take()); // the reader is gone
    let mut w = child.stdin.take().expect("stdin");
    // a command that reads no input may have exited already: its stdin is then closed too
    let _ = w.write_all(stdin);
    drop(w);
    let out = child.wait_with_output().expect("cedm ends");
    (
        out.status,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Every subcommand, text and JSON, exits 0 when its reader has gone: a closed pipe is not an
/// error, never a panic (`bench` printed with `println!` and died with exit 101).
#[test]
fn every_subcommand_into_a_closed_pipe_exits_cleanly() {
    let tmp = std::env::temp_dir().join(format!("cedm-cli-pipe-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let demo = zoo("dt-hopper-demo.f16.safetensors");
    let traj = zoo("hopper-demo.trajectory.safetensors");
    let cedt = zoo("hopper-medium-replay/cedt.safetensors");
    let held = zoo("hopper-medium-replay/cedt.heldout.safetensors");
    let sim = g("sim_hopper_long.safetensors");
    let out_file = tmp.join("random.safetensors").display().to_string();
    let mut hello = 4u32.to_le_bytes().to_vec();
    hello.extend_from_slice(&[1, 1, 0, 0]);
    let cases: Vec<(Vec<&str>, &[u8])> = vec![
        (vec!["--help"], b""),
        (vec!["--version"], b""),
        (vec!["inspect", &demo], b""),
        (vec!["inspect", &demo, "--json"], b""),
        (
            vec![
                "sim",
                "--env",
                "hopper",
                "--init-state",
                &sim,
                "--actions",
                &sim,
            ],
            b"",
        ),
        (vec!["rollout", "--policy", &demo, "--episodes", "1"], b""),
        (vec!["eval", "--policy", &cedt, "--episodes", "1"], b""),
        (vec!["eace", "--policy", &cedt, "--dataset", &held], b""),
        (vec!["metrics", "--p", "1,2", "--q", "2,1"], b""),
        (vec!["metrics", "--p", "1,2", "--q", "2,1", "--json"], b""),
        (
            vec![
                "datagen",
                "--env",
                "hopper",
                "--level",
                "random",
                "--transitions",
                "50",
                "--out",
                &out_file,
            ],
            b"",
        ),
        (vec!["data", "info", &held], b""),
        (vec!["bench", "--policy", &demo, "--steps", "50"], b""),
        (
            vec!["bench", "--policy", &demo, "--steps", "50", "--json"],
            b"",
        ),
        (vec!["bench-sim", "--env", "hopper", "--steps", "10"], b""),
        (
            vec!["replay", "--policy", &demo, "--trajectory", &traj],
            b"",
        ),
        (vec!["run", "--policy", &demo, "--episodes", "1"], b""),
        (vec!["serve", "--policy", &demo, "--stdio"], &hello),
    ];
    // mujoco-diff needs the mujoco22 feature and MuJoCo 2.2.2 (deploy/tests/mujoco.rs)
    #[cfg(feature = "mujoco22")]
    let cases = {
        let mut cases = cases;
        if cedm_sim::Locomotion::on(cedm_sim::Task::Walker2d, cedm_sim::Mujoco::V22).is_ok() {
            cases.push((
                vec!["mujoco-diff", "--env", "walker2d", "--steps", "5"],
                b"",
            ));
        }
        cases
    };
    for (args, stdin) in cases {
        let (status, err) = into_closed_pipe(&args, stdin);
        assert!(status.success(), "{args:?}: {status}: {err}");
        assert!(
            !err.contains("panicked") && !err.contains("Broken pipe"),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&tmp).ok();
}

/// One definition of a file's episodes: those a terminal or a timeout ends, and a trailing
/// partial episode (rows after the last end, as a file cut to a size has) said but never counted.
/// `data info`, `replay --trajectory` and `eval --target` once said 158, 159 and 158 of one file.
#[test]
fn data_info_replay_and_eval_count_episodes_alike() {
    let dir = std::env::temp_dir().join(format!("cedm-partial-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let path = dir.join("three-and-a-bit.safetensors");
    // three episodes of 5 steps (the first two end at a fall, the third at a timeout), then 4
    // steps that nothing ends
    let n = 19;
    let terminals: Vec<u8> = (0..n).map(|i| u8::from(i == 4 || i == 9)).collect();
    let timeouts: Vec<u8> = (0..n).map(|i| u8::from(i == 14)).collect();
    let mut w = cedm_tensorfile::Writer::new();
    w.f32("observations", &[n, 11], &vec![0.1; n * 11])
        .f32("actions", &[n, 3], &vec![0.0; n * 3])
        .f32("rewards", &[n], &vec![1.0; n])
        .u8("terminals", &[n], &terminals)
        .u8("timeouts", &[n], &timeouts)
        .meta("dataset", serde_json::json!({"env": "hopper"}));
    std::fs::write(&path, w.to_bytes().expect("bytes")).expect("write");
    let (f, dt) = (
        path.to_str().expect("utf8"),
        zoo("hopper-medium/dt.safetensors"),
    );
    let said = "3 episodes (and a trailing partial episode of 4 steps, not counted)";

    let (ok, out, err) = cedm(&["data", "info", f]);
    assert!(ok && out.contains(said), "data info: {out}{err}");
    let (ok, out, err) = cedm(&["data", "info", f, "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert_eq!(
        (v["episodes"].as_u64(), v["partial_episode_steps"].as_u64()),
        (Some(3), Some(4))
    );
    for args in [
        vec!["replay", "--policy", &dt, "--trajectory", f],
        vec!["eval", "--policy", &dt, "--target", f, "--episodes", "1"],
    ] {
        let (ok, _, err) = cedm(&args);
        assert!(
            !ok && err.contains(&format!("is not one recorded episode: it holds {said}")),
            "{}: {err}",
            args[0]
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The bins a velocity target is refused against are printed as applied: the largest edge
/// shown is accepted, the next float above it refused (a bound rounded to two places refused
/// velocities it showed as inside) (#29 item 12a).
#[test]
fn a_velocity_target_is_refused_at_the_bound_it_prints() {
    let policy = zoo("hopper-medium-replay/cedt.safetensors");
    let eval = |v: &str| {
        cedm(&[
            "eval",
            "--policy",
            &policy,
            "--target",
            &format!("velocity:{v}"),
            "--episodes",
            "1",
            "--threads",
            "1",
        ])
    };
    let (ok, _, err) = eval("1e9");
    assert!(!ok, "{err}");
    let shown = err
        .split_once("bins [")
        .and_then(|(_, r)| r.split_once(']'))
        .map(|(b, _)| b.to_string())
        .unwrap_or_else(|| panic!("no bins in {err}"));
    let (lo, hi) = shown.split_once(", ").expect("lo, hi");
    let hi: f64 = hi.parse().expect("hi");
    assert!(lo.parse::<f64>().is_ok(), "{shown}");
    let (ok, _, err) = eval(&hi.to_string());
    assert!(ok, "velocity:{hi}, the bound shown, refused: {err}");
    let above = f64::from_bits(hi.to_bits() + 1);
    let (ok, _, err) = eval(&above.to_string());
    assert!(
        !ok && err.contains("lies outside"),
        "velocity:{above}: {err}"
    );
}

/// A policy file that names an env whose dims are not its own is said to be inconsistent; it
/// is not advised to choose the env it names (#29 item 12c).
#[test]
fn a_policy_naming_another_envs_dims_is_inconsistent() {
    let tmp = std::env::temp_dir().join(format!("cedm-cli-inconsistent-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let demo = std::fs::read(zoo("dt-hopper-demo.f16.safetensors")).expect("demo");
    let odd = tmp.join("walker-says-hopper-dims.safetensors");
    let bytes = cedm_tests::rebuild(&demo, |w| {
        let c = w.metadata["config"].replace("\"env\": \"hopper\"", "\"env\": \"walker2d\"");
        w.meta("config", c);
    });
    std::fs::write(&odd, bytes).expect("write");
    let odd = odd.display().to_string();
    for args in [
        vec!["rollout", "--policy", &odd],
        vec!["rollout", "--policy", &odd, "--env", "walker2d"],
        vec!["rollout", "--policy", &odd, "--env", "hopper"],
    ] {
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{args:?}");
        assert!(
            err.contains("says it was made for walker2d")
                && err.contains("the file is inconsistent"),
            "{args:?}: {err}"
        );
        assert!(!err.contains("choose --env walker2d"), "{args:?}: {err}");
    }
    // its dims are hopper's: forced, it runs there
    let (ok, _, err) = cedm(&[
        "rollout",
        "--policy",
        &odd,
        "--env",
        "hopper",
        "--force-env",
        "--episodes",
        "1",
    ]);
    assert!(ok, "{err}");
    std::fs::remove_dir_all(&tmp).ok();
}

/// A dataset of another env with other dims is said to be so, without advising --force-env,
/// which cannot make it fit (#29 item 12d).
#[test]
fn a_dataset_of_another_envs_dims_is_not_offered_force_env() {
    let tmp = std::env::temp_dir().join(format!("cedm-cli-otherdims-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("tmp");
    let walker = tmp.join("walker.safetensors");
    let mut w = cedm_tensorfile::Writer::new();
    let n = 4;
    w.f32("observations", &[n, 17], &vec![0.5; n * 17])
        .f32("actions", &[n, 6], &vec![0.0; n * 6])
        .f32("rewards", &[n], &vec![1.0; n])
        .u8("terminals", &[n], &[0, 0, 0, 1])
        .u8("timeouts", &[n], &[0; 4])
        .meta("dataset", serde_json::json!({"env": "walker2d"}));
    std::fs::write(&walker, w.to_bytes().expect("bytes")).expect("write");
    let walker = walker.display().to_string();
    let demo = zoo("dt-hopper-demo.f16.safetensors");
    for force in [false, true] {
        let mut args = vec!["eace", "--policy", &demo, "--dataset", &walker];
        if force {
            args.push("--force-env");
        }
        let (ok, _, err) = cedm(&args);
        assert!(!ok, "{args:?}");
        assert!(err.contains("no flag makes it fit"), "{args:?}: {err}");
        assert!(!err.contains("--force-env"), "{args:?}: {err}");
    }
    std::fs::remove_dir_all(&tmp).ok();
}

/// A command whose output is its result fails, saying so, when stdout is closed (`>&-`: it
/// used to exit 0 having written nothing); a reader that goes away (`| head`) stays quiet and
/// successful (#29 item 12j).
#[test]
fn a_closed_stdout_is_an_error_and_a_closed_pipe_is_not() {
    use std::process::{Command, Stdio};
    let demo = zoo("dt-hopper-demo.f16.safetensors");
    let cedm_bin = env!("CARGO_BIN_EXE_cedm");
    for args in [
        vec!["rollout", "--policy", &demo, "--json", "--episodes", "1"],
        vec!["inspect", &demo, "--json"],
        vec!["serve", "--policy", &demo, "--stdio"],
    ] {
        let out = Command::new("sh")
            .arg("-c")
            .arg("exec \"$0\" \"$@\" >&-")
            .arg(cedm_bin)
            .args(&args)
            .stdin(Stdio::null())
            .output()
            .expect("sh runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{args:?} exited 0 with stdout closed: {err}"
        );
        assert!(err.contains("stdout is closed"), "{args:?}: {err}");
    }
    // a pipe whose reader is gone before the output is written: no error
    let mut child = Command::new(cedm_bin)
        .args(["rollout", "--policy", &demo, "--json", "--episodes", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cedm runs");
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("exit");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.trim().is_empty() || !err.contains("error"), "{err}");
}
