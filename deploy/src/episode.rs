//! The closed loop that `rollout`, `eval` and `run` share, written once: the conversions
//! between the simulator's f64 and the policy's f32, how an episode ends, and one closed-loop
//! episode, with a [`Hook`] around each step for what the commands do differently (pacing, a
//! budget, faults and the safe action are `run`'s hook, not a second loop).

use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use cedm_runtime::{Policy, SequenceModel, StepError};
use cedm_sim::{Env, Locomotion, Task, score};
use serde::Serialize;

use crate::interrupt;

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
    /// `cedm run` only: the model's action was not finite from inputs within bounds (a broken
    /// policy file), so its step is in the window and the episode cannot go on; `rollout` and
    /// `eval` end with the error instead.
    ModelFault,
    /// SIGINT or SIGTERM: the command reports the episodes it finished, not this one.
    Interrupted,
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
            End::ModelFault => "model_fault",
            End::Interrupted => "interrupted",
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

/// What a caller does around each step of [`closed_loop`]. `rollout` watches nothing (`()`),
/// `eval` records each step's feature and time, `run` paces the steps, holds each to a budget,
/// counts faults and chooses the safe action. Every method has the default of a loop that
/// only watches: no wait, every action in time, a refused step an error.
pub trait Hook {
    /// Before the policy's step number `step` of the episode sees `obs` (the env's latest
    /// observation): a paced loop waits for its deadline here, and a fault test may spoil `obs`.
    fn before_step(&mut self, _step: usize, _obs: &mut [f32]) {}

    /// Whether an action the policy gave `took` after its step began is still in time; one
    /// that is not is a fault, answered with the safe action.
    fn in_time(&mut self, _took: Duration) -> bool {
        true
    }

    /// The policy refused its step (a non-finite observation, a non-finite action, ...): `Ok`
    /// counts it as a fault, answered with the safe action; `Err` ends the episode with it.
    fn refused(&mut self, err: StepError) -> Result<()> {
        Err(err.into())
    }

    /// The action applied after a fault, written over `action` (which holds the last action
    /// applied, so leaving it is "hold").
    fn safe_action(&self, _action: &mut [f32]) {}

    /// The policy's part of the step is over (its action, or the safe action, chosen and
    /// recorded), `took` after the step began.
    fn stepped(&mut self, _took: Duration) {}

    /// After the env's step: its new observation, whether this step faulted (the policy's part)
    /// and whether MuJoCo warned. `Some(end)` ends the episode, unless the env ended it first.
    fn after_step(&mut self, _obs: &[f32], _fault: bool, _warned: bool) -> Option<End> {
        None
    }
}

/// A loop that watches nothing (`cedm rollout`).
impl Hook for () {}

/// One closed-loop episode of `policy` (already conditioned and reset) in `env`, from reset seed
/// `seed`, until the env terminates or truncates, the policy's target or timestep embedding
/// runs out, `hook` ends it, or a signal does ([`End::Interrupted`], after [`interrupt::watch`]). The one closed loop of `cedm`: `rollout`, `eval` and `run` differ
/// only in their [`Hook`].
///
/// A step the hook answers with the safe action leaves the policy's context as it was (a
/// refused step) or records the safe action in it (a late one), so the context always holds
/// the actions applied; a refused step's reward is given to the policy with the next one's.
pub fn closed_loop<M: SequenceModel>(
    policy: &mut Policy<'_, M>,
    env: &mut Locomotion,
    seed: u64,
    hook: &mut impl Hook,
) -> Result<Episode> {
    let sp = env.spec();
    let mut obs32 = vec![0.0f32; sp.obs_dim];
    let mut action = vec![0.0f32; sp.act_dim];
    let mut act64 = vec![0.0f64; sp.act_dim];
    obs_to_f32(&mut obs32, env.reset(seed));
    // `owed`: the rewards the policy has not been given yet (the last step's, and those of
    // refused steps before it)
    let (mut ret, mut owed, mut steps) = (0.0f64, 0.0f64, 0usize);
    let mut warnings = env.warnings();
    let end = loop {
        if interrupt::requested() {
            break End::Interrupted;
        }
        hook.before_step(steps, &mut obs32);
        let t0 = Instant::now();
        let fault = match policy.step(&obs32, owed) {
            Ok(out) => {
                owed = 0.0;
                if hook.in_time(t0.elapsed()) {
                    action.copy_from_slice(out);
                    false
                } else {
                    hook.safe_action(&mut action);
                    // the context records the action applied, not the late one
                    policy
                        .feed_action(&action)
                        .context("recording the safe action")?;
                    true
                }
            }
            Err(StepError::TargetExhausted { .. }) => break End::TargetExhausted,
            Err(StepError::EpisodeOver { .. }) => break End::MaxEpLen,
            // the step after a model fault a hook let pass (`run`): the episode is over
            Err(StepError::AfterModelFault) => break End::ModelFault,
            Err(err) => {
                hook.refused(err)
                    .with_context(|| format!("policy step {steps} of episode seed {seed}"))?;
                hook.safe_action(&mut action);
                true
            }
        };
        hook.stepped(t0.elapsed());
        action_to_f64(&mut act64, &action);
        let s = env
            .step(&act64)
            .with_context(|| format!("env step {steps} of episode seed {seed}"))?;
        ret += s.reward;
        owed += s.reward;
        steps += 1;
        obs_to_f32(&mut obs32, s.obs);
        let (terminated, truncated) = (s.terminated, s.truncated);
        let warned = env.warnings() > warnings;
        warnings = env.warnings();
        let hook_end = hook.after_step(&obs32, fault, warned);
        if terminated {
            break End::Terminated;
        }
        if truncated {
            break End::Truncated;
        }
        if let Some(end) = hook_end {
            break end;
        }
    };
    Ok(Episode::new(env.task(), seed, steps, ret, end))
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    use cedm_runtime::{Conditioning, Context, ReturnToGo, Spec};
    use cedm_sim::Mujoco;

    use super::*;

    /// A Hopper-sized model that acts zeros and records the return-to-go token it is given at
    /// each step.
    struct Recorder {
        seen: RefCell<Vec<f32>>,
    }

    impl SequenceModel for Recorder {
        type Scratch = ();
        fn spec(&self) -> cedm_runtime::Spec {
            Spec {
                state_dim: 11,
                act_dim: 3,
                context_len: 20,
                max_ep_len: 1000,
            }
        }
        fn state_mean(&self) -> &[f32] {
            &[0.0; 11]
        }
        fn state_std(&self) -> &[f32] {
            &[1.0; 11]
        }
        fn conditioning(&self) -> Conditioning<'_> {
            Conditioning::ReturnToGo {
                target: 3600.0,
                scale: 1000.0,
            }
        }
        fn predict(&self, ctx: &Context, _: &mut (), action: &mut [f32]) {
            let newest = ctx.current().expect("a step");
            self.seen.borrow_mut().push(newest.cond[0]);
            action.fill(0.0);
        }
    }

    /// Every reward of the closed loop reaches the return-to-go of the next step, exactly as the
    /// runtime's `ReturnToGo` takes it: the same episode stepped by hand (zeros from the same
    /// reset seed) gives the rewards. A loop that dropped them moved hopper-medium DT from 51.6
    /// to 50.3, inside the zoo cards' tolerance, and passed every other test.
    #[test]
    fn every_reward_reaches_the_next_return_to_go() {
        let m = Recorder {
            seen: RefCell::new(Vec::new()),
        };
        let mut policy = Policy::new(&m, ());
        let mut env = Locomotion::on(Task::Hopper, Mujoco::V317).expect("hopper");
        let ep = closed_loop(&mut policy, &mut env, 7, &mut ()).expect("an episode");
        env.reset(7);
        let mut rewards = Vec::new();
        loop {
            let s = env.step(&[0.0; 3]).expect("a step");
            rewards.push(s.reward);
            if s.terminated || s.truncated {
                break;
            }
        }
        assert_eq!(rewards.len(), ep.steps);
        assert!(ep.steps > 10, "{} steps", ep.steps);
        assert_eq!(ep.ret, rewards.iter().sum::<f64>());
        let mut rtg = ReturnToGo::new(3600.0, 1000.0);
        let want: Vec<f32> = (0..ep.steps)
            .map(|t| {
                if t > 0 {
                    rtg.after_reward(rewards[t - 1]);
                }
                rtg.value()
            })
            .collect();
        assert_eq!(*m.seen.borrow(), want);
    }
}
