//! `cedm eval`'s figures held to its own histograms, recomputed here from the JSON by the
//! formulas docs/metrics.md states (none of the runtime's code): KL(rollout || target) with
//! 1e-6 added to every bin of both before renormalising, TV, W1 on bin centres. A swapped KL
//! (target against rollout) used to pass every test. And a `velocity:MEAN:STD` target is drawn
//! with that standard deviation (not that variance).

use std::path::PathBuf;

fn zoo(rel: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo")
        .join(rel)
        .display()
        .to_string()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

fn kl(p: &[f64], q: &[f64]) -> f64 {
    let eps = 1e-6;
    let (sp, sq) = (
        p.iter().map(|a| a + eps).sum::<f64>(),
        q.iter().map(|b| b + eps).sum::<f64>(),
    );
    p.iter()
        .zip(q)
        .map(|(a, b)| {
            let (a, b) = ((a + eps) / sp, (b + eps) / sq);
            a * (a / b).ln()
        })
        .sum()
}

/// Mean and standard deviation of a histogram over bin centres.
fn moments(h: &[f64], edges: &[f64]) -> (f64, f64) {
    let c: Vec<f64> = edges.windows(2).map(|e| 0.5 * (e[0] + e[1])).collect();
    let mean: f64 = h.iter().zip(&c).map(|(p, x)| p * x).sum();
    let var: f64 = h.iter().zip(&c).map(|(p, x)| p * (x - mean).powi(2)).sum();
    (mean, var.sqrt())
}

#[test]
fn eval_metrics_are_those_of_its_own_histograms() {
    let p = zoo("hopper-medium/cedt.safetensors");
    let (ok, out, err) = cedm_tests::run(
        env!("CARGO_BIN_EXE_cedm"),
        &[
            "eval",
            "--policy",
            &p,
            "--episodes",
            "2",
            "--target",
            "velocity:2.0:0.25",
            "--json",
        ],
    );
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let h = &v["histogram"];
    let edges = floats(&h["edges"]);
    let counts = floats(&h["rollout"]);
    let total: f64 = counts.iter().sum();
    assert!(total > 0.0);
    let p: Vec<f64> = counts.iter().map(|c| c / total).collect();
    let q = floats(&h["target"]);
    assert_eq!((p.len(), q.len()), (edges.len() - 1, edges.len() - 1));
    let m = &v["metrics"];
    let got = |k: &str| m[k].as_f64().expect(k);

    let want_kl = kl(&p, &q);
    assert!(
        (got("kl") - want_kl).abs() <= 1e-9 * want_kl.max(1.0),
        "kl {} != KL(rollout || target) {want_kl}",
        got("kl")
    );
    // the direction matters on these histograms, so a swap would show
    assert!((kl(&q, &p) - want_kl).abs() > 1e-3 * want_kl.max(1.0));
    let tv = 0.5 * p.iter().zip(&q).map(|(a, b)| (a - b).abs()).sum::<f64>();
    assert!((got("tv") - tv).abs() <= 1e-12, "tv {} != {tv}", got("tv"));
    let width = edges[1] - edges[0];
    let mut cum = 0.0;
    let mut w1 = 0.0;
    for (a, b) in p.iter().zip(&q).take(p.len() - 1) {
        cum += a - b;
        w1 += cum.abs();
    }
    w1 *= width;
    assert!((got("w1") - w1).abs() <= 1e-12, "w1 {} != {w1}", got("w1"));

    // the target: 1000 draws of N(2, 0.25) binned; binning widens it by width^2 / 12, and the
    // spread of 1000 draws' std is about 2%, so 0.25 within 0.03 (sqrt(0.25) = 0.5, 0.25^2 =
    // 0.0625 are far outside)
    let (mean, std) = moments(&q, &edges);
    let binned = (0.25f64.powi(2) + width * width / 12.0).sqrt();
    assert!((mean - 2.0).abs() < 0.05, "target mean {mean}");
    assert!(
        (std - binned).abs() < 0.03,
        "target std {std}, want {binned:.3}"
    );
}
