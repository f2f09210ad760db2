//! EACE (the paper's appendix D.1: alpha 10, delta 0.1, 10 bins), teacher-forced over a
//! dataset's recorded episodes: `cedm eace`, and `cedm eval --eace-dataset`.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use cedm_models::Model;
use cedm_models::format::HeldOutCfg;
use cedm_runtime::metrics::{Eace, EaceParams};
use cedm_runtime::{Conditioning, SequenceModel};
use serde::Serialize;

use crate::eval::target::{hist_mode, measure_of};
use crate::files::{Array, load_model, metadata, read_arrays, take};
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
    check_dataset_env(&model, &a.dataset, a.force_env)?;
    let r = eace_over(&model, &a.dataset, a.episodes, ALL_HERE)?;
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

/// Recorded episodes of a dataset file (complete ones: a terminal or a timeout ends each).
pub struct Recorded {
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub bounds: Vec<(usize, usize)>,
    /// For a held-out file (`level: heldout`, written by `train`): the training dataset's
    /// indices of its episodes, in its order.
    pub heldout_of: Option<Vec<usize>>,
}

pub fn read_episodes(path: &Path, s: usize, a: usize) -> Result<Recorded> {
    let mut arr = read_arrays(path)?;
    let mut take =
        |name: &str, cols: Option<usize>, why: &str| take(&mut arr, path, name, cols, why);
    let obs = take(
        "observations",
        Some(s),
        &format!("the policy needs {s}-dim observations"),
    )?;
    let act = take(
        "actions",
        Some(a),
        &format!("the policy needs {a}-dim actions"),
    )?;
    let rew = take("rewards", None, "")?;
    let d4rl = "a dataset needs terminals and timeouts (D4RL keys)";
    let term = take("terminals", None, d4rl)?;
    let tout = take("timeouts", None, d4rl)?;
    let n = rew.shape[0];
    if obs.shape[0] != n || act.shape[0] != n || term.shape[0] != n || tout.shape[0] != n {
        bail!("{}: the D4RL keys have different lengths", path.display());
    }
    let mut bounds = Vec::new();
    let mut start = 0;
    for i in 0..n {
        if term.data[i] > 0.0 || tout.data[i] > 0.0 {
            bounds.push((start, i + 1));
            start = i + 1;
        }
    }
    if bounds.is_empty() {
        bail!(
            "{} holds no complete episode (no terminal or timeout is set)",
            path.display()
        );
    }
    let meta: serde_json::Value = metadata(path, "dataset")
        .and_then(|m| serde_json::from_str(&m).ok())
        .unwrap_or_default();
    let heldout_of = (meta["level"] == "heldout").then(|| {
        meta["episodes"]
            .as_array()
            .map(|v| {
                v.iter()
                    .filter_map(|e| e.as_u64())
                    .map(|e| e as usize)
                    .collect()
            })
            .unwrap_or_default()
    });
    let f = |v: Array| v.data.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    Ok(Recorded {
        observations: f(obs),
        actions: f(act),
        rewards: f(rew),
        bounds,
        heldout_of,
    })
}

/// EACE with its context: the value and what it covered.
pub struct EaceResult {
    pub eace: Eace,
    pub episodes: usize,
    pub source: String,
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

/// Refuse a dataset recorded in another env than the policy's (by the env its metadata names;
/// HalfCheetah and Walker2d share dims, so dims alone cannot tell), unless `force_env`.
pub fn check_dataset_env(model: &Model, path: &Path, force_env: bool) -> Result<()> {
    let meta = metadata(path, "dataset").unwrap_or_default();
    let recorded = serde_json::from_str::<serde_json::Value>(&meta)
        .ok()
        .and_then(|v| v.get("env").and_then(|e| e.as_str()).map(String::from));
    let own = &model.config().env;
    match recorded {
        Some(env) if &env != own && !force_env => bail!(
            "{} was recorded in {env}, but the policy was made for {own}; pass a {own} dataset, \
             or --force-env to measure it there anyway",
            path.display()
        ),
        _ => Ok(()),
    }
}

/// Episode `i` of `eps` must be the held-out episode `h` the policy recorded: its length and
/// return (to 1e-3 of it), or the EACE would be of other episodes than the policy held out.
fn same_episode(eps: &Recorded, path: &Path, i: usize, h: &HeldOutCfg, all: &str) -> Result<()> {
    let (b0, b1) = eps.bounds[i];
    let ret: f64 = eps.rewards[b0..b1].iter().map(|&r| r as f64).sum();
    if b1 - b0 != h.len || (ret - h.ret).abs() > 1e-3 * h.ret.abs().max(1.0) {
        bail!(
            "episode {i} of {} has {} steps and return {ret:.1}, but the policy's held-out \
             episode {} had {} steps and return {:.1}: the file is not the dataset (or held-out \
             file) this policy was trained with; pass that one, or {all}",
            path.display(),
            b1 - b0,
            h.episode,
            h.len,
            h.ret
        );
    }
    Ok(())
}

/// EACE over recorded episodes with teacher forcing: each episode is its own target (its
/// distribution-to-go rows, or its return), the recorded actions fill the context, and each
/// step's prediction is compared with the recorded action.
/// `all` is how the caller's user asks for every episode ([`ALL_HERE`], [`ALL_FROM_EVAL`]).
pub fn eace_over(model: &Model, path: &Path, set: EpisodeSet, all: &str) -> Result<EaceResult> {
    let spec = model.spec();
    let (s, a) = (spec.state_dim, spec.act_dim);
    let eps = read_episodes(path, s, a)?;
    let held = &model.config().heldout;
    let chosen: Vec<usize> = match (set, &eps.heldout_of) {
        (EpisodeSet::All, _) => (0..eps.bounds.len()).collect(),
        (EpisodeSet::Heldout, Some(of)) => {
            // a held-out file: its episodes must be this policy's (when it lists them)
            if !held.is_empty() {
                let mut mine: Vec<usize> = held.iter().map(|h| h.episode).collect();
                let mut its = of.clone();
                mine.sort_unstable();
                its.sort_unstable();
                if mine != its || of.len() != eps.bounds.len() {
                    bail!(
                        "{} holds the held-out episodes {of:?} of another run, but this policy \
                         held out {mine:?} of its training dataset: pass the heldout.safetensors \
                         written with this policy, or {all}",
                        path.display()
                    );
                }
                for (i, e) in of.iter().enumerate() {
                    if let Some(h) = held.iter().find(|h| h.episode == *e) {
                        same_episode(&eps, path, i, h, all)?;
                    }
                }
            }
            (0..eps.bounds.len()).collect()
        }
        (EpisodeSet::Heldout, None) => {
            if held.is_empty() {
                bail!(
                    "the policy lists no held-out episodes (it was not written by `train`); \
                     measure over every episode of the file with {all}"
                );
            }
            for h in held {
                if h.episode >= eps.bounds.len() {
                    bail!(
                        "{} has {} episodes but the policy's held-out episode {} is beyond them: \
                         is it the training dataset? pass its heldout.safetensors, or {all}",
                        path.display(),
                        eps.bounds.len(),
                        h.episode
                    );
                }
                same_episode(&eps, path, h.episode, h, all)?;
            }
            held.iter().map(|h| h.episode).collect()
        }
    };
    let m = measure_of(model);
    let mut eace = Eace::new(EaceParams::default());
    for &e in &chosen {
        let (b0, b1) = eps.bounds[e];
        let len = (b1 - b0).min(spec.max_ep_len);
        let mut policy = model.policy();
        let rows;
        match model.conditioning() {
            Conditioning::Histogram { n_bins, .. } => {
                let m = m.as_ref().map_err(|e| anyhow::anyhow!("{e}"))?;
                let fi = m.feature_index;
                let feats: Vec<f32> = (b0..b0 + len)
                    .map(|t| eps.observations[t * s + fi])
                    .collect();
                let mut r = vec![0.0f32; len * n_bins];
                m.bins.dist_to_go(&feats, hist_mode(model), &mut r)?;
                rows = r;
                policy.set_conditioning(Conditioning::Histogram {
                    rows: &rows,
                    n_bins,
                })?;
            }
            Conditioning::ReturnToGo { scale, .. } => {
                let ret: f64 = eps.rewards[b0..b1].iter().map(|&r| r as f64).sum();
                policy.set_conditioning(Conditioning::ReturnToGo { target: ret, scale })?;
            }
        }
        for t in b0..b0 + len {
            let last = if t == b0 {
                0.0
            } else {
                eps.rewards[t - 1] as f64
            };
            let pred = policy.step(&eps.observations[t * s..(t + 1) * s], last)?;
            let recorded = &eps.actions[t * a..(t + 1) * a];
            eace.add(pred, recorded);
            policy.feed_action(recorded)?;
        }
    }
    Ok(EaceResult {
        eace,
        episodes: chosen.len(),
        source: path.display().to_string(),
    })
}
