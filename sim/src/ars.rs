//! Augmented Random Search, V2-t (Mania, Guy & Recht 2018; modestyachts/ARS `code/ars.py`):
//! a linear policy `a = W (s - mu) / sigma` on running-normalised observations, trained by
//! finite differences along random directions, the top `b` of `N` directions per update.
//!
//! As the official code: `W` starts at zero; `mu`, `sigma` are the running mean and std of every
//! state the training (perturbed) rollouts visit, frozen within an iteration and refreshed at
//! its end, `sigma < 1e-7` treated as infinite; each rollout's return is `sum(r_t - shift)`.
//! Unlike it, actions are clipped to `[-1, 1]` before the env, as D4RL's NormalizedBoxEnv does,
//! so that training rollouts (the medium-replay data) and evaluation act alike.
//!
//! Deterministic for a seed on any number of threads: directions come from one generator, each
//! rollout resets with a seed derived from (seed, iteration, direction, sign), and the
//! per-rollout state statistics are merged in direction order.

use std::sync::Arc;

use mujoco_rs::prelude::MjModel;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use crate::env::{Env, SimError};
use crate::locomotion::{Locomotion, Task};

/// ARS hyperparameters: Mania, Guy and Recht 2018, "Simple random search provides a competitive
/// approach to reinforcement learning" (arXiv:1803.07055), the paper's table as
/// rl-baselines3-zoo's `hyperparams/ars.yml` records it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArsConfig {
    pub step_size: f64,
    pub directions: usize,
    pub top: usize,
    pub noise: f64,
    pub shift: f64,
    pub rollout_len: usize,
}

impl ArsConfig {
    pub fn for_task(task: Task) -> ArsConfig {
        let (step_size, directions, top, noise, shift) = match task {
            Task::HalfCheetah => (0.02, 32, 4, 0.03, 0.0),
            Task::Hopper => (0.01, 8, 4, 0.025, 1.0),
            Task::Walker2d => (0.03, 40, 30, 0.025, 1.0),
        };
        ArsConfig {
            step_size,
            directions,
            top,
            noise,
            shift,
            rollout_len: 1000,
        }
    }
}

/// A linear policy with its observation normalisation.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearPolicy {
    pub w: Vec<f64>, // (A, S)
    pub mu: Vec<f64>,
    pub sigma: Vec<f64>,
    pub act_dim: usize,
    pub obs_dim: usize,
}

impl LinearPolicy {
    pub fn zeros(obs_dim: usize, act_dim: usize) -> Self {
        LinearPolicy {
            w: vec![0.0; act_dim * obs_dim],
            mu: vec![0.0; obs_dim],
            sigma: vec![1.0; obs_dim],
            act_dim,
            obs_dim,
        }
    }

    /// `clip(W (s - mu) / sigma + delta, -1, 1)`, with `delta` an optional perturbation of `W`.
    pub fn act(&self, obs: &[f64], perturb: Option<(&[f64], f64)>, out: &mut [f64]) {
        let s = self.obs_dim;
        for (i, o) in out.iter_mut().enumerate().take(self.act_dim) {
            let mut acc = 0.0;
            for j in 0..s {
                let x = if self.sigma[j] < 1e-7 {
                    0.0
                } else {
                    (obs[j] - self.mu[j]) / self.sigma[j]
                };
                let mut w = self.w[i * s + j];
                if let Some((d, nu)) = perturb {
                    w += nu * d[i * s + j];
                }
                acc += w * x;
            }
            *o = acc.clamp(-1.0, 1.0);
        }
    }
}

/// Welford running mean and variance, mergeable (Chan et al.).
#[derive(Debug, Clone, PartialEq)]
pub struct RunningStat {
    pub n: f64,
    pub mean: Vec<f64>,
    pub m2: Vec<f64>,
}

impl RunningStat {
    pub fn new(dim: usize) -> Self {
        RunningStat {
            n: 0.0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    pub fn push(&mut self, x: &[f64]) {
        self.n += 1.0;
        for ((m, m2), &v) in self.mean.iter_mut().zip(&mut self.m2).zip(x) {
            let d = v - *m;
            *m += d / self.n;
            *m2 += d * (v - *m);
        }
    }

    pub fn merge(&mut self, o: &RunningStat) {
        if o.n == 0.0 {
            return;
        }
        let n = self.n + o.n;
        for i in 0..self.mean.len() {
            let d = o.mean[i] - self.mean[i];
            self.mean[i] += d * o.n / n;
            self.m2[i] += o.m2[i] + d * d * self.n * o.n / n;
        }
        self.n = n;
    }

    pub fn std(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m2| {
                if self.n > 1.0 {
                    (m2 / (self.n - 1.0)).sqrt()
                } else {
                    1.0
                }
            })
            .collect()
    }
}

/// One transition of a rollout, for datasets.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub obs: Vec<f64>,
    pub action: Vec<f64>,
    pub reward: f64,
    pub next_obs: Vec<f64>,
    pub terminal: bool,
    pub timeout: bool,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

/// The outcome of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub ret: f64,
    pub steps: usize,
    pub stats: RunningStat,
    pub transitions: Vec<Transition>,
}

/// Roll one episode of `act` from `reset(seed)`, at most `max_len` steps.
///
/// The env is given each action rounded to float32, the precision a dataset records it in (as
/// D4RL's float32 policies acted), so that a dataset's recorded actions, replayed from its
/// recorded states, reproduce it bit for bit (`cedm sim --dataset`).
pub fn rollout(
    env: &mut Locomotion,
    seed: u64,
    max_len: usize,
    record: bool,
    mut act: impl FnMut(&[f64], &mut [f64]),
) -> Result<Episode, SimError> {
    let sp = env.spec();
    let mut obs = env.reset(seed).to_vec();
    let mut stats = RunningStat::new(sp.obs_dim);
    let mut a = vec![0.0; sp.act_dim];
    let (mut ret, mut steps, mut transitions) = (0.0, 0, Vec::new());
    while steps < max_len {
        stats.push(&obs);
        act(&obs, &mut a);
        a.iter_mut().for_each(|v| *v = *v as f32 as f64);
        let (qpos, qvel) = if record {
            (env.qpos().to_vec(), env.qvel().to_vec())
        } else {
            (vec![], vec![])
        };
        let s = env.step(&a)?;
        ret += s.reward;
        steps += 1;
        let (terminal, timeout) = (
            s.terminated,
            !s.terminated && (s.truncated || steps == max_len),
        );
        if record {
            transitions.push(Transition {
                obs: obs.clone(),
                action: a.clone(),
                reward: s.reward,
                next_obs: s.obs.to_vec(),
                terminal,
                timeout,
                qpos,
                qvel,
            });
        }
        obs.copy_from_slice(s.obs);
        if terminal || timeout {
            break;
        }
    }
    Ok(Episode {
        ret,
        steps,
        stats,
        transitions,
    })
}

/// A policy saved at the end of an iteration, with its evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub iteration: usize,
    pub policy: LinearPolicy,
    /// Mean unperturbed return over the evaluation episodes (raw reward, no shift).
    pub eval_return: f64,
    /// Environment steps used by training so far.
    pub env_steps: u64,
}

/// Training progress reported after each iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    pub iteration: usize,
    pub eval_return: f64,
    pub env_steps: u64,
}

fn rollout_seed(seed: u64, iteration: usize, k: usize, sign: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((iteration as u64) << 24) ^ ((k as u64) << 2) ^ sign
}

/// Train for `iterations`; every rollout of iterations `< record_until` goes, in order, to
/// `sink` (for a medium-replay dataset). `threads` rollouts run at once.
pub fn train(
    task: Task,
    seed: u64,
    iterations: usize,
    threads: usize,
    record_until: usize,
    mut progress: impl FnMut(Progress),
    mut sink: impl FnMut(Episode),
) -> Result<Vec<Snapshot>, SimError> {
    let cfg = ArsConfig::for_task(task);
    let model: Arc<MjModel> = Locomotion::new(task)?.model();
    let mut envs: Vec<Locomotion> = (0..threads.max(1))
        .map(|_| Locomotion::with_model(task, model.clone()))
        .collect();
    let sp = envs[0].spec();
    let mut policy = LinearPolicy::zeros(sp.obs_dim, sp.act_dim);
    let mut stat = RunningStat::new(sp.obs_dim);
    let mut rng = StdRng::seed_from_u64(seed);
    let mut snapshots = Vec::new();
    let mut env_steps = 0u64;
    let n_w = sp.obs_dim * sp.act_dim;
    for it in 0..iterations {
        let deltas: Vec<Vec<f64>> = (0..cfg.directions)
            .map(|_| (0..n_w).map(|_| StandardNormal.sample(&mut rng)).collect())
            .collect();
        let record = it < record_until;
        // (direction, sign) jobs split over threads; results land in job order
        let jobs: Vec<(usize, u64)> = (0..cfg.directions)
            .flat_map(|k| [(k, 0u64), (k, 1u64)])
            .collect();
        let mut results: Vec<Option<Result<Episode, SimError>>> =
            (0..jobs.len()).map(|_| None).collect();
        let chunk = jobs.len().div_ceil(envs.len());
        std::thread::scope(|scope| {
            for ((env, jobs), out) in envs
                .iter_mut()
                .zip(jobs.chunks(chunk))
                .zip(results.chunks_mut(chunk))
            {
                let (policy, deltas, cfg) = (&policy, &deltas, &cfg);
                scope.spawn(move || {
                    for (&(k, sign), slot) in jobs.iter().zip(out.iter_mut()) {
                        let nu = if sign == 0 { cfg.noise } else { -cfg.noise };
                        let d = &deltas[k];
                        *slot = Some(rollout(
                            env,
                            rollout_seed(seed, it, k, sign),
                            cfg.rollout_len,
                            record,
                            |o, a| policy.act(o, Some((d, nu)), a),
                        ));
                    }
                });
            }
        });
        let mut eps = Vec::with_capacity(jobs.len());
        for (job, r) in results.into_iter().enumerate() {
            eps.push(r.unwrap_or(Err(SimError::MissingRollout { job }))?);
        }
        let shifted = |e: &Episode| e.ret - cfg.shift * e.steps as f64;
        let mut order: Vec<usize> = (0..cfg.directions).collect();
        let score = |k: usize| shifted(&eps[2 * k]).max(shifted(&eps[2 * k + 1]));
        order.sort_by(|&a, &b| score(b).total_cmp(&score(a)).then(a.cmp(&b)));
        let top = &order[..cfg.top.min(cfg.directions)];
        let rets: Vec<f64> = top
            .iter()
            .flat_map(|&k| [shifted(&eps[2 * k]), shifted(&eps[2 * k + 1])])
            .collect();
        let mean = rets.iter().sum::<f64>() / rets.len() as f64;
        let sd =
            (rets.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / rets.len() as f64).sqrt();
        if sd > 0.0 {
            let scale = cfg.step_size / (top.len() as f64 * sd);
            for &k in top {
                let diff = shifted(&eps[2 * k]) - shifted(&eps[2 * k + 1]);
                for (w, d) in policy.w.iter_mut().zip(&deltas[k]) {
                    *w += scale * diff * d;
                }
            }
        }
        for e in &eps {
            stat.merge(&e.stats);
            env_steps += e.steps as u64;
        }
        policy.mu = stat.mean.clone();
        policy.sigma = stat.std();
        // evaluate the updated policy, unperturbed, on two fixed seeds
        let mut eval = 0.0;
        for j in 0..2u64 {
            let e = rollout(
                &mut envs[0],
                seed ^ (0xE7A1 << 16) ^ j,
                cfg.rollout_len,
                false,
                |o, a| policy.act(o, None, a),
            )?;
            eval += e.ret / 2.0;
        }
        if record {
            eps.into_iter().for_each(&mut sink);
        }
        snapshots.push(Snapshot {
            iteration: it,
            policy: policy.clone(),
            eval_return: eval,
            env_steps,
        });
        progress(Progress {
            iteration: it,
            eval_return: eval,
            env_steps,
        });
    }
    Ok(snapshots)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_stat_merge_equals_one_pass() {
        let xs: Vec<Vec<f64>> = (0..50)
            .map(|i| vec![i as f64 * 0.3, (i as f64).sin()])
            .collect();
        let mut all = RunningStat::new(2);
        xs.iter().for_each(|x| all.push(x));
        let (mut a, mut b) = (RunningStat::new(2), RunningStat::new(2));
        xs[..17].iter().for_each(|x| a.push(x));
        xs[17..].iter().for_each(|x| b.push(x));
        a.merge(&b);
        for i in 0..2 {
            assert!((a.mean[i] - all.mean[i]).abs() < 1e-12);
            assert!((a.std()[i] - all.std()[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn tiny_sigma_zeroes_the_input_and_actions_are_clipped() {
        let mut p = LinearPolicy::zeros(2, 1);
        p.w = vec![5.0, 100.0];
        p.sigma = vec![1.0, 1e-9];
        let mut a = [0.0];
        p.act(&[0.1, 3.0], None, &mut a);
        assert!((a[0] - 0.5).abs() < 1e-12);
        p.act(&[1.0, 3.0], None, &mut a);
        assert_eq!(a[0], 1.0);
    }
}
