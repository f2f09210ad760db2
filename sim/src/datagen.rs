//! D4RL-style offline datasets made here, following the dataset descriptions of D4RL (Fu et al.
//! 2020, "D4RL: Datasets for Deep Data-Driven Reinforcement Learning", arXiv:2004.07219, and
//! its `d4rl` repository): behaviour policies trained by ARS, then
//! `random`, `medium`, `medium-replay`, `expert` and `medium-expert` levels built the way D4RL
//! built its own.
//!
//! * `random`: uniform actions in `[-1, 1]`.
//! * `medium`: the first ARS snapshot whose evaluation reaches the medium target:
//!   `min(D4RL's medium level, half the expert's return under behaviour noise)` (D4RL: "about
//!   1/3 of the expert"; Hopper 45, HalfCheetah 40, Walker2d about 70 normalised), sampled with
//!   behaviour noise.
//! * `medium-replay`: every rollout ARS made up to the medium snapshot, in order (the analogue
//!   of a SAC replay buffer up to the medium checkpoint).
//! * `expert`: of the 10 best-evaluated snapshots, the best under behaviour noise, sampled so.
//! * `medium-expert`: medium cut after its last complete episode, then expert.
//!
//! Behaviour noise: D4RL's SAC policies sampled from a tanh-Gaussian; a linear policy is
//! deterministic, so medium and expert rollouts add `N(0, 0.03^2)` to each action before the
//! `[-1, 1]` clip. Each action acts rounded to float32, as it is recorded, so that replaying a
//! dataset's actions from its recorded states reproduces it exactly. Episodes end at a fall
//! (`terminals`) or at 1000 steps (`timeouts`); only complete episodes are collected, then the
//! arrays are cut to the requested size, as D4RL did.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;

use cedm_tensorfile::{File, Writer};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Normal};

use crate::ars::{Episode, LinearPolicy, Snapshot, rollout};
use crate::env::{Env, SimError};
use crate::locomotion::{Locomotion, Task};
use crate::score;

/// The generator's version, in every dataset's and ARS cache's metadata; a cache of another
/// version is trained again. 2: actions act as the float32 the dataset records; each episode
/// draws its actions or noise from a generator of its own (so that threads change nothing).
pub const GENERATOR: &str = "cedm-datagen 2";
/// Std of the Gaussian behaviour noise on medium and expert actions. Measured on the ARS
/// policies here: at 0.1 HalfCheetah's best snapshots lose 60-80% of their return (they flip
/// over), at 0.03 about 10-30%, Hopper's 0-10%.
pub const BEHAVIOUR_NOISE: f64 = 0.03;

/// A dataset level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Random,
    Medium,
    MediumReplay,
    Expert,
    MediumExpert,
}

impl Level {
    pub const ALL: [Level; 5] = [
        Level::Random,
        Level::Medium,
        Level::MediumReplay,
        Level::Expert,
        Level::MediumExpert,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Level::Random => "random",
            Level::Medium => "medium",
            Level::MediumReplay => "medium-replay",
            Level::Expert => "expert",
            Level::MediumExpert => "medium-expert",
        }
    }

    pub fn from_name(s: &str) -> Option<Level> {
        Level::ALL.into_iter().find(|l| l.name() == s)
    }
}

/// D4RL's medium level as a raw return (Hopper 45, HalfCheetah 40, Walker2d 70 normalised).
pub fn d4rl_medium_return(task: Task) -> f64 {
    let normalised = match task {
        Task::Hopper => 45.0,
        Task::HalfCheetah => 40.0,
        Task::Walker2d => 70.0,
    };
    let (lo, hi) = score::reference_scores(task.name()).unwrap_or((0.0, 1.0));
    lo + normalised / 100.0 * (hi - lo)
}

fn behaviour_noise() -> Result<Normal<f64>, SimError> {
    Normal::new(0.0, BEHAVIOUR_NOISE).map_err(|e| SimError::Noise {
        std: BEHAVIOUR_NOISE,
        message: format!("{e}"),
    })
}

/// Mean return of `policy` acting with the behaviour noise, over `episodes` fixed seeds.
pub fn noisy_return(task: Task, policy: &LinearPolicy, episodes: u64) -> Result<f64, SimError> {
    let mut env = Locomotion::new(task)?;
    let noise = behaviour_noise()?;
    let mut rng = StdRng::seed_from_u64(0x0E7A_1000);
    let mut total = 0.0;
    let mut act = policy.actor();
    for ep in 0..episodes {
        let e = rollout(&mut env, 0x0E7A_0000 + ep, 1000, false, |o, a| {
            act(o, a);
            a.iter_mut()
                .for_each(|v| *v = (*v + noise.sample(&mut rng)).clamp(-1.0, 1.0));
        })?;
        total += e.ret;
    }
    Ok(total / episodes as f64)
}

/// The medium and expert snapshots of a training run, and the expert's return under the
/// behaviour noise.
///
/// A linear policy's clean evaluation can be a lucky spike, and some snapshots fall apart under
/// noise, so the expert is the best, under behaviour noise, of the 10 snapshots with
/// the highest clean evaluation (8 episodes each). Medium is the first snapshot (before the expert) whose clean
/// evaluation reaches `min(D4RL's medium level, half the expert's noisy return)`.
pub fn pick_levels(task: Task, snapshots: &[Snapshot]) -> Result<(usize, usize, f64), SimError> {
    let mut by_eval: Vec<usize> = (0..snapshots.len()).collect();
    by_eval.sort_by(|&a, &b| {
        snapshots[b]
            .eval_return
            .total_cmp(&snapshots[a].eval_return)
            .then(a.cmp(&b))
    });
    let mut best: Option<(usize, f64)> = None;
    for &i in by_eval.iter().take(10) {
        let r = noisy_return(task, &snapshots[i].policy, 8)?;
        if best.is_none_or(|(_, b)| r > b) {
            best = Some((i, r));
        }
    }
    let Some((expert, expert_return)) = best else {
        return Err(SimError::NoSnapshots);
    };
    let target = d4rl_medium_return(task).min(0.5 * expert_return);
    let medium = (0..=expert)
        .find(|&i| snapshots[i].eval_return >= target)
        .unwrap_or(expert);
    Ok((medium, expert, expert_return))
}

/// Columns of a dataset, float32 as D4RL stores them (qpos/qvel float64, exact states).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub nq: usize,
    pub nv: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub terminals: Vec<u8>,
    pub timeouts: Vec<u8>,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    /// Returns of the complete episodes, in order.
    pub episode_returns: Vec<f64>,
}

impl Dataset {
    pub fn new(env: &Locomotion) -> Self {
        let sp = env.spec();
        Dataset {
            obs_dim: sp.obs_dim,
            act_dim: sp.act_dim,
            nq: sp.nq,
            nv: sp.nv,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn push_episode(&mut self, e: &Episode) {
        for t in &e.transitions {
            self.observations.extend(t.obs.iter().map(|&v| v as f32));
            self.actions.extend(t.action.iter().map(|&v| v as f32));
            self.rewards.push(t.reward as f32);
            self.next_observations
                .extend(t.next_obs.iter().map(|&v| v as f32));
            self.terminals.push(t.terminal as u8);
            self.timeouts.push(t.timeout as u8);
            self.qpos.extend_from_slice(&t.qpos);
            self.qvel.extend_from_slice(&t.qvel);
        }
        self.episode_returns.push(e.ret);
    }

    /// Cut to `n` transitions (the last episode may be left incomplete, as in D4RL).
    pub fn truncate(&mut self, n: usize) {
        if n >= self.len() {
            return;
        }
        let (s, a) = (self.obs_dim, self.act_dim);
        self.observations.truncate(n * s);
        self.next_observations.truncate(n * s);
        self.actions.truncate(n * a);
        self.rewards.truncate(n);
        self.terminals.truncate(n);
        self.timeouts.truncate(n);
        self.qpos.truncate(n * self.nq);
        self.qvel.truncate(n * self.nv);
        let mut done = 0;
        let complete = (0..n)
            .filter(|&i| self.terminals[i] == 1 || self.timeouts[i] == 1)
            .count();
        self.episode_returns.retain(|_| {
            done += 1;
            done <= complete
        });
    }

    /// Cut after the last complete episode.
    pub fn cut_to_complete(&mut self) {
        let last = (0..self.len())
            .rev()
            .find(|&i| self.terminals[i] == 1 || self.timeouts[i] == 1);
        self.truncate(last.map_or(0, |i| i + 1));
    }

    pub fn append(&mut self, o: &Dataset) {
        self.observations.extend_from_slice(&o.observations);
        self.actions.extend_from_slice(&o.actions);
        self.rewards.extend_from_slice(&o.rewards);
        self.next_observations
            .extend_from_slice(&o.next_observations);
        self.terminals.extend_from_slice(&o.terminals);
        self.timeouts.extend_from_slice(&o.timeouts);
        self.qpos.extend_from_slice(&o.qpos);
        self.qvel.extend_from_slice(&o.qvel);
        self.episode_returns.extend_from_slice(&o.episode_returns);
    }

    /// The safetensors bytes: D4RL keys, `infos/qpos`, `infos/qvel`, and one `__metadata__`
    /// entry `dataset` holding a JSON object (one key, so the bytes are reproducible).
    pub fn to_bytes(&self, meta: &serde_json::Value) -> Result<Vec<u8>, SimError> {
        let n = self.len();
        let mut w = Writer::new();
        w.f32("observations", &[n, self.obs_dim], &self.observations)
            .f32("actions", &[n, self.act_dim], &self.actions)
            .f32("rewards", &[n], &self.rewards)
            .f32(
                "next_observations",
                &[n, self.obs_dim],
                &self.next_observations,
            )
            .u8("terminals", &[n], &self.terminals)
            .u8("timeouts", &[n], &self.timeouts)
            .f64("infos/qpos", &[n, self.nq], &self.qpos)
            .f64("infos/qvel", &[n, self.nv], &self.qvel)
            .meta("dataset", meta);
        w.to_bytes().map_err(|e| SimError::Write {
            what: "dataset",
            message: format!("{e}"),
        })
    }
}

/// The generator of episode `k`'s actions or noise in the stream `stream`: each episode has its
/// own, so that it depends on its index alone, whichever thread runs it.
fn episode_rng(stream: u64, k: u64) -> StdRng {
    StdRng::seed_from_u64(stream ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Episodes `0, 1, 2, ...` of `episode` (given an env and the episode's index) on `threads`
/// threads, kept in index order until the dataset holds `n` transitions, then cut to `n`. An
/// episode depends on its index alone, so the dataset is the same, byte for byte, for any number
/// of threads (a thread may finish an episode after the last one kept; it is dropped).
fn collect(
    task: Task,
    n: usize,
    threads: usize,
    episode: impl Fn(&mut Locomotion, u64) -> Result<Episode, SimError> + Sync,
    mut tick: impl FnMut(usize),
) -> Result<Dataset, SimError> {
    let model = Locomotion::compile(task)?;
    let mut ds = Dataset::new(&Locomotion::with_model(task, model.clone()));
    let (next, stop) = (AtomicU64::new(0), AtomicBool::new(false));
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel();
        for _ in 0..threads.max(1) {
            let (tx, model) = (tx.clone(), model.clone());
            let (next, stop, episode) = (&next, &stop, &episode);
            scope.spawn(move || {
                let mut env = Locomotion::with_model(task, model);
                while !stop.load(Ordering::Relaxed) {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    if tx.send((k, episode(&mut env, k))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        // episodes arrive in any order; they are kept in index order
        let mut pending = BTreeMap::new();
        let mut want = 0u64;
        let mut kept = || {
            for (k, e) in &rx {
                pending.insert(k, e);
                while let Some(e) = pending.remove(&want) {
                    ds.push_episode(&e?);
                    want += 1;
                    tick(ds.len().min(n));
                    if ds.len() >= n {
                        return Ok(());
                    }
                }
            }
            Err(SimError::MissingRollout { job: want as usize })
        };
        let r = kept();
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        r
    })?;
    ds.truncate(n);
    Ok(ds)
}

/// Where the reset seeds of [`sample`]'s episodes start, after `seed`: `seed + SAMPLE_SEEDS + k`
/// for episode `k` (apart from [`random`]'s, `seed + k`).
const SAMPLE_SEEDS: u64 = 1_000_000;

/// How far past `seed` the reset seeds of a dataset of `n` transitions reach: [`sample`]'s
/// episode `k` resets from `seed + SAMPLE_SEEDS + k`, medium-expert's expert half is sampled from
/// `seed + 1`, and a dataset keeps at most one episode per transition. A seed above
/// `u64::MAX - seed_span(n)` would wrap them around to 0 (`cedm datagen` refuses it).
pub fn seed_span(n: usize) -> u64 {
    (SAMPLE_SEEDS + 1).saturating_add(n as u64)
}

/// Episodes of uniform random actions until `n` transitions, on `threads` threads (the same
/// bytes for any number).
pub fn random(task: Task, n: usize, seed: u64, threads: usize) -> Result<Dataset, SimError> {
    collect(
        task,
        n,
        threads,
        |env, k| {
            let mut rng = episode_rng(seed ^ 0x5EED_0000, k);
            rollout(env, seed.wrapping_add(k), 1000, true, |_, a| {
                a.iter_mut().for_each(|v| *v = rng.random_range(-1.0..=1.0));
            })
        },
        |_| {},
    )
}

/// Episodes of `policy` with Gaussian behaviour noise until `n` transitions, on `threads`
/// threads (the same bytes for any number); `tick` sees the transitions kept so far.
pub fn sample(
    task: Task,
    policy: &LinearPolicy,
    n: usize,
    seed: u64,
    threads: usize,
    tick: impl FnMut(usize),
) -> Result<Dataset, SimError> {
    let noise = behaviour_noise()?;
    collect(
        task,
        n,
        threads,
        |env, k| {
            let mut rng = episode_rng(seed ^ 0xBE4A_0000, k);
            let mut act = policy.actor();
            rollout(
                env,
                seed.wrapping_add(SAMPLE_SEEDS + k),
                1000,
                true,
                |o, a| {
                    act(o, a);
                    a.iter_mut()
                        .for_each(|v| *v = (*v + noise.sample(&mut rng)).clamp(-1.0, 1.0));
                },
            )
        },
        tick,
    )
}

/// Summary statistics of a dataset's complete episodes (for `cedm data info`).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeStats {
    pub episodes: usize,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
}

/// Split by terminals/timeouts; a trailing incomplete episode is not counted.
pub fn episode_stats(rewards: &[f32], terminals: &[u8], timeouts: &[u8]) -> EpisodeStats {
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    let (mut ret, mut len) = (0.0f64, 0usize);
    for i in 0..rewards.len() {
        ret += rewards[i] as f64;
        len += 1;
        if terminals[i] != 0 || timeouts[i] != 0 {
            returns.push(ret);
            lengths.push(len);
            ret = 0.0;
            len = 0;
        }
    }
    EpisodeStats {
        episodes: returns.len(),
        returns,
        lengths,
    }
}

/// Default ARS iterations per task (a few minutes for Hopper and HalfCheetah on 2 cores, about
/// half an hour for Walker2d).
pub fn default_iterations(task: Task) -> usize {
    match task {
        Task::Hopper => 300,
        Task::HalfCheetah => 150,
        Task::Walker2d => 400,
    }
}

/// Serialise a training run's snapshots (the cache `cedm datagen` reuses).
pub fn snapshots_to_bytes(task: Task, seed: u64, snaps: &[Snapshot]) -> Result<Vec<u8>, SimError> {
    let Some(first) = snaps.first() else {
        return Err(SimError::NoSnapshots);
    };
    let (a, s, i) = (first.policy.act_dim(), first.policy.obs_dim(), snaps.len());
    let cat = |f: fn(&Snapshot) -> &[f64]| snaps.iter().flat_map(f).copied().collect::<Vec<_>>();
    let w_rows: Vec<f64> = snaps.iter().flat_map(|p| p.policy.w_rows()).collect();
    let each = |f: fn(&Snapshot) -> f64| snaps.iter().map(f).collect::<Vec<_>>();
    let meta = serde_json::json!({"env": task.name(), "seed": seed, "iterations": i, "generator": GENERATOR, "algorithm": "ARS V2-t"});
    let mut w = Writer::new();
    w.f64("w", &[i, a, s], &w_rows)
        .f64("mu", &[i, s], &cat(|p| p.policy.mu.as_slice()))
        .f64("sigma", &[i, s], &cat(|p| p.policy.sigma.as_slice()))
        .f64("eval_return", &[i], &each(|p| p.eval_return))
        .f64("env_steps", &[i], &each(|p| p.env_steps as f64))
        .meta("ars", meta);
    w.to_bytes().map_err(|e| SimError::Write {
        what: "ARS snapshots",
        message: format!("{e}"),
    })
}

/// Read the snapshots of a cached ARS run for `task`, refusing a run of other dimensions (a
/// Walker2d run saved under a Hopper name, or any `w` of the wrong shape, once panicked with an
/// index out of bounds in [`LinearPolicy::act`] when its first episode ran).
pub fn snapshots_for_task(task: Task, bytes: &[u8]) -> Result<Vec<Snapshot>, String> {
    let snaps = snapshots_from_bytes(bytes)?;
    let sp = Locomotion::new(task).map_err(|e| format!("{e}"))?.spec();
    if let Some(p) = snaps.first().map(|s| &s.policy)
        && (p.obs_dim(), p.act_dim()) != (sp.obs_dim, sp.act_dim)
    {
        return Err(format!(
            "its policies map {}-dim observations to {} actions; {} has {} and {}",
            p.obs_dim(),
            p.act_dim(),
            task.name(),
            sp.obs_dim,
            sp.act_dim
        ));
    }
    Ok(snaps)
}

/// Read snapshots written by [`snapshots_to_bytes`].
pub fn snapshots_from_bytes(bytes: &[u8]) -> Result<Vec<Snapshot>, String> {
    let st = File::parse(bytes).map_err(|e| format!("{e}"))?;
    let get = |k: &str| -> Result<(Vec<f64>, Vec<usize>), String> {
        let t = st.tensor(k).ok_or_else(|| format!("no tensor {k}"))?;
        match t.dtype() {
            cedm_tensorfile::Dtype::F64 => Ok((t.to_f64().unwrap_or_default(), t.shape().to_vec())),
            _ => Err("its tensors are not all float64".into()),
        }
    };
    let (w, ws) = get("w")?;
    let (mu, _) = get("mu")?;
    let (sd, _) = get("sigma")?;
    let (ev, _) = get("eval_return")?;
    let (steps, _) = get("env_steps")?;
    let [i, a, s] = ws[..] else {
        return Err("w is not [I, A, S]".into());
    };
    let want = [
        (w.len(), i * a * s, "w"),
        (mu.len(), i * s, "mu"),
        (sd.len(), i * s, "sigma"),
        (ev.len(), i, "eval_return"),
        (steps.len(), i, "env_steps"),
    ];
    if let Some((got, need, k)) = want.iter().find(|(got, need, _)| got != need) {
        return Err(format!(
            "'{k}' holds {got} values where w [{i}, {a}, {s}] needs {need}"
        ));
    }
    for (k, v) in [("w", &w), ("mu", &mu), ("sigma", &sd), ("eval_return", &ev)] {
        if let Some(j) = v.iter().position(|x| !x.is_finite()) {
            return Err(format!("'{k}' holds NaN or Inf at flat index {j}"));
        }
    }
    Ok((0..i)
        .map(|k| Snapshot {
            iteration: k,
            policy: LinearPolicy::from_rows(
                a,
                s,
                &w[k * a * s..(k + 1) * a * s],
                &mu[k * s..(k + 1) * s],
                &sd[k * s..(k + 1) * s],
            ),
            eval_return: ev[k],
            env_steps: steps[k] as u64,
        })
        .collect())
}
