//! `cedm metrics`: W1, KL and TV between two histograms on the same equal-width bins, as
//! `cedm eval` computes them.

use anyhow::{Result, bail};
use cedm_runtime::metrics::{Distances, KL_EPS};

use crate::out::emit;

/// `cedm metrics`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The first histogram (the rollout): comma-separated counts or probabilities.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    p: Vec<f64>,
    /// The second histogram (the target), on the same bins.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    q: Vec<f64>,
    /// Bin width.
    #[arg(long, default_value_t = 1.0)]
    width: f64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: &Args) -> Result<()> {
    let (p, q, width, json) = (&a.p, &a.q, a.width, a.json);
    if p.len() != q.len() || p.is_empty() {
        bail!(
            "--p has {} bins and --q {}; give two non-empty histograms over the same bins",
            p.len(),
            q.len()
        );
    }
    if !(width.is_finite() && width > 0.0) {
        bail!("--width {width}: give the bins' positive width");
    }
    let norm = |h: &[f64], name: &str| -> Result<Vec<f64>> {
        if let Some(i) = h.iter().position(|v| !v.is_finite() || *v < 0.0) {
            bail!("--{name}[{i}] = {} is not a non-negative number", h[i]);
        }
        // scaled by the largest count first, so that counts near f64::MAX do not sum to inf
        let top = h.iter().copied().fold(0.0, f64::max);
        if top <= 0.0 {
            bail!("--{name} sums to zero; a histogram needs some mass");
        }
        let s: f64 = h.iter().map(|v| v / top).sum();
        Ok(h.iter().map(|v| v / top / s).collect())
    };
    let (p, q) = (norm(p, "p")?, norm(q, "q")?);
    let d = Distances::between(&p, &q, width);
    if json {
        return emit(
            &serde_json::json!({"w1": d.w1, "kl": d.kl, "tv": d.tv, "kl_direction": "KL(p || q)", "kl_eps": KL_EPS})
                .to_string(),
        );
    }
    emit(&format!(
        "W1 {:.6}  KL(p||q) {:.6} (eps {KL_EPS:e})  TV {:.6}",
        d.w1, d.kl, d.tv
    ))
}
