//! `cedm eval`'s flags (`Args`) and its plan: the flags turned, once, into everything the work
//! reads. Every check is made here, before any episode runs (every file opened, every range
//! checked, the target resolved, the EACE dataset matched to the policy), and nothing after it
//! reads a flag.

use std::path::PathBuf;

use anyhow::{Context as _, Result};
use cedm_models::Model;
use cedm_sim::{Env, Locomotion, Mujoco, Task};

use crate::args::{ClosedLoopArgs, Threads, check_episodes};
use crate::calibration::{ALL_FROM_EVAL, EaceSetup, EpisodeSet};
use crate::eval::target::{Target, TargetArg, feature_name};
use crate::files::{check_writable, load_model};
use crate::plot;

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

/// What a policy without a measure is told (the one place it is said).
const NO_MEASURE: &str = "this policy file carries no bins or target histogram (the zoo's \
     untrained dt-hopper-demo is such a file), so its behaviour cannot be measured: `cedm \
     rollout` and `cedm run` run it and report its returns; to measure a policy, use one that \
     `python -m cedm_export train` or `export` wrote (each carries its dataset's bins), such as \
     zoo/hopper-medium/dt.safetensors";

/// One evaluation, checked: the policy, where it runs, what it is asked to do and measured by,
/// how many episodes on how many threads, and what else to measure and write.
pub struct Plan {
    pub model: Model,
    /// The policy file, as given.
    pub policy: String,
    pub task: Task,
    pub mujoco: Mujoco,
    /// What the policy is asked to do, with its measure (the feature and its bins).
    pub target: Target,
    pub episodes: usize,
    /// Episode `i` runs on reset seed `seed + i`.
    pub seed: u64,
    /// Threads to run the episodes on: as asked, and no more than the episodes.
    pub threads: usize,
    /// EACE over the held-out episodes of `--eace-dataset`.
    pub eace: Option<EaceSetup>,
    /// Where Figure 2 goes (checked writable).
    pub plot: Option<PathBuf>,
    pub json: bool,
}

impl Plan {
    pub fn new(a: &Args) -> Result<Plan> {
        let c = &a.common;
        // the files first (the plot's path, the policy), then the flags that need the policy
        if let Some(p) = &a.plot {
            plot::check_path(p)?;
            check_writable(p, a.force)?;
        }
        let model = load_model(&c.policy)?;
        check_episodes(a.episodes)?;
        // no more threads than episodes run: the report says how many did
        let threads = a.threads.get()?.min(a.episodes);
        let task = c.task(&model)?;
        let measure = model.measure().context(NO_MEASURE)?;
        let feature = feature_name(measure, Locomotion::new(task)?.spec().x_velocity_index);
        let target = Target::resolve(&model, measure, &a.target, c.seed, c.force_env, feature)?;
        let eace = a
            .eace_dataset
            .as_deref()
            .map(|p| EaceSetup::new(&model, p, c.force_env, EpisodeSet::Heldout, ALL_FROM_EVAL))
            .transpose()?;
        Ok(Plan {
            policy: c.policy.display().to_string(),
            task,
            mujoco: c.mujoco.mujoco,
            target,
            episodes: a.episodes,
            seed: c.seed,
            threads,
            eace,
            plot: a.plot.clone(),
            json: c.json,
            model,
        })
    }
}
