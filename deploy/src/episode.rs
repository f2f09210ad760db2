//! The episode engine that `rollout`, `eval` and `run` share: which task a policy runs in (the
//! one env check), the conversions between the simulator's f64 and the policy's f32, how an
//! episode ends, and one closed-loop episode.

use anyhow::{Context as _, Result, bail};
use cedm_models::Model;
use cedm_runtime::{Policy, SequenceModel, StepError};
use cedm_sim::{Env, Locomotion, Task, score};
use serde::Serialize;

use crate::args::{ClosedLoopArgs, EnvArg};

/// The task a policy runs in: `env`, or the env the policy was exported for. The policy and the
/// task must agree in dims (nothing runs across them); in name too, unless `force_env`.
pub fn check_env(model: &Model, env: Option<EnvArg>, force_env: bool) -> Result<Task> {
    let own = model.config().env.as_str();
    let task = match env {
        Some(e) => e.task(),
        None => Task::from_name(own)?,
    };
    let spec = model.spec();
    let sp = Locomotion::new(task)?.spec();
    if (sp.obs_dim, sp.act_dim) != (spec.state_dim, spec.act_dim) {
        bail!(
            "the policy acts on {}-dim observations with {} actions, {} has {} and {}; choose --env {own}",
            spec.state_dim,
            spec.act_dim,
            task.name(),
            sp.obs_dim,
            sp.act_dim,
        );
    }
    if own != task.name() && !force_env {
        bail!(
            "the policy was made for {own}, not {}; pass --force-env to run it there anyway",
            task.name()
        );
    }
    Ok(task)
}

/// The task of a closed-loop command: `--env`, or the policy's own, checked against the policy.
pub fn task(model: &Model, a: &ClosedLoopArgs) -> Result<Task> {
    check_env(model, a.env, a.force_env)
}

/// The simulator's f64 observation into the policy's f32 buffer.
pub fn obs_to_f32(dst: &mut [f32], obs: &[f64]) {
    dst.iter_mut().zip(obs).for_each(|(o, &v)| *o = v as f32);
}

/// The policy's f32 action into the simulator's f64 buffer.
pub fn action_to_f64(dst: &mut [f64], action: &[f32]) {
    dst.iter_mut().zip(action).for_each(|(o, &v)| *o = v as f64);
}

/// Why a closed-loop episode ended.
#[derive(Serialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum End {
    /// The env terminated (the robot fell).
    Terminated,
    /// The env's time limit.
    Truncated,
    /// The policy's histogram target has no row for the next step.
    TargetExhausted,
    /// The policy's timestep embedding ends (`max_ep_len`).
    MaxEpLen,
    /// `cedm run` only: `--max-faults` faults in a row.
    Faults,
}

impl End {
    /// The name the text output and the JSON use.
    pub fn name(self) -> &'static str {
        match self {
            End::Terminated => "terminated",
            End::Truncated => "truncated",
            End::TargetExhausted => "target_exhausted",
            End::MaxEpLen => "max_ep_len",
            End::Faults => "faults",
        }
    }
}

impl std::fmt::Display for End {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.name())
    }
}

/// One closed-loop episode, as `rollout`, `eval` and `run` report it (docs/json.md).
#[derive(Serialize, Debug, Clone)]
pub struct Episode {
    /// The reset seed.
    pub seed: u64,
    /// Environment steps taken.
    pub steps: usize,
    /// The sum of the env's rewards.
    #[serde(rename = "return")]
    pub ret: f64,
    /// The return D4RL-normalised (NaN for an env without reference scores).
    pub normalized: f64,
    pub end: End,
}

impl Episode {
    pub fn new(task: Task, seed: u64, steps: usize, ret: f64, end: End) -> Episode {
        Episode {
            seed,
            steps,
            ret,
            normalized: score::normalized_score(task.name(), ret).unwrap_or(f64::NAN),
            end,
        }
    }
}

/// One closed-loop episode of `policy` (already conditioned and reset) in `env`, from reset seed
/// `seed`, until the env terminates or truncates, or the policy's target or timestep embedding
/// runs out. `after_step` sees each new observation and the policy step's time in microseconds.
pub fn closed_loop<M: SequenceModel>(
    policy: &mut Policy<'_, M>,
    env: &mut Locomotion,
    seed: u64,
    mut after_step: impl FnMut(&[f32], f32),
) -> Result<Episode> {
    let sp = env.spec();
    let mut obs32 = vec![0.0f32; sp.obs_dim];
    let mut act64 = vec![0.0f64; sp.act_dim];
    let obs = env.reset(seed);
    obs_to_f32(&mut obs32, obs);
    let (mut ret, mut last_reward, mut steps) = (0.0f64, 0.0f64, 0usize);
    let end = loop {
        let t0 = std::time::Instant::now();
        let action = match policy.step(&obs32, last_reward) {
            Ok(a) => a,
            Err(StepError::TargetExhausted { .. }) => break End::TargetExhausted,
            Err(StepError::EpisodeOver { .. }) => break End::MaxEpLen,
            Err(err) => {
                return Err(err)
                    .with_context(|| format!("policy step {steps} of episode seed {seed}"));
            }
        };
        let step_us = t0.elapsed().as_secs_f32() * 1e6;
        action_to_f64(&mut act64, action);
        let s = env
            .step(&act64)
            .with_context(|| format!("env step {steps} of episode seed {seed}"))?;
        ret += s.reward;
        last_reward = s.reward;
        steps += 1;
        obs_to_f32(&mut obs32, s.obs);
        let (terminated, truncated) = (s.terminated, s.truncated);
        after_step(&obs32, step_us);
        if terminated {
            break End::Terminated;
        }
        if truncated {
            break End::Truncated;
        }
    };
    Ok(Episode::new(env.task(), seed, steps, ret, end))
}
