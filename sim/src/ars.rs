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
//!
//! The algebra is nalgebra's (`W` a `DMatrix` (A, S), `mu`, `sigma` and the statistics
//! `DVector`s (S)), written so that every float operation and every sum's order is that of the
//! index loops it replaced: `W x` is `gemv`, column by column from +0.0 (never `dot`, which sums
//! in 8 lanes, nor a matrix product, which may take matrixmultiply's FMA kernels); scalar
//! factors keep their association (`d * n_o / n`, not `d * (n_o / n)`). So `cedm datagen` and
//! the ARS caches keep their bytes (`tests::act_is_the_plain_loop_bit_for_bit`).

use std::sync::Arc;

use mujoco_rs::prelude::MjModel;
use nalgebra::{DMatrix, DVector, DVectorViewMut};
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
    pub w: DMatrix<f64>,     // (A, S)
    pub mu: DVector<f64>,    // (S)
    pub sigma: DVector<f64>, // (S)
}

impl LinearPolicy {
    pub fn zeros(obs_dim: usize, act_dim: usize) -> Self {
        LinearPolicy {
            w: DMatrix::zeros(act_dim, obs_dim),
            mu: DVector::zeros(obs_dim),
            sigma: DVector::from_element(obs_dim, 1.0),
        }
    }

    /// From `w` row by row, (A, S) as the ARS cache stores it, and `mu`, `sigma` (S).
    ///
    /// # Panics
    /// If `w` does not hold `A * S` values or `mu`, `sigma` not `S` (the cache reader checks).
    pub fn from_rows(act_dim: usize, obs_dim: usize, w: &[f64], mu: &[f64], sigma: &[f64]) -> Self {
        assert!(
            mu.len() == obs_dim && sigma.len() == obs_dim,
            "mu, sigma are not (S)"
        );
        LinearPolicy {
            w: DMatrix::from_row_slice(act_dim, obs_dim, w),
            mu: DVector::from_column_slice(mu),
            sigma: DVector::from_column_slice(sigma),
        }
    }

    /// `W` row by row, (A * S): the ARS cache's layout (nalgebra stores columns).
    pub fn w_rows(&self) -> Vec<f64> {
        self.w.transpose().as_slice().to_vec()
    }

    pub fn obs_dim(&self) -> usize {
        self.w.ncols()
    }

    pub fn act_dim(&self) -> usize {
        self.w.nrows()
    }

    /// The policy of a training rollout: `W + nu delta`, the same normalisation.
    pub fn perturbed(&self, delta: &DMatrix<f64>, nu: f64) -> LinearPolicy {
        LinearPolicy {
            w: &self.w + delta * nu,
            mu: self.mu.clone(),
            sigma: self.sigma.clone(),
        }
    }

    /// `out = clip(W x, -1, 1)`, `x = (s - mu) / sigma` (0 where `sigma < 1e-7`) written into
    /// the scratch `x` (S); `out` (A). Allocates nothing.
    pub fn act(&self, obs: &[f64], x: &mut DVector<f64>, out: &mut [f64]) {
        x.copy_from_slice(obs);
        x.zip_zip_apply(&self.mu, &self.sigma, |x, mu, sd| {
            *x = if sd < 1e-7 { 0.0 } else { (*x - mu) / sd }
        });
        let a = self.act_dim();
        let mut out = DVectorViewMut::from_slice(&mut out[..a], a);
        // beta 1 over zeros, not beta 0: each sum starts from +0.0 as the loop it replaced did
        // (with beta 0 an all-zero row would give -0.0 where the datasets hold +0.0)
        out.fill(0.0);
        out.gemv(1.0, &self.w, x, 1.0);
        out.apply(|v| *v = v.clamp(-1.0, 1.0));
    }

    /// [`LinearPolicy::act`] as [`rollout`] takes it, its scratch made once.
    pub fn actor(&self) -> impl FnMut(&[f64], &mut [f64]) + '_ {
        let mut x = DVector::zeros(self.obs_dim());
        move |obs, out| self.act(obs, &mut x, out)
    }
}

/// Welford running mean and variance, mergeable (Chan et al.).
#[derive(Debug, Clone, PartialEq)]
pub struct RunningStat {
    pub n: f64,
    pub mean: DVector<f64>, // (S)
    pub m2: DVector<f64>,   // (S)
}

impl RunningStat {
    pub fn new(dim: usize) -> Self {
        RunningStat {
            n: 0.0,
            mean: DVector::zeros(dim),
            m2: DVector::zeros(dim),
        }
    }

    /// One observation, in place (every step of every rollout): `d = x - mean`,
    /// `mean += d / n`, `m2 += d (x - mean)`, per component.
    pub fn push(&mut self, x: &[f64]) {
        self.n += 1.0;
        for ((m, m2), &v) in self.mean.iter_mut().zip(self.m2.iter_mut()).zip(x) {
            let d = v - *m;
            *m += d / self.n;
            *m2 += d * (v - *m);
        }
    }

    /// Chan et al.: `d = mean_o - mean`, `mean += d n_o / n`, `m2 += m2_o + d^2 n n_o / n`.
    pub fn merge(&mut self, o: &RunningStat) {
        if o.n == 0.0 {
            return;
        }
        let n = self.n + o.n;
        let d = &o.mean - &self.mean;
        self.mean += &d * o.n / n;
        self.m2 += &o.m2 + d.component_mul(&d) * self.n * o.n / n;
        self.n = n;
    }

    /// The sample std (S), 1 until two observations.
    pub fn std(&self) -> DVector<f64> {
        if self.n > 1.0 {
            self.m2.map(|m2| (m2 / (self.n - 1.0)).sqrt())
        } else {
            DVector::from_element(self.m2.len(), 1.0)
        }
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
    let model: Arc<MjModel> = Locomotion::compile(task)?;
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
        // each direction drawn row by row, (A, S)
        let deltas: Vec<DMatrix<f64>> = (0..cfg.directions)
            .map(|_| {
                let draws = (0..n_w).map(|_| StandardNormal.sample(&mut rng));
                DMatrix::from_row_iterator(sp.act_dim, sp.obs_dim, draws)
            })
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
                        let perturbed = policy.perturbed(&deltas[k], nu);
                        *slot = Some(rollout(
                            env,
                            rollout_seed(seed, it, k, sign),
                            cfg.rollout_len,
                            record,
                            perturbed.actor(),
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
                policy.w += &deltas[k] * (scale * diff);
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
                policy.actor(),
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

    /// The index loops `act`, `perturbed`, `merge` and `std` replaced, kept as their oracle:
    /// every dataset and ARS cache made before nalgebra came from these.
    mod plain {
        pub fn act(w: &[f64], mu: &[f64], sigma: &[f64], obs: &[f64], out: &mut [f64]) {
            let s = mu.len();
            for (i, o) in out.iter_mut().enumerate() {
                let mut acc = 0.0;
                for j in 0..s {
                    let x = if sigma[j] < 1e-7 {
                        0.0
                    } else {
                        (obs[j] - mu[j]) / sigma[j]
                    };
                    acc += w[i * s + j] * x;
                }
                *o = acc.clamp(-1.0, 1.0);
            }
        }

        /// `(n, mean, m2)` after merging `o` into `a`.
        pub fn merge(
            a: (f64, &[f64], &[f64]),
            o: (f64, &[f64], &[f64]),
        ) -> (f64, Vec<f64>, Vec<f64>) {
            let (mut mean, mut m2) = (a.1.to_vec(), a.2.to_vec());
            let n = a.0 + o.0;
            for i in 0..mean.len() {
                let d = o.1[i] - mean[i];
                mean[i] += d * o.0 / n;
                m2[i] += o.2[i] + d * d * a.0 * o.0 / n;
            }
            (n, mean, m2)
        }
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Hopper-, Walker2d-sized policies with unit-scale weights, inputs and perturbations, one
    /// input dimension switched off by a tiny sigma, and, at `obs = mu`, rows whose every product
    /// is 0 or -0 (all -0 in the negative policy), whose sum is +0 from the plain loop's `0.0 + ...`.
    #[test]
    fn act_is_the_plain_loop_bit_for_bit() {
        let mut rng = StdRng::seed_from_u64(7);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        for (a, s, negative) in [(3, 11, false), (6, 17, false), (2, 3, true)] {
            let rows: Vec<f64> = (0..a * s)
                .map(|_| if negative { -normal().abs() } else { normal() })
                .collect();
            let delta: Vec<f64> = (0..a * s).map(|_| normal()).collect();
            let mu: Vec<f64> = (0..s).map(|_| normal()).collect();
            let mut sigma: Vec<f64> = (0..s).map(|_| normal().abs() + 0.1).collect();
            sigma[s / 2] = 1e-9;
            let nu = -0.025;
            let pert: Vec<f64> = rows.iter().zip(&delta).map(|(w, d)| w + nu * d).collect();
            let p = LinearPolicy::from_rows(a, s, &rows, &mu, &sigma);
            let pp = p.perturbed(&DMatrix::from_row_slice(a, s, &delta), nu);
            assert_eq!(bits(&pp.w_rows()), bits(&pert), "W + nu delta, ({a}, {s})");
            let (mut act, mut act_pert) = (p.actor(), pp.actor());
            for t in 0..50 {
                let obs: Vec<f64> = if t == 0 {
                    mu.clone() // x = 0: every product is 0 or -0
                } else {
                    (0..s)
                        .map(|j| mu[j] + 3.0 * normal() * sigma[j].max(0.1))
                        .collect()
                };
                let (mut got, mut want) = (vec![0.0; a], vec![0.0; a]);
                for (policy, w, act) in [(&p, &rows, &mut act), (&pp, &pert, &mut act_pert)] {
                    act(&obs, &mut got);
                    plain::act(
                        w,
                        policy.mu.as_slice(),
                        policy.sigma.as_slice(),
                        &obs,
                        &mut want,
                    );
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "({a}, {s}) step {t}: {got:?} vs {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn merge_and_std_are_the_plain_loop_bit_for_bit() {
        let mut rng = StdRng::seed_from_u64(11);
        let (mut a, mut b) = (RunningStat::new(17), RunningStat::new(17));
        for k in 0..300 {
            let x: Vec<f64> = (0..17)
                .map(|j| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    (j as f64 + 1.0) * z + j as f64
                })
                .collect();
            if k % 3 == 0 { b.push(&x) } else { a.push(&x) }
        }
        let (n, mean, m2) = plain::merge(
            (a.n, a.mean.as_slice(), a.m2.as_slice()),
            (b.n, b.mean.as_slice(), b.m2.as_slice()),
        );
        a.merge(&b);
        assert_eq!(a.n, n);
        assert_eq!(bits(a.mean.as_slice()), bits(&mean));
        assert_eq!(bits(a.m2.as_slice()), bits(&m2));
        let sd: Vec<f64> = m2.iter().map(|m2| (m2 / (n - 1.0)).sqrt()).collect();
        assert_eq!(bits(a.std().as_slice()), bits(&sd));
    }

    #[test]
    fn w_rows_is_the_cache_layout() {
        let p =
            LinearPolicy::from_rows(2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[0.0; 3], &[1.0; 3]);
        assert_eq!((p.act_dim(), p.obs_dim()), (2, 3));
        assert_eq!(p.w[(0, 1)], 2.0);
        assert_eq!(p.w[(1, 0)], 4.0);
        assert_eq!(p.w_rows(), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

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
        let p = LinearPolicy::from_rows(1, 2, &[5.0, 100.0], &[0.0, 0.0], &[1.0, 1e-9]);
        let mut act = p.actor();
        let mut a = [0.0];
        act(&[0.1, 3.0], &mut a);
        assert!((a[0] - 0.5).abs() < 1e-12);
        act(&[1.0, 3.0], &mut a);
        assert_eq!(a[0], 1.0);
    }
}
