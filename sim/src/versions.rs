//! The two MuJoCo libraries against each other: the same task, from the same state, through the
//! same actions, open loop, and the gap between their states after every control period
//! (`cedm mujoco-diff`, `docs/physics-versions.md`, `tests/tests/physics_versions.rs`).

use crate::env::{Env, SimError};
use crate::locomotion::{Locomotion, Task};
use crate::physics::Mujoco;

/// The fixed open-loop action sequences the comparison runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Actions {
    /// All zeros: the body falls and settles under gravity and contact alone.
    Zero,
    /// `1.2 sin(0.05 t + 0.7 i)` (clamped to ±1 by MuJoCo): smooth, saturating now and then; the
    /// sequence `cedm bench-sim` applies.
    Sine,
    /// Uniform in [-1, 1], from a fixed generator (seed 0): rough, contact-rich.
    Uniform,
}

impl Actions {
    pub const ALL: [Actions; 3] = [Actions::Zero, Actions::Sine, Actions::Uniform];

    pub fn name(self) -> &'static str {
        match self {
            Actions::Zero => "zero",
            Actions::Sine => "sine",
            Actions::Uniform => "uniform",
        }
    }

    /// The sequence's first `steps` actions of `act_dim` values, row after row.
    pub fn sequence(self, steps: usize, act_dim: usize) -> Vec<f64> {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut out = Vec::with_capacity(steps * act_dim);
        for t in 0..steps {
            for i in 0..act_dim {
                out.push(match self {
                    Actions::Zero => 0.0,
                    Actions::Sine => sine(t, i),
                    Actions::Uniform => rng.random_range(-1.0..=1.0),
                });
            }
        }
        out
    }
}

/// Actuator `i`'s action at step `t` of [`Actions::Sine`] (and of `cedm bench-sim`).
pub fn sine(t: usize, i: usize) -> f64 {
    1.2 * (0.05 * t as f64 + 0.7 * i as f64).sin()
}

/// The gap after one control period: the largest absolute difference over `qpos` and over `qvel`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Gap {
    pub qpos: f64,
    pub qvel: f64,
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// `task` on `a` and on `b`, both from the state `reset(seed)` gives on `a`, stepped open loop
/// through `actions` for `steps` control periods (past where an episode would end:
/// [`Locomotion::advance`]); the gap after each period.
pub fn divergence(
    task: Task,
    a: Mujoco,
    b: Mujoco,
    actions: Actions,
    seed: u64,
    steps: usize,
) -> Result<Vec<Gap>, SimError> {
    let (mut ea, mut eb) = (Locomotion::on(task, a)?, Locomotion::on(task, b)?);
    ea.reset(seed);
    let (qpos, qvel) = (ea.qpos().to_vec(), ea.qvel().to_vec());
    ea.set_state(&qpos, &qvel)?;
    eb.set_state(&qpos, &qvel)?;
    let act_dim = ea.spec().act_dim;
    let seq = actions.sequence(steps, act_dim);
    let mut gaps = Vec::with_capacity(steps);
    for action in seq.chunks_exact(act_dim) {
        ea.advance(action)?;
        eb.advance(action)?;
        gaps.push(Gap {
            qpos: max_abs_diff(ea.qpos(), eb.qpos()),
            qvel: max_abs_diff(ea.qvel(), eb.qvel()),
        });
    }
    Ok(gaps)
}
