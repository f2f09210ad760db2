//! `cedm data info`: a dataset's episodes, returns (raw and D4RL-normalised), best episode and
//! the feature's histogram.

use std::path::PathBuf;

use anyhow::{Context as _, Result, bail};
use cedm_runtime::Bins;
use cedm_sim::datagen;
use cedm_sim::{Env, Task, score};

use crate::args::EnvArg;
use crate::files::{metadata, read_arrays, take, unless_dataset};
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
    let env = a.env.map(|e| e.name().to_string());
    // one read of the file (refused here if it is no safetensors file), then its header again
    let mut a = read_arrays(file)?;
    let meta: serde_json::Value = metadata(file, "dataset")
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null);
    if let (Some(given), Some(recorded)) = (env.as_deref(), meta["env"].as_str())
        && given != recorded
    {
        bail!(
            "{} was made for {recorded}, not --env {given}; drop --env or pass the right file",
            file.display()
        );
    }
    let env = env
        .or_else(|| meta["env"].as_str().map(String::from))
        .with_context(|| match unless_dataset(file) {
            other if !other.is_empty() => format!("{} is no dataset{other}", file.display()),
            _ => "the dataset does not say its env (no cedm metadata); pass --env \
                  halfcheetah|hopper|walker2d"
                .to_string(),
        })?;
    let task = Task::from_name(&env)?;
    let s = a
        .get("observations")
        .and_then(|o| o.shape.get(1).copied())
        .with_context(|| {
            let what = unless_dataset(file);
            format!(
                "{} has no 2-D float 'observations' tensor{what}",
                file.display()
            )
        })?;
    let want = cedm_sim::Locomotion::new(task)?.spec().obs_dim;
    if s != want {
        let fits: Vec<&str> = Task::ALL
            .iter()
            .filter(|t| cedm_sim::Locomotion::new(**t).is_ok_and(|e| e.spec().obs_dim == s))
            .map(|t| t.name())
            .collect();
        bail!(
            "{} holds {s}-dim observations, but {env} has {want}; {}",
            file.display(),
            if fits.is_empty() {
                "it is no dataset of these envs".to_string()
            } else {
                format!("pass --env {}", fits.join(" or "))
            }
        );
    }
    let obs = take(&mut a, file, "observations", Some(s), "")?;
    let rew = take(&mut a, file, "rewards", None, "")?;
    let term = take(&mut a, file, "terminals", None, "")?;
    let tout = take(&mut a, file, "timeouts", None, "")?;
    let n = rew.data.len();
    if obs.shape[0] != n || term.data.len() != n || tout.data.len() != n {
        bail!(
            "{}: observations, rewards, terminals and timeouts must have the same length",
            file.display()
        );
    }
    let r32: Vec<f32> = rew.data.iter().map(|&v| v as f32).collect();
    let t8: Vec<u8> = term.data.iter().map(|&v| (v != 0.0) as u8).collect();
    let o8: Vec<u8> = tout.data.iter().map(|&v| (v != 0.0) as u8).collect();
    let st = datagen::episode_stats(&r32, &t8, &o8);
    if st.episodes == 0 {
        bail!(
            "{} holds no complete episode (no terminal or timeout set)",
            file.display()
        );
    }
    let norm = |r: f64| score::normalized_score(task.name(), r).unwrap_or(f64::NAN);
    let mean = st.returns.iter().sum::<f64>() / st.episodes as f64;
    let (min, max) = st
        .returns
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    let best = (0..st.episodes)
        .max_by(|&i, &j| st.returns[i].total_cmp(&st.returns[j]))
        .unwrap_or(0);
    let fi = match feature_index {
        Some(i) => i,
        None => cedm_sim::Locomotion::new(task)?.spec().x_velocity_index,
    };
    if fi >= s {
        bail!("--feature-index {fi} is outside the {s}-dim observation");
    }
    let feat: Vec<f32> = (0..n).map(|i| obs.data[i * s + fi] as f32).collect();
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
        "file": file.display().to_string(), "env": task.name(), "transitions": n, "episodes": st.episodes,
        "return_mean": mean, "return_min": min, "return_max": max,
        "normalized_mean": norm(mean), "normalized_min": norm(min), "normalized_max": norm(max),
        "best_episode": {"index": best, "return": st.returns[best], "length": st.lengths[best]},
        "feature": {"index": fi, "min": flo, "max": fhi, "bins": 30, "histogram": hist},
        "metadata": meta,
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
        count(st.episodes, "episode"),
        norm(mean),
        norm(min),
        norm(max),
        st.returns[best],
        count(st.lengths[best], "step")
    ))
}
