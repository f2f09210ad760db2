//! `cedm datagen`: a D4RL-style dataset from ARS behaviour policies trained here (and cached).

use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use cedm_sim::ars;
use cedm_sim::datagen::{self, Dataset, Level};
use cedm_sim::{Task, score};
use indicatif::{ProgressBar, ProgressStyle};

use crate::args::{EnvArg, LevelArg, Threads, check_seed};
use crate::files::{check_writable, write_atomic};
use crate::interrupt;
use crate::out::count;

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
    write_atomic(&file, &datagen::snapshots_to_bytes(task, seed, &snaps)?)?;
    Ok(snaps)
}

/// `cedm datagen`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task the behaviour policies are trained in.
    #[arg(long, value_enum)]
    env: EnvArg,
    /// The dataset level, as D4RL builds it (`sim/src/datagen.rs`).
    #[arg(long, value_enum)]
    level: LevelArg,
    /// Transitions to keep (default 1M as D4RL; medium-replay keeps every training rollout).
    #[arg(long)]
    transitions: Option<usize>,
    /// Seed of the ARS training and of the rollouts (their reset seeds run from it to about
    /// seed + 1000000 + the transitions; a seed that would wrap them past 2^64 is refused).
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
    threads: Threads,
}

pub fn run(a: &Args) -> Result<()> {
    let (task, level, seed) = (a.env.task(), a.level.level(), a.seed);
    let (cache, out) = (a.cache.as_path(), a.out.as_path());
    let (transitions, iterations, force) = (a.transitions, a.iterations, a.force);
    let threads = a.threads.get()?;
    // refused now, not after the training: an existing or unwritable --out, an unwritable --cache
    check_writable(out, force)?;
    if level != Level::Random {
        std::fs::create_dir_all(cache)
            .with_context(|| format!("cannot create --cache {}", cache.display()))?;
        check_writable(&cache.join(".probe"), true)
            .with_context(|| format!("--cache {} is not writable", cache.display()))?;
    }
    let started = std::time::Instant::now();
    let n = transitions.unwrap_or(1_000_000);
    if n == 0 {
        bail!("--transitions must be positive");
    }
    check_seed(
        seed,
        datagen::seed_span(n),
        &format!("the episodes of {n} transitions"),
    )?;
    let iterations = iterations.unwrap_or_else(|| datagen::default_iterations(task));
    interrupt::exit_on_signal(format!(
        "cedm datagen: interrupted (SIGINT or SIGTERM): nothing was written to {} (a dataset is \
         written whole, when it is done); run the command again to make it",
        out.display()
    ))?;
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
    // a mean of no episodes is no number: a file too short to finish one says so instead
    let mean = (st.episodes > 0).then(|| st.returns.iter().sum::<f64>() / st.episodes as f64);
    let normalised = mean.and_then(|m| score::normalized_score(task.name(), m));
    meta["episodes"] = st.episodes.into();
    meta["return_mean"] = mean.into();
    meta["normalized_mean"] = normalised.into();
    meta["transitions"] = ds.len().into();
    let bytes = ds.to_bytes(&meta)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_atomic(out, &bytes)?;
    let summary = match (mean, normalised) {
        (Some(m), Some(z)) => format!(
            "{}, mean return {m:.1} (D4RL-normalised {z:.1})",
            count(st.episodes, "episode")
        ),
        (Some(m), None) => format!("{}, mean return {m:.1}", count(st.episodes, "episode")),
        (None, _) => format!(
            "no complete episode (its {} transitions end before a terminal or timeout, and an \
             unfinished episode counts as none; give more --transitions for one)",
            ds.len()
        ),
    };
    eprintln!(
        "wrote {}: {} {} transitions, {summary} in {:.1} s",
        out.display(),
        ds.len(),
        level.name(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
