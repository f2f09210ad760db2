//! The few MuJoCo calls the tasks make, behind one trait, so that a task runs on either physics
//! library: MuJoCo 3.17 through mujoco-rs (the default, always built), or MuJoCo 2.2.2, the
//! version of the D4RL era, loaded at run time from Debian's `libmujoco2.2.2` (cargo feature
//! `mujoco22`; `make setup MUJOCO22=1` installs the package, `make build MUJOCO22=1` builds it).
//!
//! What a backend does: compile a task's MJCF (and scale it to the task's total mass), reset,
//! forward, step, `mj_rnePostConstraint`, read and write `qpos`, `qvel` and `ctrl`, and count
//! MuJoCo's warnings. Everything else (observations, rewards, health, reset noise) is the
//! task's, in `locomotion.rs`, and is the same on both.

#[cfg(feature = "mujoco22")]
pub(crate) mod mj22;
pub(crate) mod mj317;

use crate::env::SimError;
use crate::warnings::WarningCounts;

/// Which MuJoCo a task steps on (`--mujoco 3.17|2.2`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum Mujoco {
    /// MuJoCo 3.17.0, linked through mujoco-rs: the default, and the one Gymnasium parity is
    /// measured on.
    #[default]
    V317,
    /// MuJoCo 2.2.2 (`libmujoco.so.2.2.2`), opened at run time; needs the `mujoco22` feature.
    V22,
}

impl Mujoco {
    pub const ALL: [Mujoco; 2] = [Mujoco::V317, Mujoco::V22];

    /// `3.17` or `3.17.0`, `2.2` or `2.2.2`.
    pub fn from_name(name: &str) -> Result<Mujoco, SimError> {
        match name {
            "3.17" | "3.17.0" => Ok(Mujoco::V317),
            "2.2" | "2.2.2" => Ok(Mujoco::V22),
            _ => Err(SimError::UnknownMujoco {
                name: name.to_string(),
            }),
        }
    }

    /// The full version, as reported in every JSON output: `3.17.0` or `2.2.2`.
    pub fn version(self) -> &'static str {
        match self {
            Mujoco::V317 => "3.17.0",
            Mujoco::V22 => "2.2.2",
        }
    }

    /// Whether this build can step on it (2.2.2 needs the `mujoco22` feature).
    pub fn built(self) -> bool {
        match self {
            Mujoco::V317 => true,
            Mujoco::V22 => cfg!(feature = "mujoco22"),
        }
    }
}

impl std::fmt::Display for Mujoco {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.version())
    }
}

/// One episode's physics: a compiled model and its data, on one MuJoCo library. The model is
/// never changed after it is compiled.
pub(crate) trait Physics: Send + std::fmt::Debug {
    fn library(&self) -> Mujoco;
    /// `(nq, nv, nu)`.
    fn dims(&self) -> (usize, usize, usize);
    fn timestep(&self) -> f64;
    /// `mj_resetData`.
    fn reset(&mut self);
    /// `mj_forward`.
    fn forward(&mut self);
    /// `mj_step`.
    fn step(&mut self);
    /// `mj_rnePostConstraint`, which Gymnasium v4 calls after the frame skip.
    fn rne_post_constraint(&mut self);
    fn qpos(&self) -> &[f64];
    fn qvel(&self) -> &[f64];
    fn qpos_mut(&mut self) -> &mut [f64];
    fn qvel_mut(&mut self) -> &mut [f64];
    fn ctrl_mut(&mut self) -> &mut [f64];
    /// MuJoCo's warnings since the last reset, by kind (`WarningKind::ALL`'s order).
    fn warning_counts(&self) -> WarningCounts;
}

/// Compile `mjcf` on the chosen library, scaled to `total_mass` where given.
pub(crate) fn open(
    mujoco: Mujoco,
    mjcf: &str,
    total_mass: Option<f64>,
) -> Result<Box<dyn Physics>, SimError> {
    match mujoco {
        Mujoco::V317 => Ok(Box::new(mj317::Mj317::new(mj317::compile(
            mjcf, total_mass,
        )?))),
        #[cfg(feature = "mujoco22")]
        Mujoco::V22 => Ok(Box::new(mj22::Mj22::new(mjcf, total_mass)?)),
        #[cfg(not(feature = "mujoco22"))]
        Mujoco::V22 => Err(SimError::MujocoNotBuilt),
    }
}

/// The compiler's model statistics after a mass change, as `set_total_mass` in both backends
/// computes them: the mean mass of the bodies other than the world, and the mean diagonal of the
/// inertia matrix at `qpos0` (`dof_M0`), summed in index order and divided once.
pub(crate) fn mean_stats(body_mass: &[f64], dof_m0: &[f64]) -> (f64, f64) {
    let mean = |v: &[f64]| v.iter().fold(0.0, |s, x| s + x) / v.len() as f64;
    (mean(&body_mass[1..]), mean(dof_m0))
}
