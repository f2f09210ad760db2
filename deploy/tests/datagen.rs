//! `cedm datagen` and `cedm data info` end to end at small sizes: every level, determinism for a
//! seed, and what a dataset must satisfy (episode ends, action range, states behind observations).

use std::path::{Path, PathBuf};

use cedm_tests::read_arrays;

fn cedm(args: &[&str]) -> (bool, String, String) {
    cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), args)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cedm-datagen-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn make(dir: &Path, cache: &Path, level: &str, n: &str, seed: &str) -> PathBuf {
    let out = dir.join(format!("{level}-{seed}.safetensors"));
    let (ok, _, err) = cedm(&[
        "datagen",
        "--env",
        "hopper",
        "--level",
        level,
        "--transitions",
        n,
        "--seed",
        seed,
        "--iterations",
        "12",
        "--cache",
        cache.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(ok, "datagen {level}: {err}");
    out
}

/// Episode ends, action range and the qpos/qvel behind each observation.
fn check_dataset(path: &Path, n: Option<usize>) -> serde_json::Value {
    let a = read_arrays(&std::fs::read(path).expect("read"));
    let (obs, oshape) = &a["observations"];
    let (act, _) = &a["actions"];
    let (term, _) = &a["terminals"];
    let (tout, _) = &a["timeouts"];
    let (qpos, qshape) = &a["infos/qpos"];
    let (next, _) = &a["next_observations"];
    let rows = oshape[0];
    if let Some(n) = n {
        assert_eq!(rows, n, "{}", path.display());
    }
    assert!(
        act.iter().all(|v| (-1.0..=1.0).contains(v)),
        "actions outside [-1, 1]"
    );
    let (s, nq) = (oshape[1], qshape[1]);
    let mut len = 0;
    for i in 0..rows {
        // the observation is qpos[1:] ++ clip(qvel) of the recorded pre-step state
        for j in 0..nq - 1 {
            assert_eq!(
                obs[i * s + j],
                qpos[i * nq + j + 1],
                "row {i}: obs vs infos/qpos"
            );
        }
        len += 1;
        assert!(
            !(term[i] == 1.0 && tout[i] == 1.0),
            "row {i}: terminal and timeout"
        );
        if term[i] == 1.0 || tout[i] == 1.0 {
            assert!(len <= 1000);
            len = 0;
        } else if i + 1 < rows {
            assert_eq!(
                &next[i * s..(i + 1) * s],
                &obs[(i + 1) * s..(i + 2) * s],
                "row {i}: next_obs mid-episode"
            );
        }
    }
    let (ok, out, err) = cedm(&["data", "info", path.to_str().expect("utf8"), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    for k in [
        "episodes",
        "return_mean",
        "normalized_mean",
        "best_episode",
        "feature",
    ] {
        assert!(!v[k].is_null(), "data info lacks {k}");
    }
    assert_eq!(
        v["feature"]["histogram"]
            .as_array()
            .map(|h| h.iter().filter_map(|c| c.as_u64()).sum::<u64>()),
        Some(rows as u64)
    );
    v
}

#[test]
fn every_level_at_small_size() {
    let dir = tmp("levels");
    let cache = dir.join("cache");
    let random = check_dataset(&make(&dir, &cache, "random", "3000", "1"), Some(3000));
    let medium = check_dataset(&make(&dir, &cache, "medium", "3000", "1"), Some(3000));
    let expert = check_dataset(&make(&dir, &cache, "expert", "3000", "1"), Some(3000));
    let replay = check_dataset(&make(&dir, &cache, "medium-replay", "100000", "1"), None);
    let me = check_dataset(&make(&dir, &cache, "medium-expert", "2000", "1"), None);
    let r = |v: &serde_json::Value| v["return_mean"].as_f64().expect("mean");
    println!(
        "hopper returns: random {:.1} medium {:.1} expert {:.1} replay {:.1}",
        r(&random),
        r(&medium),
        r(&expert),
        r(&replay)
    );
    assert!(
        r(&expert) > r(&medium),
        "the expert level beats the medium level"
    );
    assert!(
        r(&medium) > r(&random),
        "a trained policy beats random actions"
    );
    assert!(
        me["transitions"].as_u64().expect("n") > 2000
            && me["transitions"].as_u64().expect("n") <= 4000
    );
    assert_eq!(medium["metadata"]["level"], "medium");
    assert!(medium["metadata"]["medium_iteration"].as_u64().is_some());
    // the cache holds the training run, which later levels reused
    assert!(std::fs::read_dir(&cache).expect("cache").count() == 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn same_seed_gives_a_byte_identical_file() {
    let dir = tmp("determinism");
    let a = make(&dir, &dir.join("cache-a"), "medium", "2000", "7");
    let bytes_a = std::fs::read(&a).expect("a");
    std::fs::remove_file(&a).expect("rm");
    let b = make(&dir, &dir.join("cache-b"), "medium", "2000", "7"); // trains again from scratch
    assert_eq!(
        bytes_a,
        std::fs::read(&b).expect("b"),
        "same seed, different bytes"
    );
    let c = make(&dir, &dir.join("cache-b"), "medium", "2000", "8");
    assert_ne!(bytes_a, std::fs::read(&c).expect("c"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn datagen_refuses_bad_requests_without_overwriting() {
    let dir = tmp("refuse");
    let out = dir.join("x.safetensors");
    std::fs::write(&out, b"the user's file").expect("write");
    let o = out.to_str().expect("utf8");
    for (args, needle) in [
        (
            vec![
                "datagen", "--env", "hopper", "--level", "random", "--out", o,
            ],
            "--force",
        ),
        (
            vec![
                "datagen", "--env", "hopper", "--level", "superb", "--out", "y",
            ],
            "[possible values: random, medium, medium-replay, expert, medium-expert]",
        ),
        (
            vec!["datagen", "--env", "ant", "--level", "random", "--out", "y"],
            "[possible values: halfcheetah, hopper, walker2d]",
        ),
        (vec!["data", "info", o], "not a readable safetensors"),
    ] {
        let (ok, _, err) = cedm(&args);
        assert!(!ok && err.contains(needle), "{args:?}: {err}");
    }
    assert_eq!(
        std::fs::read(&out).expect("still there"),
        b"the user's file"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
