//! The three tasks as Gymnasium v4 writes them (`half_cheetah_v4.py`, `hopper_v4.py`,
//! `walker2d_v4.py`, default arguments), on the project's own MJCF.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use crate::env::{Env, EnvSpec, SimError, Step, StepInfo};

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

    fn mjcf(self) -> &'static str {
        match self {
            Task::HalfCheetah => include_str!("../assets/half_cheetah.xml"),
            Task::Hopper => include_str!("../assets/hopper.xml"),
            Task::Walker2d => include_str!("../assets/walker2d.xml"),
        }
    }

    /// The total mass the compiled model is scaled to, where Gymnasium's MJCF asks for one with
    /// the deprecated `<compiler settotalmass>`: HalfCheetah's 14 (its geoms have the default
    /// density 1000 before scaling). Hopper and Walker2d set their densities and keep them.
    fn total_mass(self) -> Option<f64> {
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

/// One task on MuJoCo: the compiled model (shared, immutable) and this episode's data.
#[derive(Debug)]
pub struct Locomotion {
    task: Task,
    spec: EnvSpec,
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    obs: Vec<f64>,
    steps: usize,
    done: bool,
}

impl Locomotion {
    /// Compile the task's MJCF (checking the MuJoCo version first), and scale it to the task's
    /// total mass where it has one; after this the model is never changed again.
    pub fn new(task: Task) -> Result<Locomotion, SimError> {
        crate::check_mujoco()?;
        let mut model = MjModel::from_xml_string(task.mjcf()).map_err(|e| SimError::Mjcf {
            message: format!("{e}"),
        })?;
        if let Some(total) = task.total_mass() {
            set_total_mass(&mut model, total);
        }
        Ok(Locomotion::with_model(task, Arc::new(model)))
    }

    /// A second episode on an already compiled model (for parallel rollouts).
    pub fn with_model(task: Task, model: Arc<MjModel>) -> Locomotion {
        let (nq, nv, nu) = (
            model.ffi().nq as usize,
            model.ffi().nv as usize,
            model.ffi().nu as usize,
        );
        let dt = model.opt().timestep * task.frame_skip() as f64;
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
        let data = MjData::new(model.clone());
        let mut env = Locomotion {
            task,
            spec,
            model,
            data,
            obs: vec![0.0; obs_dim],
            steps: 0,
            done: false,
        };
        env.data.forward();
        env.write_obs();
        env
    }

    pub fn task(&self) -> Task {
        self.task
    }

    /// The compiled model, to share with [`Locomotion::with_model`].
    pub fn model(&self) -> Arc<MjModel> {
        self.model.clone()
    }

    /// MuJoCo's warnings since the last reset (instability, contact or constraint overflow,
    /// bad qacc: MuJoCo then resets the state itself), summed over the warning kinds.
    pub fn warnings(&self) -> u64 {
        self.data
            .warning()
            .iter()
            .map(|w| w.number.max(0) as u64)
            .sum()
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    fn write_obs(&mut self) {
        let nq = self.spec.nq;
        let clip = self.task.clips_velocity();
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        self.obs[..nq - 1].copy_from_slice(&qpos[1..]);
        for (o, &v) in self.obs[nq - 1..].iter_mut().zip(qvel) {
            *o = if clip { v.clamp(-10.0, 10.0) } else { v };
        }
    }
}

/// What MuJoCo's compiler did for the deprecated `settotalmass` attribute, done the way its
/// deprecation message says: `mj_setTotalmass` scales every body's mass and inertia, then
/// `mj_setConst` recomputes the constants derived from them (subtree masses, `dof_M0`, the
/// inverse weights, `actuator_acc0`). In MuJoCo 3.17 `mj_setConst` leaves the model statistics
/// alone, so `meanmass` and `meaninertia` (the second scales the constraint solver's
/// convergence test) are set here as the compiler computes them: the mean mass of the bodies
/// other than the world, and the mean diagonal of the inertia matrix at `qpos0` (`dof_M0`).
/// Everything then equals Gymnasium's compiled model bit for bit (`tests/tests/sim.rs`,
/// `exporter/tests/test_mjcf.py`). No `unsafe` is needed: mujoco-rs wraps both calls.
fn set_total_mass(model: &mut MjModel, total: f64) {
    model.set_totalmass(total);
    // mj_setConst works in a scratch mjData, which borrows the model and is dropped here
    MjData::new(&mut *model).set_const();
    // summed in index order and divided once, as the compiler does
    let mean = |v: &[f64]| v.iter().fold(0.0, |s, x| s + x) / v.len() as f64;
    let meanmass = mean(&model.body_mass()[1..]);
    let meaninertia = mean(model.dof_m0());
    let stat = model.stat_mut();
    stat.meanmass = meanmass;
    stat.meaninertia = meaninertia;
}

impl Env for Locomotion {
    fn spec(&self) -> EnvSpec {
        self.spec
    }

    fn reset(&mut self, seed: u64) -> &[f64] {
        let mut rng = StdRng::seed_from_u64(seed);
        self.data.reset();
        let qpos0: Vec<f64> = self.data.qpos().to_vec();
        let (scale, gaussian_qvel) = match self.task {
            Task::HalfCheetah => (0.1, true),
            Task::Hopper | Task::Walker2d => (5e-3, false),
        };
        for (q, q0) in self.data.qpos_mut().iter_mut().zip(&qpos0) {
            *q = q0 + rng.random_range(-scale..scale);
        }
        for v in self.data.qvel_mut().iter_mut() {
            *v = if gaussian_qvel {
                scale * rng.sample::<f64, _>(StandardNormal)
            } else {
                rng.random_range(-scale..scale)
            };
        }
        self.data.forward();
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
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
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
        if self.done {
            return Err(SimError::EpisodeOver);
        }
        let x_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(action); // MuJoCo clamps to ctrlrange
        for _ in 0..self.task.frame_skip() {
            self.data.step();
        }
        self.data.rne_post_constraint();
        let x_after = self.data.qpos()[0];
        let x_velocity = (x_after - x_before) / dt;
        // the control cost sees the action as given, before MuJoCo's clamp
        let ctrl_cost = self.task.ctrl_cost_weight() * action.iter().map(|a| a * a).sum::<f64>();
        let reward = (x_velocity + self.task.healthy_reward()) - ctrl_cost;
        let terminated = !self.task.is_healthy(self.data.qpos(), self.data.qvel());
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
        self.data.qpos()
    }

    fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }
}
