//! `cedm inspect`: a policy's config, conditioning, provenance, held-out targets and tensors.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result, bail};
use cedm_models::{CondData, Model, PolicyFile};

use crate::files::policy_error;
use crate::out::{count, emit};

/// `cedm inspect`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The policy .safetensors (also accepted as the first argument).
    #[arg(long = "policy", value_name = "POLICY")]
    policy_flag: Option<PathBuf>,
    /// The policy .safetensors, as in `cedm inspect FILE`.
    #[arg(
        value_name = "POLICY",
        required_unless_present = "policy_flag",
        conflicts_with = "policy_flag"
    )]
    policy: Option<PathBuf>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: &Args) -> Result<()> {
    let path = match a.policy_flag.as_ref().or(a.policy.as_ref()) {
        Some(p) => p.as_path(),
        None => bail!("give the policy: cedm inspect --policy FILE"),
    };
    let json = a.json;
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let model = Model::from_bytes(&bytes).with_context(|| policy_error(path))?;
    let file = PolicyFile::parse(&bytes)?;
    let cfg = model.config();
    let tensors = file.tensors();
    let params: usize = tensors
        .iter()
        .filter(|t| !t.name.starts_with("cedm."))
        .map(|t| t.shape.iter().product::<usize>())
        .sum();
    let raw_config: serde_json::Value = serde_json::from_str(file.meta("config").unwrap_or("{}"))?;
    if json {
        let t: Vec<_> = tensors
            .iter()
            .map(|t| serde_json::json!({"name": t.name, "dtype": t.dtype, "shape": t.shape}))
            .collect();
        let out = serde_json::json!({"config": raw_config, "parameters": params, "tensors": t});
        return emit(&serde_json::to_string_pretty(&out)?);
    }
    let mut o = String::new();
    writeln!(o, "policy {}", path.display())?;
    writeln!(
        o,
        "  {} on {}: S={} A={} hidden={} layers={} heads={} inner={} K={} max_ep_len={} activation={}",
        cfg.arch.name(),
        cfg.env,
        cfg.state_dim,
        cfg.act_dim,
        cfg.hidden_size,
        cfg.n_layer,
        cfg.n_head,
        cfg.n_inner,
        cfg.context_len,
        cfg.max_ep_len,
        cfg.activation.name()
    )?;
    if let Some(w) = cfg.conv_window {
        writeln!(o, "  convolution window {w} (exact streaming step)")?;
    }
    if let (Some(e), Some(n), Some(dc), Some(r)) =
        (cfg.d_inner, cfg.d_state, cfg.d_conv, cfg.dt_rank)
    {
        writeln!(
            o,
            "  mamba: d_inner {e}, d_state {n}, d_conv {dc}, dt_rank {r} (window recomputed every step)"
        )?;
    }
    match &model.common().cond {
        CondData::ReturnToGo { target, scale } => writeln!(
            o,
            "  conditioning: return-to-go, target {target}, scale {scale}"
        ),
        CondData::Histogram {
            rows,
            n_bins,
            edges,
            ..
        } => writeln!(
            o,
            "  conditioning: {n_bins}-bin histogram of obs[{}] over [{:.4}, {:.4}], mode {}, target {} ({} rows)",
            cfg.feature_index.unwrap_or_default(),
            edges[0],
            edges[*n_bins],
            cfg.hist_mode.map_or("cdt (default)", |m| m.name()),
            cfg.target_episode
                .map_or("not recorded".to_string(), |e| format!("episode {e}")),
            rows.len() / n_bins
        ),
    }?;
    writeln!(
        o,
        "  provenance: dataset {}, checkpoint {}, exporter {}",
        cfg.provenance.dataset, cfg.provenance.checkpoint, cfg.provenance.exporter_commit
    )?;
    if !cfg.provenance.source.is_empty() {
        writeln!(o, "  imported from: {}", cfg.provenance.source)?;
    }
    if !cfg.provenance.normalisation.is_empty() {
        writeln!(o, "  normalisation: {}", cfg.provenance.normalisation)?;
    }
    if cfg.action_tanh.is_some() || cfg.max_action.is_some() {
        writeln!(
            o,
            "  action head: tanh {}, times max_action {}",
            if cfg.action_tanh.unwrap_or(true) {
                "on"
            } else {
                "off"
            },
            cfg.max_action.unwrap_or(1.0)
        )?;
    }
    if let Some(t) = raw_config.pointer("/provenance/training") {
        writeln!(
            o,
            "  trained: {} steps, seed {}, {} ({}), {} s, final loss {:.5}",
            t["steps"],
            t["seed"],
            t["device"].as_str().unwrap_or("?"),
            t["threads"]
                .as_u64()
                .map_or("? threads".to_string(), |n| count(n as usize, "thread")),
            t["wall_seconds"],
            t["final_loss"].as_f64().unwrap_or(f64::NAN)
        )?;
    }
    if let Some(m) = &model.common().measure {
        writeln!(
            o,
            "  measured on obs[{}] in {} bins over [{:.4}, {:.4}]; {}{}",
            m.feature_index,
            m.bins.len(),
            m.bins.edges()[0],
            m.bins.edges()[m.bins.len()],
            count(m.heldout.len(), "held-out target"),
            if m.heldout.is_empty() {
                ""
            } else {
                " (cedm eval --target heldout:I):"
            }
        )?;
        for (i, h) in m.heldout.iter().enumerate() {
            writeln!(
                o,
                "    heldout:{i}  {:<6} episode {:>5}, {:>4} steps, return {:.1}",
                h.rank,
                h.episode,
                h.features.len(),
                h.ret
            )?;
        }
    }
    writeln!(
        o,
        "  {}, {params} model parameters",
        count(tensors.len(), "tensor")
    )?;
    for t in &tensors {
        let shape: Vec<String> = t.shape.iter().map(usize::to_string).collect();
        writeln!(
            o,
            "    {:<40} {:<5} [{}]",
            t.name,
            t.dtype,
            shape.join(", ")
        )?;
    }
    emit(&o)
}
