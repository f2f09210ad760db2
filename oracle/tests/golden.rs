//! The oracle itself against PyTorch: the golden files `make golden` writes (every kind, the
//! exporter's reference modules run on the recorded episode) replayed through the candle
//! oracle, fed the recorded actions. This is what makes the oracle worth holding the runtime
//! to: it agrees with the references, not only with the runtime.

use std::path::PathBuf;

mod common;

use common::{Episode, Oracle};
use safetensors::SafeTensors;

fn golden(name: &str) -> Vec<u8> {
    let dir = match std::env::var_os("CEDM_GOLDEN_DIR") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/golden"),
    };
    let p = dir.join(name);
    std::fs::read(&p).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run `make golden` first (or set CEDM_GOLDEN_DIR)",
            p.display()
        )
    })
}

fn floats(st: &SafeTensors<'_>, name: &str) -> Vec<f32> {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    match t.dtype() {
        safetensors::Dtype::F32 => t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        safetensors::Dtype::F64 => t
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect(),
        other => panic!("{name}: {other:?}"),
    }
}

/// Steps replayed per kind: the padded first K (= 20) steps and as many of the sliding window.
const STEPS: usize = 48;

/// Measured max |oracle - torch| over these steps: 8.6e-7 to 1.5e-6 across the kinds (the
/// runtime's own figures against the same goldens, over all 240 steps, are 1.2e-6 to 2.7e-6,
/// docs/format.md); the bound is about 4x.
const TOL: f32 = 6e-6;

#[test]
fn the_oracle_matches_pytorch_on_every_golden_kind() {
    let stems = [
        "dt_hopper",
        "cedt_hopper",
        "dt_halfcheetah",
        "cedt_walker2d",
        "cedt_hopper_normalized",
        "dc_hopper",
        "cedc_walker2d",
        "dmamba_hopper",
        "cedmamba_halfcheetah",
    ];
    for stem in stems {
        let policy = golden(&format!("{stem}.f32.policy.safetensors"));
        let (oracle, cfg) =
            Oracle::from_policy_file(&policy).unwrap_or_else(|e| panic!("{stem}: {e}"));
        let pst = SafeTensors::deserialize(&policy).expect("the policy parses");
        let g = golden(&format!("{stem}.golden.safetensors"));
        let gst = SafeTensors::deserialize(&g).expect("the golden parses");
        let z = oracle.sizes;
        let histogram = cfg["conditioning"] == "histogram";
        let ep = Episode {
            state_dim: z.state_dim,
            act_dim: z.act_dim,
            histogram,
            n_bins: z.cond_dim,
            mean: floats(&pst, "cedm.state_mean"),
            std: floats(&pst, "cedm.state_std"),
            edges: Vec::new(),
            target_hist: Vec::new(),
            rows: if histogram {
                floats(&pst, "cedm.target_rows")
            } else {
                Vec::new()
            },
            target_return: cfg["target_return"].as_f64().unwrap_or(0.0),
            return_scale: cfg["return_scale"].as_f64().unwrap_or(1.0),
            obs: floats(&gst, "observations"),
            rewards: floats(&gst, "rewards").into_iter().map(f64::from).collect(),
            actions: floats(&gst, "actions"),
        };
        let expected = floats(&gst, "expected_recorded");
        let a = z.act_dim;
        let mut worst = 0.0f32;
        for t in 0..STEPS {
            let got = oracle.get_action(&ep.window(t)).expect("oracle forward");
            for (i, (&x, &y)) in got.iter().zip(&expected[t * a..(t + 1) * a]).enumerate() {
                let d = (x - y).abs();
                worst = worst.max(d);
                assert!(
                    d <= TOL,
                    "{stem} step {t} dim {i}: oracle {x} torch {y} (diff {d:e} > {TOL:e})"
                );
            }
        }
        println!("{stem}: max |oracle - torch| over {STEPS} steps = {worst:.2e}");
    }
}
