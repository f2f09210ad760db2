//! `cedm datagen` (D4RL-style datasets from ARS behaviour policies) and `cedm data info`.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use cedm_runtime::Bins;
use cedm_sim::ars;
use cedm_sim::datagen::{self, Dataset, Level};
use cedm_sim::{Env, Task, score};
use indicatif::{ProgressBar, ProgressStyle};

use crate::args::{EnvArg, LevelArg};
use crate::emit;
use crate::files::{read_arrays, take};

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    let style = ProgressStyle::with_template(
        "{msg:>12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ");
    pb.set_style(style);
    pb.set_message(what.to_string());
    pb
}

/// Load the ARS run for (env, seed, iterations) from the cache folder, or train and save it on
/// `threads` threads (the same run for any number).
fn training(
    task: Task,
    seed: u64,
    iterations: usize,
    threads: usize,
    cache: &Path,
) -> Result<Vec<ars::Snapshot>> {
    let file = cache.join(format!(
        "ars-{}-seed{seed}-it{iterations}.safetensors",
        task.name()
    ));
    if let Ok(bytes) = std::fs::read(&file) {
        let generator = cedm_tensorfile::read_metadata(&bytes)
            .ok()
            .and_then(|m| serde_json::from_str::<serde_json::Value>(m.get("ars")?).ok())
            .and_then(|m| m["generator"].as_str().map(String::from))
            .unwrap_or_default();
        match datagen::snapshots_for_task(task, &bytes) {
            Ok(_) if generator != datagen::GENERATOR => eprintln!(
                "note: {} was trained by {generator:?}, not {}; training again",
                file.display(),
                datagen::GENERATOR
            ),
            Ok(s) if s.len() == iterations => return Ok(s),
            Ok(_) => eprintln!(
                "note: {} is not a complete training run; training again",
                file.display()
            ),
            Err(e) => eprintln!(
                "note: {} is not a usable training run ({e}); training again",
                file.display()
            ),
        }
    }
    let pb = bar(iterations as u64, "ARS");
    let snaps = ars::train(
        task,
        seed,
        iterations,
        threads,
        0,
        |p| {
            pb.set_position(p.iteration as u64 + 1);
            pb.set_message(format!("ARS {:.0}", p.eval_return));
        },
        |_| {},
    )?;
    pb.finish_and_clear();
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    crate::files::write_atomic(&file, &datagen::snapshots_to_bytes(task, seed, &snaps)?)?;
    Ok(snaps)
}

#[allow(clippy::too_many_arguments)]
/// `cedm datagen`.
#[derive(clap::Args, Debug)]
pub struct DatagenArgs {
    /// The task the behaviour policies are trained in.
    #[arg(long, value_enum)]
    env: EnvArg,
    /// The dataset level, as D4RL builds it (`sim/src/datagen.rs`).
    #[arg(long, value_enum)]
    level: LevelArg,
    /// Transitions to keep (default 1M as D4RL; medium-replay keeps every training rollout).
    #[arg(long)]
    transitions: Option<usize>,
    /// Seed of the ARS training and of the rollouts.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// ARS iterations (default per env: hopper 300, halfcheetah 150, walker2d 400).
    #[arg(long)]
    iterations: Option<usize>,
    /// Where trained ARS runs are kept and reused.
    #[arg(long, default_value = "data/ars")]
    cache: PathBuf,
    /// The dataset .safetensors to write (D4RL keys).
    #[arg(long)]
    out: PathBuf,
    /// Overwrite --out if it exists.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    threads: crate::args::Threads,
}

/// `cedm data info`.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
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

pub fn datagen_cmd(a: &DatagenArgs) -> Result<()> {
    let (task, level, seed) = (a.env.task(), a.level.level(), a.seed);
    let (cache, out) = (a.cache.as_path(), a.out.as_path());
    let (transitions, iterations, force) = (a.transitions, a.iterations, a.force);
    let threads = a.threads.get()?;
    // refused now, not after the training: an existing or unwritable --out, an unwritable --cache
    crate::files::check_writable(out, force)?;
    if level != Level::Random {
        std::fs::create_dir_all(cache)
            .with_context(|| format!("cannot create --cache {}", cache.display()))?;
        crate::files::check_writable(&cache.join(".probe"), true)
            .with_context(|| format!("--cache {} is not writable", cache.display()))?;
    }
    let started = std::time::Instant::now();
    let n = transitions.unwrap_or(1_000_000);
    if n == 0 {
        bail!("--transitions must be positive");
    }
    let iterations = iterations.unwrap_or_else(|| datagen::default_iterations(task));
    let mut meta = serde_json::json!({
        "env": task.name(), "level": level.name(), "seed": seed, "generator": datagen::GENERATOR,
        "behaviour": "ARS V2-t linear policies", "behaviour_noise_std": datagen::BEHAVIOUR_NOISE,
        "ars_iterations": iterations,
    });
    let ds = if level == Level::Random {
        meta["behaviour"] = "uniform random actions in [-1, 1]".into();
        datagen::random(task, n, seed, threads)?
    } else {
        let snaps = training(task, seed, iterations, threads, cache)?;
        let (mi, ei, expert_noisy) = datagen::pick_levels(task, &snaps)?;
        if mi >= ei || snaps[mi].eval_return >= expert_noisy {
            bail!(
                "after {iterations} ARS iterations the medium snapshot (iteration {mi}, return {:.0}) is \
                 not below the expert (iteration {ei}, return {expert_noisy:.0} under noise): the levels \
                 would not be distinct; train longer (--iterations, default {})",
                snaps[mi].eval_return,
                datagen::default_iterations(task)
            );
        }
        meta["expert_noisy_return"] = expert_noisy.into();
        meta["medium_iteration"] = mi.into();
        meta["expert_iteration"] = ei.into();
        meta["medium_eval_return"] = snaps[mi].eval_return.into();
        meta["expert_eval_return"] = snaps[ei].eval_return.into();
        let sample = |snap: &ars::Snapshot, n: usize, seed: u64, what: &str| -> Result<Dataset> {
            let pb = bar(n as u64, what);
            let tick = |k: usize| pb.set_position(k as u64);
            let d = datagen::sample(task, &snap.policy, n, seed, threads, tick)?;
            pb.finish_and_clear();
            Ok(d)
        };
        match level {
            Level::Medium => sample(&snaps[mi], n, seed, "medium")?,
            Level::Expert => sample(&snaps[ei], n, seed, "expert")?,
            Level::MediumExpert => {
                let mut d = sample(&snaps[mi], n, seed, "medium")?;
                d.cut_to_complete();
                d.append(&sample(&snaps[ei], n, seed.wrapping_add(1), "expert")?);
                d
            }
            Level::MediumReplay => {
                let pb = bar((mi + 1) as u64, "replay");
                let mut d = Dataset::new(&cedm_sim::Locomotion::new(task)?);
                ars::train(
                    task,
                    seed,
                    mi + 1,
                    threads,
                    mi + 1,
                    |p| pb.set_position(p.iteration as u64 + 1),
                    |e| d.push_episode(&e),
                )?;
                pb.finish_and_clear();
                if let Some(n) = transitions {
                    d.truncate(n);
                }
                d
            }
            Level::Random => unreachable!("handled above"),
        }
    };
    let st = datagen::episode_stats(&ds.rewards, &ds.terminals, &ds.timeouts);
    let mean = st.returns.iter().sum::<f64>() / st.episodes.max(1) as f64;
    meta["episodes"] = st.episodes.into();
    meta["return_mean"] = mean.into();
    meta["normalized_mean"] = score::normalized_score(task.name(), mean)
        .unwrap_or(f64::NAN)
        .into();
    meta["transitions"] = ds.len().into();
    let bytes = ds.to_bytes(&meta)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    crate::files::write_atomic(out, &bytes)?;
    eprintln!(
        "wrote {}: {} {} transitions, {}, mean return {mean:.1} (D4RL-normalised {:.1}) in {:.1} s",
        out.display(),
        ds.len(),
        level.name(),
        crate::args::count(st.episodes, "episode"),
        score::normalized_score(task.name(), mean).unwrap_or(f64::NAN),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

pub fn info_cmd(a: &InfoArgs) -> Result<()> {
    let (file, feature_index, json) = (&a.file, a.feature_index, a.json);
    let env = a.env.map(|e| e.name().to_string());
    // one read of the file (refused here if it is no safetensors file), then its header again
    let mut a = read_arrays(file)?;
    let meta: serde_json::Value = crate::files::metadata(file, "dataset")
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
        .with_context(|| match crate::files::unless_dataset(file) {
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
            let what = crate::files::unless_dataset(file);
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
        crate::args::count(st.episodes, "episode"),
        norm(mean),
        norm(min),
        norm(max),
        st.returns[best],
        crate::args::count(st.lengths[best], "step")
    ))
}
