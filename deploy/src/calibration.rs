//! EACE (the paper's appendix D.1: alpha 10, delta 0.1, 10 bins), teacher-forced over a
//! dataset's recorded episodes: what `cedm eace` measures and `cedm eval --eace-dataset` adds.
//!
//! Planned, then run: [`EaceSetup::new`] reads the dataset and checks that its episodes are the
//! ones asked for (before any long work), [`eace`] steps the policy through them.

use std::path::Path;

use anyhow::{Result, bail};
use cedm_models::Model;
use cedm_models::format::HeldOutCfg;
use cedm_runtime::metrics::{Eace, EaceParams};
use cedm_runtime::{Conditioning, SequenceModel};
use serde::Serialize;

use crate::files::{Dataset, For, Want};

/// How `cedm eace` asks for every episode of a file (the fix its errors name).
pub const ALL_HERE: &str = "--episodes all";
/// The same from `cedm eval --eace-dataset`, which has no `--episodes all`.
pub const ALL_FROM_EVAL: &str =
    "`cedm eace --episodes all` (eval's --eace-dataset takes the held-out episodes only)";

/// Which episodes of a dataset EACE covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EpisodeSet {
    /// The policy's held-out targets (all of a `heldout.safetensors` written by training).
    Heldout,
    /// Every complete episode of the file.
    All,
}

/// A dataset read and checked for EACE: the episodes to measure over, by index.
pub struct EaceSetup {
    dataset: Dataset,
    chosen: Vec<usize>,
}

impl EaceSetup {
    /// Read the dataset at `path` for `model` (refused if recorded in another env, unless
    /// `force_env`) and choose its episodes: every complete one, or the policy's held-out ones,
    /// each checked to be the episode the policy held out. `all` is how the caller's user asks
    /// for every episode ([`ALL_HERE`], [`ALL_FROM_EVAL`]).
    pub fn new(
        model: &Model,
        path: &Path,
        force_env: bool,
        set: EpisodeSet,
        all: &str,
    ) -> Result<EaceSetup> {
        let want = Want {
            actions: true,
            rewards: true,
            episodes: true,
            states: false,
        };
        let eps = Dataset::read(path, For::Policy { model, force_env }, want)?;
        let held = &model.config().heldout;
        let n = eps.complete_episodes()?.len();
        let chosen: Vec<usize> = match (set, eps.heldout_of()) {
            (EpisodeSet::All, _) => (0..n).collect(),
            (EpisodeSet::Heldout, Some(of)) => {
                // a held-out file: its episodes must be this policy's (when it lists them)
                if !held.is_empty() {
                    let mut mine: Vec<usize> = held.iter().map(|h| h.episode).collect();
                    let mut its = of.clone();
                    mine.sort_unstable();
                    its.sort_unstable();
                    if mine != its || of.len() != n {
                        bail!(
                            "{} holds the held-out episodes {of:?} of another run, but this \
                             policy held out {mine:?} of its training dataset: pass the \
                             heldout.safetensors written with this policy, or {all}",
                            path.display()
                        );
                    }
                    for (i, e) in of.iter().enumerate() {
                        if let Some(h) = held.iter().find(|h| h.episode == *e) {
                            same_episode(&eps, i, h, all)?;
                        }
                    }
                }
                (0..n).collect()
            }
            (EpisodeSet::Heldout, None) => {
                if held.is_empty() {
                    bail!(
                        "the policy lists no held-out episodes (it was not written by `train`); \
                         measure over every episode of the file with {all}"
                    );
                }
                for h in held {
                    if h.episode >= n {
                        bail!(
                            "{} has {n} episodes but the policy's held-out episode {} is beyond \
                             them: is it the training dataset? pass its heldout.safetensors, or \
                             {all}",
                            path.display(),
                            h.episode
                        );
                    }
                    same_episode(&eps, h.episode, h, all)?;
                }
                held.iter().map(|h| h.episode).collect()
            }
        };
        Ok(EaceSetup {
            dataset: eps,
            chosen,
        })
    }
}

/// Episode `i` of `eps` must be the held-out episode `h` the policy recorded: its length and
/// return (to 1e-3 of it), or the EACE would be of other episodes than the policy held out.
fn same_episode(eps: &Dataset, i: usize, h: &HeldOutCfg, all: &str) -> Result<()> {
    let rows = eps.episodes[i].clone();
    let len = rows.len();
    let ret = eps.ret(rows);
    if len != h.len || (ret - h.ret).abs() > 1e-3 * h.ret.abs().max(1.0) {
        bail!(
            "episode {i} of {} has {len} steps and return {ret:.1}, but the policy's held-out \
             episode {} had {} steps and return {:.1}: the file is not the dataset (or held-out \
             file) this policy was trained with; pass that one, or {all}",
            eps.path.display(),
            h.episode,
            h.len,
            h.ret
        );
    }
    Ok(())
}

/// EACE with its context: the value and what it covered.
pub struct EaceResult {
    pub eace: Eace,
    pub episodes: usize,
    pub source: String,
}

/// EACE over the episodes `setup` chose, with teacher forcing: each episode is its own target
/// (its distribution-to-go rows, or its return), the recorded actions fill the context, and
/// each step's prediction is compared with the recorded action.
pub fn eace(model: &Model, setup: &EaceSetup) -> Result<EaceResult> {
    let eps = &setup.dataset;
    let spec = model.spec();
    let (s, a) = (spec.state_dim, spec.act_dim);
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (obs, actions) = (f32s(&eps.observations), f32s(&eps.actions));
    let rewards = eps.rewards.as_deref().unwrap_or_default();
    let mut eace = Eace::new(EaceParams::default());
    for &e in &setup.chosen {
        let rows = eps.episodes[e].clone();
        let (b0, len) = (rows.start, rows.len().min(spec.max_ep_len));
        let mut policy = model.policy();
        let dist_rows;
        match model.conditioning() {
            Conditioning::Histogram { n_bins, .. } => {
                let Some(m) = model.measure() else {
                    bail!("this histogram policy carries no bins to make its targets' rows with");
                };
                let fi = m.feature_index;
                let feats: Vec<f32> = (b0..b0 + len).map(|t| obs[t * s + fi]).collect();
                let mut r = vec![0.0f32; len * n_bins];
                m.bins.dist_to_go(&feats, model.hist_mode(), &mut r)?;
                dist_rows = r;
                policy.set_conditioning(Conditioning::Histogram {
                    rows: &dist_rows,
                    n_bins,
                })?;
            }
            Conditioning::ReturnToGo { scale, .. } => {
                let target = eps.ret(rows.clone());
                policy.set_conditioning(Conditioning::ReturnToGo { target, scale })?;
            }
        }
        for t in b0..b0 + len {
            let last = if t == b0 { 0.0 } else { rewards[t - 1] };
            let pred = policy.step(&obs[t * s..(t + 1) * s], last)?;
            let recorded = &actions[t * a..(t + 1) * a];
            eace.add(pred, recorded);
            policy.feed_action(recorded)?;
        }
    }
    Ok(EaceResult {
        eace,
        episodes: setup.chosen.len(),
        source: eps.path.display().to_string(),
    })
}

/// EACE as `cedm eace --json` and `cedm eval --eace-dataset` report it (docs/json.md).
#[derive(Serialize, Debug, Clone)]
pub struct EaceReport {
    pub eace: f64,
    /// Teacher-forced steps measured.
    pub steps: u64,
    pub episodes: usize,
    pub mean_error: f64,
    pub alpha: f64,
    pub delta: f64,
    pub confidence_bins: usize,
    pub teacher_forcing: bool,
    pub dataset: String,
    pub bins: Vec<ConfidenceBin>,
}

/// One confidence bin of EACE: its steps, mean confidence and mean accuracy.
#[derive(Serialize, Debug, Clone)]
pub struct ConfidenceBin {
    pub steps: u64,
    pub confidence: f64,
    pub accuracy: f64,
}

impl EaceResult {
    pub fn report(&self) -> EaceReport {
        let p = EaceParams::default();
        EaceReport {
            eace: self.eace.value(),
            steps: self.eace.steps(),
            episodes: self.episodes,
            mean_error: self.eace.mean_error(),
            alpha: p.alpha,
            delta: p.delta,
            confidence_bins: p.bins,
            teacher_forcing: true,
            dataset: self.source.clone(),
            bins: self
                .eace
                .bins()
                .iter()
                .map(|&(steps, confidence, accuracy)| ConfidenceBin {
                    steps,
                    confidence,
                    accuracy,
                })
                .collect(),
        }
    }
}
