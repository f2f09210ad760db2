//! `cedm eace`: EACE alone (the paper's appendix D.1), teacher-forced over a dataset's recorded
//! episodes, through the `calibration` that `cedm eval --eace-dataset` shares.

use std::path::PathBuf;

use anyhow::Result;

use crate::calibration::{ALL_HERE, EaceSetup, EpisodeSet, eace};
use crate::files::load_model;
use crate::out::{count, emit, emit_json};

/// `cedm eace`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The policy .safetensors.
    #[arg(long)]
    policy: PathBuf,
    /// A dataset with the D4RL keys (the zoo's heldout.safetensors, or the training dataset).
    #[arg(long)]
    dataset: PathBuf,
    /// The policy's held-out episodes (default) or every episode of the file.
    #[arg(long, value_enum, default_value_t = EpisodeSet::Heldout)]
    episodes: EpisodeSet,
    /// Measure on a dataset recorded in another env than the policy's.
    #[arg(long)]
    force_env: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: &Args) -> Result<()> {
    let model = load_model(&a.policy)?;
    let setup = EaceSetup::new(&model, &a.dataset, a.force_env, a.episodes, ALL_HERE)?;
    let r = eace(&model, &setup)?;
    if a.json {
        return emit_json(&r.report());
    }
    emit(&format!(
        "EACE {:.4}, mean action error {:.4}, over {} teacher-forced steps of {} of {} (alpha \
         10, delta 0.1, 10 bins; EACE alone rewards a policy that is wrong with low confidence: \
         read the two together)",
        r.eace.value(),
        r.eace.mean_error(),
        r.eace.steps(),
        count(r.episodes, "episode"),
        a.dataset.display(),
    ))
}
