//! Fuzzing the file loaders of `cedm` through the binary: trajectories (`cedm replay`),
//! datasets (`cedm eace`, `cedm data info`, `cedm sim --dataset`) and sim states and actions
//! (`cedm sim`), each fed mutated corpus files (tests/fuzz-corpus/: truncation, bit flips, a bad
//! header length, keys dropped or renamed, lengths and columns that disagree, other dtypes,
//! NaN/Inf/huge values, all-terminal or no-terminal episodes, huge shapes in the header,
//! metadata dropped or naming another env) and the other kinds of file in their place.
//!
//! The property: `cedm` exits 0, or 1 with a message; never a panic (exit 101) or a signal.
//! One case is one process, so these targets run a quarter of `FUZZ_CASES`.

use std::path::PathBuf;
use std::process::Command;

use cedm_tests::fuzz::{self, corpus, corpus_dir, data};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cedm-fuzz-files-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn policy() -> String {
    corpus_dir()
        .join("policy/dt_hopper.f16.policy.safetensors")
        .display()
        .to_string()
}

/// Run `cedm args`: exit 0, or 1 with a message on stderr.
fn refuses_or_runs(args: &[&str]) -> Result<(), TestCaseError> {
    let out = Command::new(env!("CARGO_BIN_EXE_cedm"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("cedm runs");
    let err = String::from_utf8_lossy(&out.stderr);
    match out.status.code() {
        Some(0) => Ok(()),
        Some(1) if err.trim().len() > 10 && !err.contains("panicked") => Ok(()),
        c => Err(TestCaseError::fail(format!(
            "cedm {} exited {c:?}: {err}",
            args.join(" ")
        ))),
    }
}

/// The seeds a loader is fed: its own kind of file, most often, and the others.
fn seeds() -> Vec<(&'static str, Vec<u8>)> {
    [
        "trajectory.safetensors",
        "dataset.safetensors",
        "init.safetensors",
        "actions.safetensors",
        "ars.safetensors",
    ]
    .iter()
    .map(|n| (*n, corpus(n)))
    .collect()
}

fn target(name: &str, own: usize, args: impl Fn(&str) -> Vec<String>) {
    let seeds = seeds();
    let dir = tmp(name);
    let file = dir.join("input.safetensors");
    let pick = prop_oneof![4 => Just(own), 1 => 0..seeds.len()];
    fuzz::run(name, 4, (pick, data::mutation()), |(i, m)| {
        let bytes = data::apply(&seeds[i].1, &m);
        std::fs::write(&file, &bytes).expect("write");
        let a = args(&file.display().to_string());
        let a: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
        refuses_or_runs(&a).map_err(|e| TestCaseError::fail(format!("{} {m:?}: {e}", seeds[i].0)))
    });
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fuzz_replay_trajectory() {
    let p = policy();
    target("replay_trajectory", 0, |f| {
        ["replay", "--policy", &p, "--trajectory", f, "--json"]
            .map(String::from)
            .to_vec()
    });
}

#[test]
fn fuzz_eace_dataset() {
    let p = policy();
    target("eace_dataset", 1, |f| {
        ["eace", "--policy", &p, "--dataset", f, "--episodes", "all"]
            .map(String::from)
            .to_vec()
    });
}

#[test]
fn fuzz_data_info() {
    target("data_info", 1, |f| {
        ["data", "info", f].map(String::from).to_vec()
    });
}

#[test]
fn fuzz_sim_state_and_actions() {
    let init = corpus_dir().join("init.safetensors").display().to_string();
    let acts = corpus_dir()
        .join("actions.safetensors")
        .display()
        .to_string();
    // the mutated file as the state one time in two, as the actions the other
    target("sim_state", 2, |f| {
        [
            "sim",
            "--env",
            "hopper",
            "--init-state",
            f,
            "--actions",
            &acts,
        ]
        .map(String::from)
        .to_vec()
    });
    target("sim_actions", 3, |f| {
        [
            "sim",
            "--env",
            "hopper",
            "--init-state",
            &init,
            "--actions",
            f,
        ]
        .map(String::from)
        .to_vec()
    });
}

#[test]
fn fuzz_sim_dataset_row() {
    // row 3 of the seed's 18, inside its first episode (rows 0..6)
    target("sim_dataset", 1, |f| {
        ["sim", "--dataset", f, "--row", "3", "--json"]
            .map(String::from)
            .to_vec()
    });
}

#[test]
fn every_seed_is_accepted_where_it_belongs() {
    let (p, c) = (policy(), |n: &str| {
        corpus_dir().join(n).display().to_string()
    });
    for args in [
        vec![
            "replay",
            "--policy",
            &p,
            "--trajectory",
            &c("trajectory.safetensors"),
        ],
        vec![
            "eace",
            "--policy",
            &p,
            "--dataset",
            &c("dataset.safetensors"),
            "--episodes",
            "all",
        ],
        vec!["data", "info", &c("dataset.safetensors")],
        vec!["sim", "--dataset", &c("dataset.safetensors"), "--row", "3"],
        vec![
            "sim",
            "--env",
            "hopper",
            "--init-state",
            &c("init.safetensors"),
            "--actions",
            &c("actions.safetensors"),
        ],
    ] {
        let (ok, _, err) = cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), &args);
        assert!(ok, "cedm {}: {err}", args.join(" "));
    }
}

/// Issue #10's "an ARS cache file of the wrong shape panics in sim/src/datagen.rs": a cached run
/// of Walker2d's dimensions under a Hopper name made `cedm datagen` panic in
/// `LinearPolicy::act`; it is now noted as unusable, naming the dimensions, and trained again.
#[test]
fn regression_datagen_with_a_cache_of_another_env() {
    let dir = tmp("ars-wrong-env");
    let cache = dir.join("ars");
    std::fs::create_dir_all(&cache).expect("cache dir");
    let mut f = data::File::parse(&corpus("ars.safetensors"));
    for t in f.tensors.iter_mut() {
        match t.0.as_str() {
            "w" => t.2 = vec![2, 6, 17],
            "mu" | "sigma" => t.2 = vec![2, 17],
            _ => continue,
        }
        let n: usize = t.2.iter().product();
        t.3 = data::encode(t.1, &vec![0.5; n]);
    }
    std::fs::write(cache.join("ars-hopper-seed0-it2.safetensors"), f.to_bytes()).expect("write");
    let out = dir.join("out.safetensors");
    let (c, o) = (cache.display().to_string(), out.display().to_string());
    let r = Command::new(env!("CARGO_BIN_EXE_cedm"))
        .args([
            "datagen",
            "--env",
            "hopper",
            "--level",
            "medium",
            "--transitions",
            "50",
            "--iterations",
            "2",
            "--cache",
            &c,
            "--out",
            &o,
        ])
        .output()
        .expect("cedm runs");
    let err = String::from_utf8_lossy(&r.stderr);
    // two iterations may not make distinct levels: a clean refusal then, never a panic
    assert!(
        matches!(r.status.code(), Some(0 | 1)) && !err.contains("panicked"),
        "{err}"
    );
    assert!(
        err.contains("17-dim observations to 6 actions; hopper has 11 and 3"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
