//! `cedm data info`: a dataset's episodes, returns (raw and D4RL-normalised), best episode and
//! the feature's histogram.

use std::path::PathBuf;

use anyhow::{Context as _, Result, bail};
use cedm_runtime::Bins;
use cedm_sim::{Env, score};

use crate::args::EnvArg;
use crate::files::{Dataset, For, Want};
use crate::out::{count, emit};

/// `cedm data info`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The dataset .safetensors (D4RL keys).
    file: PathBuf,
    /// The env, when the file does not say (imported D4RL files).
    #[arg(long, value_enum)]
    env: Option<EnvArg>,
    /// Observation index of the feature (default: the env's x-velocity).
    #[arg(long)]
    feature_index: Option<usize>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: &Args) -> Result<()> {
    let (file, feature_index, json) = (&a.file, a.feature_index, a.json);
    let want = Want {
        rewards: true,
        episodes: true,
        ..Want::default()
    };
    let ds = Dataset::read(file, For::Env(a.env), want)?;
    let task = ds
        .task
        .context("a dataset read for an env knows its task")?;
    let (s, n) = (ds.obs_dim, ds.rows);
    let episodes = ds.complete_episodes()?;
    let returns: Vec<f64> = episodes.iter().map(|e| ds.ret(e.clone())).collect();
    let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    let count_episodes = episodes.len();
    let norm = |r: f64| score::normalized_score(task.name(), r).unwrap_or(f64::NAN);
    let mean = returns.iter().sum::<f64>() / count_episodes as f64;
    let (min, max) = returns
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    let best = (0..count_episodes)
        .max_by(|&i, &j| returns[i].total_cmp(&returns[j]))
        .unwrap_or(0);
    let fi = match feature_index {
        Some(i) => i,
        None => cedm_sim::Locomotion::new(task)?.spec().x_velocity_index,
    };
    if fi >= s {
        bail!("--feature-index {fi} is outside the {s}-dim observation");
    }
    let feat: Vec<f32> = (0..n).map(|i| ds.observation(i)[fi] as f32).collect();
    let (flo, fhi) = feat
        .iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    // a constant feature has no range to bin over: one unit around it, so every value lands in
    // the middle bin instead of in none
    let (lo, hi) = if flo < fhi {
        (flo, fhi)
    } else {
        (flo - 0.5, flo + 0.5)
    };
    let bins = Bins::from_range(lo, hi, 30)
        .with_context(|| format!("binning obs[{fi}] over [{lo}, {hi}]"))?;
    let mut hist = vec![0u64; 30];
    feat.iter().for_each(|&x| hist[bins.bin_of(x)] += 1);
    let out = serde_json::json!({
        "file": file.display().to_string(), "env": task.name(), "transitions": n, "episodes": count_episodes,
        "partial_episode_steps": ds.partial.as_ref().map_or(0, |r| r.len()),
        "return_mean": mean, "return_min": min, "return_max": max,
        "normalized_mean": norm(mean), "normalized_min": norm(min), "normalized_max": norm(max),
        "best_episode": {"index": best, "return": returns[best], "length": lengths[best]},
        "feature": {"index": fi, "min": flo, "max": fhi, "bins": 30, "histogram": hist},
        "metadata": ds.meta,
    });
    if json {
        return emit(&serde_json::to_string_pretty(&out)?);
    }
    let peak = hist.iter().copied().max().unwrap_or(1).max(1);
    let bars: String = hist
        .iter()
        .map(|&c| [' ', '.', ':', '-', '=', '+', '*', '#'][(c * 7 / peak) as usize])
        .collect();
    emit(&format!(
        "{}: {} {} transitions, {}\n  return mean {mean:.1} min {min:.1} max {max:.1} \
         (D4RL-normalised {:.1} / {:.1} / {:.1})\n  best episode {best}: return {:.1}, {}\n  \
         obs[{fi}] range [{flo:.3}, {fhi:.3}], 30-bin histogram |{bars}|",
        file.display(),
        task.name(),
        n,
        ds.episodes_said(),
        norm(mean),
        norm(min),
        norm(max),
        returns[best],
        count(lengths[best], "step")
    ))
}
