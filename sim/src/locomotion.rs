//! The three tasks as Gymnasium v4 writes them (`half_cheetah_v4.py`, `hopper_v4.py`,
//! `walker2d_v4.py`, default arguments), on the project's own MJCF.

use std::sync::Arc;

use mujoco_rs::prelude::MjModel;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use crate::env::{Env, EnvSpec, SimError, Step, StepInfo};
use crate::physics::mj317::{self, Mj317};
use crate::physics::{self, Mujoco, Physics};
use crate::warnings::{self, WARNING_KINDS, WarningCounts, WarningLog};

/// Which task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    /// timestep 0.01 Euler, frame skip 5; obs `qpos[1:] ++ qvel` (17); reward
    /// `x_velocity - 0.1 |a|^2`; never terminates; reset noise U(-0.1, 0.1) on qpos,
    /// 0.1 N(0, 1) on qvel.
    HalfCheetah,
    /// timestep 0.002 RK4, frame skip 4; obs `qpos[1:] ++ clip(qvel, ±10)` (11); reward
    /// `x_velocity + 1 - 1e-3 |a|^2`; healthy iff `0.7 < z`, `|angle| < 0.2` and every entry of
    /// `qpos[2:] ++ qvel` in (-100, 100), all strict; reset noise U(-0.005, 0.005).
    Hopper,
    /// as Hopper with 6 actuators (17 obs); healthy iff `0.8 < z < 2` and `-1 < angle < 1`.
    Walker2d,
}

impl Task {
    pub const ALL: [Task; 3] = [Task::HalfCheetah, Task::Hopper, Task::Walker2d];

    pub fn from_name(name: &str) -> Result<Task, SimError> {
        match name {
            "halfcheetah" | "half_cheetah" | "HalfCheetah-v4" => Ok(Task::HalfCheetah),
            "hopper" | "Hopper-v4" => Ok(Task::Hopper),
            "walker2d" | "walker" | "Walker2d-v4" => Ok(Task::Walker2d),
            _ => Err(SimError::UnknownEnv {
                name: name.to_string(),
            }),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Task::HalfCheetah => "halfcheetah",
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
        }
    }

    /// The task's MJCF, compiled into the binary (the same file on both MuJoCo libraries).
    pub fn mjcf(self) -> &'static str {
        match self {
            Task::HalfCheetah => include_str!("../assets/half_cheetah.xml"),
            Task::Hopper => include_str!("../assets/hopper.xml"),
            Task::Walker2d => include_str!("../assets/walker2d.xml"),
        }
    }

    /// The total mass the compiled model is scaled to, where Gymnasium's MJCF asks for one with
    /// the deprecated `<compiler settotalmass>`: HalfCheetah's 14 (its geoms have the default
    /// density 1000 before scaling). Hopper and Walker2d set their densities and keep them.
    pub(crate) fn total_mass(self) -> Option<f64> {
        match self {
            Task::HalfCheetah => Some(14.0),
            Task::Hopper | Task::Walker2d => None,
        }
    }

    fn frame_skip(self) -> usize {
        match self {
            Task::HalfCheetah => 5,
            Task::Hopper | Task::Walker2d => 4,
        }
    }

    fn ctrl_cost_weight(self) -> f64 {
        match self {
            Task::HalfCheetah => 0.1,
            Task::Hopper | Task::Walker2d => 1e-3,
        }
    }

    /// The healthy bonus: with `terminate_when_unhealthy` (the default) v4 pays it on every
    /// step, the terminating one included.
    fn healthy_reward(self) -> f64 {
        match self {
            Task::HalfCheetah => 0.0,
            Task::Hopper | Task::Walker2d => 1.0,
        }
    }

    fn clips_velocity(self) -> bool {
        !matches!(self, Task::HalfCheetah)
    }

    fn is_healthy(self, qpos: &[f64], qvel: &[f64]) -> bool {
        let (z, angle) = (qpos[1], qpos[2]);
        match self {
            Task::HalfCheetah => true,
            Task::Hopper => {
                let state_ok = qpos[2..]
                    .iter()
                    .chain(qvel)
                    .all(|&v| -100.0 < v && v < 100.0);
                state_ok && 0.7 < z && z < f64::INFINITY && -0.2 < angle && angle < 0.2
            }
            Task::Walker2d => 0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0,
        }
    }
}

/// One task on MuJoCo: this episode's physics (on either library, [`Mujoco`]), its observation
/// buffer, its step count and its MuJoCo warnings.
#[derive(Debug)]
pub struct Locomotion {
    task: Task,
    spec: EnvSpec,
    phys: Box<dyn Physics>,
    obs: Vec<f64>,
    steps: usize,
    done: bool,
    /// The warnings since the reset, and MuJoCo's counts when they were last read.
    log: WarningLog,
    counts: WarningCounts,
}

impl Locomotion {
    /// The task on MuJoCo 3.17 (the default library).
    pub fn new(task: Task) -> Result<Locomotion, SimError> {
        Locomotion::on(task, Mujoco::V317)
    }

    /// The task on the chosen MuJoCo: its MJCF compiled there (checking the library's version
    /// first), and scaled to the task's total mass where it has one; after this the model is
    /// never changed again. The same MJCF files load on 3.17 and 2.2.2.
    pub fn on(task: Task, mujoco: Mujoco) -> Result<Locomotion, SimError> {
        Ok(Locomotion::with_physics(
            task,
            physics::open(mujoco, task.mjcf(), task.total_mass())?,
        ))
    }

    /// The task's model compiled on MuJoCo 3.17, to share between episodes
    /// ([`Locomotion::with_model`]; ARS and the data generation run many in parallel).
    pub fn compile(task: Task) -> Result<Arc<MjModel>, SimError> {
        mj317::compile(task.mjcf(), task.total_mass())
    }

    /// A second episode on an already compiled 3.17 model (for parallel rollouts).
    pub fn with_model(task: Task, model: Arc<MjModel>) -> Locomotion {
        Locomotion::with_physics(task, Box::new(Mj317::new(model)))
    }

    fn with_physics(task: Task, phys: Box<dyn Physics>) -> Locomotion {
        let (nq, nv, nu) = phys.dims();
        let dt = phys.timestep() * task.frame_skip() as f64;
        let obs_dim = (nq - 1) + nv;
        let spec = EnvSpec {
            name: task.name(),
            obs_dim,
            act_dim: nu,
            nq,
            nv,
            dt,
            x_velocity_index: nq - 1,
            max_steps: 1000,
        };
        let mut env = Locomotion {
            task,
            spec,
            phys,
            obs: vec![0.0; obs_dim],
            steps: 0,
            done: false,
            log: WarningLog::default(),
            counts: [0; WARNING_KINDS],
        };
        env.phys.forward();
        env.write_obs();
        env
    }

    pub fn task(&self) -> Task {
        self.task
    }

    /// The MuJoCo this episode steps on.
    pub fn mujoco(&self) -> Mujoco {
        self.phys.library()
    }

    /// MuJoCo's warnings since the last reset (contact or constraint overflow, ...), summed
    /// over the kinds. An unstable simulation is also an error of the step that found it
    /// ([`SimError::Unstable`]).
    pub fn warnings(&self) -> u64 {
        self.log.total()
    }

    /// MuJoCo's warnings since the last reset: each kind's count and first step, and MuJoCo's
    /// text of them.
    pub fn warning_log(&self) -> &WarningLog {
        &self.log
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// One control period of physics alone, whatever the task's health says: `action` into
    /// `ctrl`, the frame skip of `mj_step`s and `mj_rnePostConstraint`, as [`Env::step`] does, but
    /// no reward, no termination and no step count. For open-loop comparisons that run past the
    /// point where an episode would end (the two MuJoCo versions against each other,
    /// [`crate::versions`]); a finite action of the task's length, or an error. Its warnings are
    /// logged, an unstable simulation's too, but it is no error here.
    pub fn advance(&mut self, action: &[f64]) -> Result<(), SimError> {
        check_action(action, self.spec.act_dim)?;
        let _unstable = self.period(action);
        self.write_obs();
        Ok(())
    }

    /// `ctrl`, the frame skip, `mj_rnePostConstraint`: one control period, the action checked.
    /// Its warnings are logged as step `self.steps`'s; returns the text of an unstable
    /// simulation's, where the period found one.
    fn period(&mut self, action: &[f64]) -> Option<(&'static str, String)> {
        self.phys.ctrl_mut().copy_from_slice(action); // MuJoCo clamps to ctrlrange
        for _ in 0..self.task.frame_skip() {
            self.phys.step();
        }
        self.phys.rne_post_constraint();
        let (before, after) = (self.counts, self.phys.warning_counts());
        self.counts = after;
        let said = self.log.messages.len();
        let raised = self.log.note(self.steps, &before, &after);
        let unstable = raised.into_iter().find(|k| k.unstable())?;
        let text = match self.log.messages[said..].join("; ") {
            t if t.is_empty() => "MuJoCo gave no text".to_string(),
            t => t,
        };
        Some((unstable.name(), text))
    }

    /// A new episode's warning log, after `mj_resetData` zeroed MuJoCo's counts. What the
    /// `mj_forward` after it raises is counted with the first step.
    fn clear_warnings(&mut self) {
        warnings::take_messages();
        self.log = WarningLog::default();
        self.counts = [0; WARNING_KINDS];
    }

    fn write_obs(&mut self) {
        let nq = self.spec.nq;
        let clip = self.task.clips_velocity();
        let (qpos, qvel) = (self.phys.qpos(), self.phys.qvel());
        self.obs[..nq - 1].copy_from_slice(&qpos[1..]);
        for (o, &v) in self.obs[nq - 1..].iter_mut().zip(qvel) {
            *o = if clip { v.clamp(-10.0, 10.0) } else { v };
        }
    }
}

/// A step's action: `act_dim` finite values.
fn check_action(action: &[f64], act_dim: usize) -> Result<(), SimError> {
    if action.len() != act_dim {
        return Err(SimError::ActionLength {
            expected: act_dim,
            found: action.len(),
        });
    }
    if let Some(index) = action.iter().position(|x| !x.is_finite()) {
        return Err(SimError::NonFinite {
            what: "action",
            index,
        });
    }
    Ok(())
}

impl Env for Locomotion {
    fn spec(&self) -> EnvSpec {
        self.spec
    }

    fn reset(&mut self, seed: u64) -> &[f64] {
        let mut rng = StdRng::seed_from_u64(seed);
        self.phys.reset();
        self.clear_warnings();
        let qpos0: Vec<f64> = self.phys.qpos().to_vec();
        let (scale, gaussian_qvel) = match self.task {
            Task::HalfCheetah => (0.1, true),
            Task::Hopper | Task::Walker2d => (5e-3, false),
        };
        for (q, q0) in self.phys.qpos_mut().iter_mut().zip(&qpos0) {
            *q = q0 + rng.random_range(-scale..scale);
        }
        for v in self.phys.qvel_mut().iter_mut() {
            *v = if gaussian_qvel {
                scale * rng.sample::<f64, _>(StandardNormal)
            } else {
                rng.random_range(-scale..scale)
            };
        }
        self.phys.forward();
        self.steps = 0;
        self.done = false;
        self.write_obs();
        &self.obs
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], SimError> {
        let EnvSpec { nq, nv, .. } = self.spec;
        if qpos.len() != nq {
            return Err(SimError::StateLength {
                what: "qpos",
                expected: nq,
                found: qpos.len(),
            });
        }
        if qvel.len() != nv {
            return Err(SimError::StateLength {
                what: "qvel",
                expected: nv,
                found: qvel.len(),
            });
        }
        for (what, v) in [("qpos", qpos), ("qvel", qvel)] {
            if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                return Err(SimError::NonFinite { what, index });
            }
        }
        self.phys.reset();
        self.clear_warnings();
        self.phys.qpos_mut().copy_from_slice(qpos);
        self.phys.qvel_mut().copy_from_slice(qvel);
        self.phys.forward();
        self.steps = 0;
        self.done = false;
        self.write_obs();
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, SimError> {
        let EnvSpec {
            act_dim,
            dt,
            max_steps,
            ..
        } = self.spec;
        check_action(action, act_dim)?;
        if self.done {
            return Err(SimError::EpisodeOver);
        }
        let x_before = self.phys.qpos()[0];
        if let Some((kind, message)) = self.period(action) {
            // MuJoCo has reset the state: nothing after this step is the episode's
            self.done = true;
            return Err(SimError::Unstable {
                step: self.steps,
                kind,
                message,
            });
        }
        let x_after = self.phys.qpos()[0];
        let x_velocity = (x_after - x_before) / dt;
        // the control cost sees the action as given, before MuJoCo's clamp
        let ctrl_cost = self.task.ctrl_cost_weight() * action.iter().map(|a| a * a).sum::<f64>();
        let reward = (x_velocity + self.task.healthy_reward()) - ctrl_cost;
        let terminated = !self.task.is_healthy(self.phys.qpos(), self.phys.qvel());
        self.steps += 1;
        let truncated = self.steps >= max_steps;
        self.done = terminated || truncated;
        self.write_obs();
        Ok(Step {
            obs: &self.obs,
            reward,
            terminated,
            truncated,
            info: StepInfo {
                x_velocity,
                x_position: x_after,
            },
        })
    }

    fn observation(&self) -> &[f64] {
        &self.obs
    }

    fn qpos(&self) -> &[f64] {
        self.phys.qpos()
    }

    fn qvel(&self) -> &[f64] {
        self.phys.qvel()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The env step that `rollout`, `eval` and `run` share: from a state of 1e300 MuJoCo finds
    /// a bad qvel and resets the state itself; the step is an error naming it (not a step from
    /// the reset pose), the episode is over after it, and a reset starts a clean log.
    #[test]
    fn an_unstable_step_is_an_error_and_ends_the_episode() {
        let mut env = Locomotion::new(Task::Hopper).expect("hopper");
        env.reset(0);
        for _ in 0..3 {
            env.step(&[0.0; 3]).expect("a sane step");
        }
        assert_eq!(env.warnings(), 0);
        let qpos = env.qpos().to_vec();
        env.set_state(&qpos, &[1e300; 6]).expect("finite");
        match env.step(&[0.0; 3]) {
            Err(SimError::Unstable {
                step: 0,
                kind: "bad_qvel",
                message,
            }) => assert!(message.contains("unstable"), "{message}"),
            other => panic!("not the unstable step: {other:?}"),
        }
        assert!(env.warnings() >= 1);
        let log = env.warning_log();
        assert_eq!(log.kinds[0].first_step, 0, "{log:?}");
        assert_eq!(env.step(&[0.0; 3]).err(), Some(SimError::EpisodeOver));
        env.reset(0);
        env.step(&[0.0; 3]).expect("a sane step after the reset");
        assert_eq!(env.warnings(), 0);
    }
}
