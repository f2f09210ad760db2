//! `cedm datagen` and `cedm data info` end to end at small sizes: every level, determinism for a
//! seed, what a dataset must satisfy on every key it holds (shapes, dtypes, the states behind the
//! observations, episode ends, ranges), medium-expert's order, and data info's histogram.

use std::path::{Path, PathBuf};

use cedm_sim::{Env, Locomotion, Task};
use cedm_tensorfile::Dtype;
use cedm_tests::read_arrays_f64;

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
    make_with(dir, cache, level, n, seed, &[])
}

/// `cedm datagen` of a Hopper level with 12 ARS iterations, and `extra` flags, into `dir`.
fn make_with(
    dir: &Path,
    cache: &Path,
    level: &str,
    n: &str,
    seed: &str,
    extra: &[&str],
) -> PathBuf {
    let out = dir.join(format!("{level}-{seed}{}.safetensors", extra.join("")));
    let (c, o) = (cache.to_str().expect("utf8"), out.to_str().expect("utf8"));
    let mut args = vec![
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
        c,
        "--out",
        o,
    ];
    args.extend_from_slice(extra);
    let (ok, _, err) = cedm(&args);
    assert!(ok, "datagen {level}: {err}");
    out
}

/// The keys a generated dataset holds, with their dtypes: a key added to `Dataset::to_bytes`
/// fails [`check_dataset`] until its invariants are checked there too.
const KEYS: [(&str, Dtype); 8] = [
    ("observations", Dtype::F32),
    ("actions", Dtype::F32),
    ("rewards", Dtype::F32),
    ("next_observations", Dtype::F32),
    ("terminals", Dtype::U8),
    ("timeouts", Dtype::U8),
    ("infos/qpos", Dtype::F64),
    ("infos/qvel", Dtype::F64),
];

/// Hopper-v4's health check (`sim/src/locomotion.rs`, Gymnasium's `hopper_v4.py`): on the state
/// after a step, which a `terminals` row ends on and any other row does not.
fn hopper_healthy(qpos_tail: &[f64], qvel: &[f64]) -> bool {
    // qpos_tail is qpos[1:] = (z, angle, joints...)
    let (z, angle) = (qpos_tail[0], qpos_tail[1]);
    let state_ok = qpos_tail[1..]
        .iter()
        .chain(qvel)
        .all(|&v| -100.0 < v && v < 100.0);
    state_ok && 0.7 < z && -0.2 < angle && angle < 0.2
}

/// The invariants of every key of a Hopper dataset written by `cedm datagen`, exact where the
/// claim is exact, then `cedm data info` over it. Returns data info's JSON.
fn check_dataset(path: &Path, n: Option<usize>) -> serde_json::Value {
    let bytes = std::fs::read(path).expect("read");
    let file = cedm_tensorfile::File::parse(&bytes).expect("parses");
    let mut names: Vec<String> = file.tensors().into_iter().map(|(k, _)| k).collect();
    names.sort();
    let mut want: Vec<String> = KEYS.iter().map(|(k, _)| k.to_string()).collect();
    want.sort();
    assert_eq!(names, want, "{}: the keys", path.display());
    for (k, dtype) in KEYS {
        let t = file.tensor(k).expect("present");
        assert_eq!(t.dtype(), dtype, "{k}: dtype");
    }
    let a = read_arrays_f64(&bytes);
    let sp = Locomotion::new(Task::Hopper).expect("env").spec();
    let (s, act_dim, nq, nv) = (sp.obs_dim, sp.act_dim, sp.nq, sp.nv);
    let rows = a["rewards"].1[0];
    if let Some(n) = n {
        assert_eq!(rows, n, "{}", path.display());
    }
    for (k, shape) in [
        ("observations", vec![rows, s]),
        ("next_observations", vec![rows, s]),
        ("actions", vec![rows, act_dim]),
        ("rewards", vec![rows]),
        ("terminals", vec![rows]),
        ("timeouts", vec![rows]),
        ("infos/qpos", vec![rows, nq]),
        ("infos/qvel", vec![rows, nv]),
    ] {
        assert_eq!(a[k].1, shape, "{k}: shape");
        assert!(a[k].0.iter().all(|v| v.is_finite()), "{k}: NaN or Inf");
    }
    let col = |k: &str| a[k].0.as_slice();
    let (obs, next, act, rew) = (
        col("observations"),
        col("next_observations"),
        col("actions"),
        col("rewards"),
    );
    let (term, tout, qpos, qvel) = (
        col("terminals"),
        col("timeouts"),
        col("infos/qpos"),
        col("infos/qvel"),
    );
    let row = |v: &'_ [f64], w: usize, i: usize| -> Vec<f64> { v[i * w..(i + 1) * w].to_vec() };
    assert!(
        act.iter().all(|v| (-1.0..=1.0).contains(v)),
        "actions outside [-1, 1]"
    );
    // the states are float64 as MuJoCo holds them, not float32 values widened
    assert!(
        qvel.iter().any(|&v| v as f32 as f64 != v) && qpos.iter().any(|&v| v as f32 as f64 != v),
        "infos/qpos or infos/qvel holds only float32 values"
    );
    let mut len = 0;
    for i in 0..rows {
        // the observation is (qpos[1:] ++ clip(qvel, -10, 10)) of the state before the step,
        // rounded once to float32
        let want: Vec<f64> = qpos[i * nq + 1..(i + 1) * nq]
            .iter()
            .copied()
            .chain(row(qvel, nv, i).iter().map(|v| v.clamp(-10.0, 10.0)))
            .map(|v| v as f32 as f64)
            .collect();
        assert_eq!(
            row(obs, s, i),
            want,
            "row {i}: observations vs infos/qpos, infos/qvel"
        );
        for (k, v) in [("terminals", term[i]), ("timeouts", tout[i])] {
            assert!(v == 0.0 || v == 1.0, "row {i}: {k} = {v}");
        }
        assert!(
            !(term[i] == 1.0 && tout[i] == 1.0),
            "row {i}: terminal and timeout"
        );
        len += 1;
        let next_row = row(next, s, i);
        let healthy = hopper_healthy(&next_row[..nq - 1], &next_row[nq - 1..]);
        if term[i] == 1.0 {
            // (a velocity the observation clipped at 10 may be the one beyond 100)
            let clipped = next_row[nq - 1..].iter().any(|v| v.abs() == 10.0);
            assert!(
                len <= sp.max_steps && (!healthy || clipped),
                "row {i}: terminal"
            );
        } else {
            // a transition that did not end at a fall ends in a healthy state, and only the
            // 1000th step of an episode times out
            assert!(healthy, "row {i}: unhealthy, not terminal");
            assert_eq!(
                tout[i] == 1.0,
                len == sp.max_steps,
                "row {i}: timeout at {len}"
            );
        }
        if term[i] == 1.0 || tout[i] == 1.0 {
            len = 0;
        } else if i + 1 < rows {
            assert_eq!(
                next_row,
                row(obs, s, i + 1),
                "row {i}: next_observations mid-episode"
            );
        }
        assert!(rew[i].is_finite());
    }
    // the states, actions and rewards agree with the simulator: replayed from the first row of
    // an episode, every recorded observation, reward and state comes back bit for bit
    let starts: Vec<usize> = std::iter::once(0)
        .chain(
            (0..rows - 1)
                .filter(|&i| term[i] == 1.0 || tout[i] == 1.0)
                .map(|i| i + 1),
        )
        .collect();
    for &row in [
        starts[0],
        starts[starts.len() / 2],
        starts[starts.len() - 1],
    ]
    .iter()
    {
        let d = sim_drift(path, row);
        for k in ["max_obs", "max_reward", "max_state"] {
            assert_eq!(
                d[k].as_f64(),
                Some(0.0),
                "{}: row {row}: {k}: {d}",
                path.display()
            );
        }
        assert_eq!(d["terminations_agree"], true, "row {row}: {d}");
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
    let hist: Vec<u64> = serde_json::from_value(v["feature"]["histogram"].clone()).expect("hist");
    assert_eq!(hist.iter().sum::<u64>(), rows as u64);
    assert!(
        hist.iter().filter(|&&c| c > 0).count() > 3,
        "the x-velocity spreads over more than 3 of 30 bins: {hist:?}"
    );
    v
}

/// `cedm sim --dataset path --row row --json`'s drift.
fn sim_drift(path: &Path, row: usize) -> serde_json::Value {
    let (p, r) = (path.to_str().expect("utf8"), row.to_string());
    let (ok, out, err) = cedm(&["sim", "--dataset", p, "--row", &r, "--json"]);
    assert!(ok, "sim --dataset {p} --row {r}: {err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    v["drift"].clone()
}

/// Every key's rows `..k` of two datasets, equal bit for bit.
fn same_rows(a: &Path, b: &Path, k: usize) {
    let (a, b) = (
        read_arrays_f64(&std::fs::read(a).expect("a")),
        read_arrays_f64(&std::fs::read(b).expect("b")),
    );
    for (key, _) in KEYS {
        let w: usize = a[key].1[1..].iter().product();
        let (x, y) = (&a[key].0, &b[key].0);
        if let Some(i) = (0..k).find(|&i| x[i * w..(i + 1) * w] != y[i * w..(i + 1) * w]) {
            panic!(
                "{key}: row {i} of the first {k} differs: {:?} vs {:?}",
                &x[i * w..(i + 1) * w],
                &y[i * w..(i + 1) * w]
            );
        }
    }
}

#[test]
fn every_level_at_small_size() {
    let dir = tmp("levels");
    let cache = dir.join("cache");
    let random = check_dataset(&make(&dir, &cache, "random", "3000", "1"), Some(3000));
    let medium = check_dataset(&make(&dir, &cache, "medium", "3000", "1"), Some(3000));
    let expert = check_dataset(&make(&dir, &cache, "expert", "3000", "1"), Some(3000));
    let replay = check_dataset(&make(&dir, &cache, "medium-replay", "100000", "1"), None);
    let me_path = make(&dir, &cache, "medium-expert", "2000", "1");
    let me = check_dataset(&me_path, None);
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
    // medium-expert is medium cut after its last complete episode, then expert (D4RL's order):
    // its first rows are the medium file's (the same episodes: 2000 rows of medium are the first
    // 2000 of 3000), then 2000 of expert
    let medium_path = dir.join("medium-1.safetensors");
    let ends = read_arrays_f64(&std::fs::read(&medium_path).expect("medium"));
    let cut = (0..2000)
        .rev()
        .find(|&i| ends["terminals"].0[i] == 1.0 || ends["timeouts"].0[i] == 1.0)
        .map_or(0, |i| i + 1);
    assert!(cut > 0, "medium has a complete episode in 2000 rows");
    same_rows(&me_path, &medium_path, cut);
    assert_eq!(me["transitions"].as_u64(), Some(cut as u64 + 2000));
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

/// `--threads` changes nothing: 1, 2 and 3 threads write the same bytes, for the levels that
/// sample episodes (random; medium-expert, two policies) and the one ARS training writes
/// (medium-replay), each thread count training its own ARS run.
#[test]
fn any_number_of_threads_writes_the_same_bytes() {
    let dir = tmp("threads");
    for (level, n) in [
        ("random", "3000"),
        ("medium-expert", "3000"),
        ("medium-replay", "100000"),
    ] {
        let bytes: Vec<Vec<u8>> = ["1", "2", "3"]
            .iter()
            .map(|t| {
                let cache = dir.join(format!("cache-{t}"));
                let f = make_with(&dir, &cache, level, n, "5", &["--threads", t]);
                std::fs::read(f).expect("written")
            })
            .collect();
        assert!(bytes[0] == bytes[1], "{level}: 1 and 2 threads differ");
        assert!(bytes[0] == bytes[2], "{level}: 1 and 3 threads differ");
    }
    let (ok, _, err) = cedm(&[
        "datagen",
        "--env",
        "hopper",
        "--level",
        "random",
        "--threads",
        "0",
        "--out",
        "x",
    ]);
    assert!(
        !ok && err.contains("--threads 0: use at least one thread"),
        "{err}"
    );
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

/// A seed whose episode seeds would wrap past 2^64 is refused, as `rollout` refuses one (the same
/// check): `--seed 18446744073709551615` once gave an episode 1 that started where seed 0's
/// episode 0 does. The largest seed that leaves room (10 transitions: seeds up to seed +
/// 1,000,011) is taken.
#[test]
fn datagen_refuses_a_seed_whose_episode_seeds_wrap() {
    let dir = tmp("seed");
    let datagen = |seed: &str| {
        let out = dir.join(format!("{seed}.safetensors"));
        let o = out.to_str().expect("utf8");
        let args = [
            "datagen",
            "--env",
            "hopper",
            "--level",
            "random",
            "--transitions",
            "10",
            "--seed",
            seed,
            "--out",
            o,
        ];
        (cedm(&args), out)
    };
    let largest = u64::MAX - 1_000_011;
    for seed in [u64::MAX, largest + 1] {
        let ((ok, _, err), out) = datagen(&seed.to_string());
        assert!(!ok, "--seed {seed} accepted");
        assert!(
            err.contains("wrap around to 0")
                && err.contains(&format!("give a --seed of at most {largest}")),
            "--seed {seed}: {err}"
        );
        assert!(!out.exists(), "--seed {seed} wrote {}", out.display());
    }
    let ((ok, _, err), out) = datagen(&largest.to_string());
    assert!(ok && out.exists(), "--seed {largest}: {err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--force` replaces only a regular file: a fifo, or a symlink to a device, is refused even with
/// it (an output is a rename over its path, which once put a regular file where /dev/full was),
/// and left as it was; a symlink to a regular file is kept and the file it points to replaced.
/// Nothing here writes to a real device: the link to /dev/null is only ever looked at.
#[test]
fn force_replaces_only_regular_files() {
    let dir = tmp("force");
    let fifo = dir.join("a-fifo");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .expect("mkfifo");
    assert!(made.success(), "mkfifo");
    let null = dir.join("to-null");
    std::os::unix::fs::symlink("/dev/null", &null).expect("symlink");
    let datagen = |out: &Path| {
        let o = out.to_str().expect("utf8");
        let args = [
            "datagen",
            "--env",
            "hopper",
            "--level",
            "random",
            "--transitions",
            "10",
            "--out",
            o,
            "--force",
        ];
        cedm(&args)
    };
    for (path, needle) in [
        (&fifo, "is a fifo (named pipe)"),
        (
            &null,
            "is a symlink to /dev/null, which is a character device",
        ),
    ] {
        let (ok, _, err) = datagen(path);
        assert!(!ok, "{}: accepted", path.display());
        assert!(
            err.contains(needle) && err.contains("replaces only a regular file, even with --force"),
            "{}: {err}",
            path.display()
        );
    }
    use std::os::unix::fs::FileTypeExt as _;
    let fifo_type = std::fs::symlink_metadata(&fifo).expect("fifo").file_type();
    assert!(fifo_type.is_fifo(), "the fifo was replaced");
    let null_type = std::fs::symlink_metadata(&null).expect("link").file_type();
    assert!(null_type.is_symlink(), "the link to /dev/null was replaced");
    // a link to an old output: the link stays, the output behind it is replaced
    let old = dir.join("old.safetensors");
    std::fs::write(&old, b"an old output").expect("write");
    let link = dir.join("to-old");
    std::os::unix::fs::symlink(&old, &link).expect("symlink");
    let (ok, _, err) = datagen(&link);
    assert!(ok, "{err}");
    let link_type = std::fs::symlink_metadata(&link).expect("link").file_type();
    assert!(link_type.is_symlink(), "the link became a file");
    let written = std::fs::read(&old).expect("old");
    assert_ne!(
        written, b"an old output",
        "the file behind the link was not replaced"
    );
    assert_eq!(read_arrays_f64(&written)["observations"].1, [10, 11]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `data info`'s histogram against counts known by construction: an x-velocity (Hopper's
/// obs[5]) of `k + 0.5` on `k % 4 + 1` rows for each bin `k` of 30 over [0, 30], and the two end
/// values, which fall in the first and the last bin.
#[test]
fn data_info_histogram_counts_each_bin() {
    let dir = tmp("histogram");
    let info = |name: &str, xs: &[f32]| -> serde_json::Value {
        let (n, s) = (xs.len(), 11);
        let mut obs = vec![0.0f32; n * s];
        xs.iter().enumerate().for_each(|(i, &x)| obs[i * s + 5] = x);
        let mut timeouts = vec![0u8; n];
        timeouts[n - 1] = 1;
        let path = dir.join(name);
        let mut w = cedm_tensorfile::Writer::new();
        w.f32("observations", &[n, s], &obs)
            .f32("rewards", &[n], &vec![1.0; n])
            .u8("terminals", &[n], &vec![0; n])
            .u8("timeouts", &[n], &timeouts)
            .meta("dataset", serde_json::json!({"env": "hopper"}));
        std::fs::write(&path, w.to_bytes().expect("bytes")).expect("write");
        let (ok, out, err) = cedm(&["data", "info", path.to_str().expect("utf8"), "--json"]);
        assert!(ok, "{err}");
        serde_json::from_str(&out).expect("json")
    };
    let hist = |v: &serde_json::Value| -> Vec<u64> {
        serde_json::from_value(v["feature"]["histogram"].clone()).expect("hist")
    };
    let mut xs = vec![0.0f32, 30.0];
    for k in 0..30 {
        xs.extend(std::iter::repeat_n(k as f32 + 0.5, k % 4 + 1));
    }
    let mut want: Vec<u64> = (0..30).map(|k| (k % 4 + 1) as u64).collect();
    want[0] += 1;
    want[29] += 1;
    let v = info("hist.safetensors", &xs);
    assert_eq!(hist(&v), want);
    assert_eq!(
        (v["feature"]["min"].as_f64(), v["feature"]["max"].as_f64()),
        (Some(0.0), Some(30.0))
    );
    // a constant feature: every value in the middle bin, not an empty histogram
    let v = info("constant.safetensors", &[2.0; 9]);
    let mut want = vec![0u64; 30];
    want[15] = 9;
    assert_eq!(hist(&v), want);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `cedm sim --dataset D --row N` from a row inside an episode, with other actions, and its
/// refusals: a row out of range, a file without the states, a dataset of another env.
#[test]
fn sim_from_a_dataset_row() {
    let dir = tmp("sim-row");
    let data = make(&dir, &dir.join("cache"), "random", "3000", "4");
    let d = data.to_str().expect("utf8");
    let bytes = std::fs::read(&data).expect("dataset");
    let a = read_arrays_f64(&bytes);
    let ends: Vec<usize> = (0..3000)
        .filter(|&i| a["terminals"].0[i] == 1.0 || a["timeouts"].0[i] == 1.0)
        .collect();
    // a row inside an episode: MuJoCo's solver starts without the warm start the recording had
    // (qacc_warmstart is no D4RL key), which Hopper's states show only far below float32
    let mid = ends[0] + 1 + (ends[1] - ends[0]) / 2;
    let drift = sim_drift(&data, mid);
    assert_eq!(drift["end"].as_u64(), Some(ends[1] as u64 + 1), "{drift}");
    assert_eq!(
        drift["steps"].as_u64(),
        Some((ends[1] + 1 - mid) as u64),
        "{drift}"
    );
    assert!(
        drift["max_state"].as_f64().is_some_and(|x| x < 1e-10),
        "{drift}"
    );
    assert_eq!(drift["terminations_agree"], true, "{drift}");
    let (ok, out, err) = cedm(&["sim", "--dataset", d, "--row", &mid.to_string()]);
    assert!(
        ok && out.contains(&format!("replayed rows {mid}..{}", ends[1] + 1)),
        "{out}{err}"
    );
    // other actions: replayed from the row's state, no drift to measure
    let acts = dir.join("actions.safetensors");
    let mut w = cedm_tensorfile::Writer::new();
    w.f32("actions", &[5, 3], &[0.1; 15]);
    std::fs::write(&acts, w.to_bytes().expect("bytes")).expect("write");
    let ac = acts.to_str().expect("utf8");
    let (ok, out, err) = cedm(&[
        "sim",
        "--dataset",
        d,
        "--row",
        "7",
        "--actions",
        ac,
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert!(v.get("drift").is_none() && v["rewards"].as_array().is_some_and(|r| r.len() == 5));
    let first: Vec<f64> = serde_json::from_value(v["observations"][0].clone()).expect("obs");
    assert_eq!(
        first.iter().map(|&x| x as f32 as f64).collect::<Vec<_>>(),
        a["observations"].0[7 * 11..8 * 11],
        "the state of row 7"
    );
    // refusals, each naming the problem and the fix
    let no_states = dir.join("no-states.safetensors");
    std::fs::write(
        &no_states,
        cedm_tests::rebuild(&bytes, |w| {
            w.remove("infos/qpos");
        }),
    )
    .expect("write");
    let no_meta = dir.join("no-meta.safetensors");
    std::fs::write(
        &no_meta,
        cedm_tests::rebuild(&bytes, |w| {
            w.metadata.clear();
        }),
    )
    .expect("write");
    let (ns, nm) = (
        no_states.to_str().expect("utf8"),
        no_meta.to_str().expect("utf8"),
    );
    for (args, says) in [
        (
            vec!["sim", "--dataset", d, "--row", "3000"],
            "--row 3000 is outside",
        ),
        (
            vec!["sim", "--dataset", ns, "--row", "0"],
            "has no 'infos/qpos': cedm sim --dataset starts from a row's recorded state",
        ),
        (vec!["sim", "--dataset", ns], "D4RL's v2 .hdf5 files"),
        (
            vec!["sim", "--dataset", d, "--env", "walker2d"],
            "was made for hopper, not --env walker2d",
        ),
        (
            vec!["sim", "--dataset", nm, "--env", "walker2d"],
            "holds 11-dim observations, but walker2d has 17; pass --env hopper",
        ),
        (vec!["sim", "--dataset", nm], "does not say its env"),
        (vec!["sim", "--row", "3"], "--dataset"),
        (
            vec!["sim", "--env", "hopper", "--init-state", d, "--dataset", d],
            "cannot be used with",
        ),
    ] {
        let (ok, _, err) = cedm(&args);
        assert!(!ok && err.contains(says), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Too few transitions to finish an episode: the summary says there is no complete episode,
/// not a mean return of none (it printed "0 episodes, mean return -0.0 (D4RL-normalised 0.6)")
/// (#29 item 12g).
#[test]
fn datagen_of_no_complete_episode_prints_no_mean() {
    let dir = tmp("no-episode");
    let out = dir.join("five.safetensors");
    let o = out.to_str().expect("utf8");
    let args = [
        "datagen",
        "--env",
        "hopper",
        "--level",
        "random",
        "--transitions",
        "5",
        "--out",
        o,
    ];
    let (ok, _, err) = cedm(&args);
    assert!(ok, "{err}");
    assert!(err.contains("no complete episode"), "{err}");
    assert!(!err.contains("mean return"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
