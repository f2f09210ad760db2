//! `cedm eval`: a policy closed loop in MuJoCo, measured against a target as the paper does
//! (returns, D4RL scores, W1 / KL / TV of the x-velocity histogram, optionally EACE and the
//! Figure 2 plot). `cedm eace` (its calibration error alone) lives in `eace`.
//!
//! `target` resolves what the policy is asked to do, `rollouts` runs the episodes on threads,
//! `report` is what is printed, `eace` the calibration error over recorded episodes.

pub mod eace;
pub mod report;
pub mod rollouts;
pub mod target;

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use cedm_models::Model;
use cedm_runtime::metrics::{Distances, KL_EPS, normalise};
use cedm_sim::{Mujoco, Task};

use crate::args::{ClosedLoopArgs, MAX_EPISODES, Threads};
use crate::episode;
use crate::eval::eace::{ALL_FROM_EVAL, EpisodeSet, check_dataset_env, eace_over};
use crate::eval::report::{Histogram, Metrics, Report, TargetSummary};
use crate::eval::rollouts::rollouts;
use crate::eval::target::{TargetArg, measure_of, resolve};
use crate::files::{check_writable, load_model};
use crate::plot;
use crate::stats::{Latency, mean_std};

/// `cedm eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    common: ClosedLoopArgs,
    /// Episodes per target (CDT evaluates 20).
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// best, heldout:I (0-4 best, 5-9 median), a recorded episode FILE, or velocity:MEAN[:STD].
    #[arg(long, default_value = "best")]
    target: TargetArg,
    /// Also measure EACE, teacher-forced over this dataset's held-out episodes (for example
    /// the zoo's heldout.safetensors).
    #[arg(long)]
    eace_dataset: Option<PathBuf>,
    #[command(flatten)]
    threads: Threads,
    /// Write the paper's Figure 2 for this run (histograms and returns) as SVG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Overwrite --plot if it exists.
    #[arg(long)]
    force: bool,
}

pub fn run(a: &Args) -> Result<()> {
    if let Some(p) = &a.plot {
        plot::check_path(p)?;
        check_writable(p, a.force)?;
    }
    let model = load_model(&a.common.policy)?;
    let task = episode::task(&model, &a.common)?;
    if let Some(path) = a.eace_dataset.as_deref() {
        check_dataset_env(&model, path, a.common.force_env)?;
    }
    let threads = a.threads.get()?;
    let json = a.common.json;
    let report = evaluate(
        &model,
        &a.common.policy,
        task,
        a.common.mujoco.mujoco,
        &a.target,
        a.episodes,
        a.common.seed,
        threads,
        a.eace_dataset.as_deref(),
        !json,
    )?;
    report::print(&report, json)?;
    if let Some(p) = &a.plot {
        figure2(&report).write(p)?;
        if !json {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(())
}

/// What Figure 2 draws of a report.
fn figure2(r: &Report) -> plot::Figure2<'_> {
    plot::Figure2 {
        arch: r.arch,
        env: r.env,
        target_name: &r.target.name,
        edges: &r.histogram.edges,
        rollout: &r.histogram.rollout,
        target: &r.histogram.target,
        w1: r.metrics.w1,
        kl: r.metrics.kl,
        tv: r.metrics.tv,
        returns: r.episodes.iter().map(|e| e.episode.ret).collect(),
        return_mean: r.return_mean,
        return_std: r.return_std,
    }
}

#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    model: &Model,
    policy_path: &Path,
    task: Task,
    mujoco: Mujoco,
    target_arg: &TargetArg,
    episodes: usize,
    seed: u64,
    threads: usize,
    eace_dataset: Option<&Path>,
    progress: bool,
) -> Result<Report> {
    if episodes == 0 {
        bail!("--episodes 0: evaluate at least one episode (CDT evaluates 20 per target)");
    }
    if episodes > MAX_EPISODES {
        bail!("--episodes {episodes} is more than {MAX_EPISODES}; evaluate fewer, in several runs");
    }
    let m = measure_of(model)?;
    let target = resolve(model, target_arg, seed)?;
    // before the episodes, so that a wrong --eace-dataset is refused before the long work
    let eace = eace_dataset
        .map(|path| eace_over(model, path, EpisodeSet::Heldout, ALL_FROM_EVAL))
        .transpose()?;
    // no more threads than episodes run: the report says how many did
    let threads = threads.clamp(1, episodes);
    let results = rollouts(
        model, task, mujoco, &target, episodes, seed, threads, progress,
    )?;
    let mut pooled = vec![0u64; m.bins.len()];
    for r in &results {
        pooled.iter_mut().zip(&r.counts).for_each(|(p, c)| *p += c);
    }
    let p = normalise(&pooled);
    let d = Distances::between(&p, &target.hist, m.bins.width());
    let (rm, rs) = mean_std(results.iter().map(|r| r.episode.ret));
    let (nm, ns) = mean_std(results.iter().map(|r| r.episode.normalized));
    let (wm, ws) = mean_std(results.iter().map(|r| r.w1));
    let mut lat: Vec<f64> = results
        .iter()
        .flat_map(|r| r.step_us.iter().map(|&us| us as f64))
        .collect();
    Ok(Report {
        env: task.name(),
        mujoco: mujoco.version(),
        policy: policy_path.display().to_string(),
        arch: model.config().arch.name(),
        target: TargetSummary {
            name: target.name,
            steps: target.len,
            ret: target.episode_return,
            note: target.note,
        },
        return_mean: rm,
        return_std: rs,
        normalized_mean: nm,
        normalized_std: ns,
        metrics: Metrics {
            w1: d.w1,
            kl: d.kl,
            tv: d.tv,
            kl_direction: "KL(rollout || target)",
            kl_eps: KL_EPS,
            w1_episode_mean: wm,
            w1_episode_std: ws,
            pooled: "rollout histogram pooled over all episodes (features after each step), target histogram of the whole target episode",
        },
        histogram: Histogram {
            feature_index: m.feature_index,
            edges: m.bins.edges().to_vec(),
            rollout: pooled,
            target: target.hist,
        },
        steps: lat.len(),
        threads,
        step_latency: Latency::of_us(&mut lat),
        eace: eace.map(|e| e.report()),
        episodes: results,
    })
}
