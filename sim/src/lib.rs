//! cedm-sim: the D4RL locomotion tasks (HalfCheetah, Hopper, Walker2d) on MuJoCo 3.17 through
//! mujoco-rs (or, with the `mujoco22` feature, on MuJoCo 2.2.2 loaded at run time: [`Mujoco`]), behaving as Gymnasium v4 defines them (which is D4RL's gym v2 with the same
//! defaults): observation layout, reward, strict health checks, the healthy bonus on the
//! terminating step, truncation at 1000 steps, v4 reset noise. The sources are Gymnasium's
//! `gymnasium/envs/mujoco/{half_cheetah,hopper,walker2d}_v4.py` and their `assets/*.xml`; the
//! facts are restated in the docs of [`Task`].
//!
//! The project's own MJCF files (`sim/assets/`) are compiled into the binary.

// the unsafe calls (the MuJoCo version check, and the MuJoCo 2.2.2 backend's FFI) are allowed
// where they are; any other is an error
#![deny(unsafe_code)]

pub mod ars;
pub mod datagen;
mod env;
mod locomotion;
mod physics;
pub mod score;
pub mod versions;
pub mod warnings;

pub use env::{Env, EnvSpec, SimError, Step, StepInfo};
pub use locomotion::{Locomotion, Task};
pub use physics::Mujoco;

/// The MuJoCo version the bindings were generated for, as `mj_version()` reports it (3017000).
pub const MUJOCO_VERSION: i32 = mujoco_rs::mujoco_c::mjVERSION_HEADER as i32;

/// Check that the linked MuJoCo library is 3.17.0 (mujoco-rs would panic on another), and
/// capture its warnings from then on ([`warnings`]: none goes to `MUJOCO_LOG.TXT`).
#[allow(unsafe_code)]
pub fn check_mujoco() -> Result<(), SimError> {
    // SAFETY: mj_version only reads a constant of the loaded library.
    let found = unsafe { mujoco_rs::mujoco_c::mj_version() };
    if found != MUJOCO_VERSION {
        return Err(SimError::MujocoVersion { found });
    }
    warnings::capture();
    Ok(())
}
