//! MuJoCo 3.17 through mujoco-rs: the default backend.

use std::sync::Arc;

use mujoco_rs::prelude::*;

use super::{Mujoco, Physics};
use crate::env::SimError;
use crate::warnings::{WARNING_KINDS, WarningCounts};

/// Compile `mjcf` (checking the MuJoCo version first), and scale it to `total_mass` where given.
pub(crate) fn compile(mjcf: &str, total_mass: Option<f64>) -> Result<Arc<MjModel>, SimError> {
    crate::check_mujoco()?;
    let mut model = MjModel::from_xml_string(mjcf).map_err(|e| SimError::Mjcf {
        message: format!("{e}"),
    })?;
    if let Some(total) = total_mass {
        set_total_mass(&mut model, total);
    }
    Ok(Arc::new(model))
}

/// What MuJoCo's compiler did for the deprecated `settotalmass` attribute, done the way its
/// deprecation message says: `mj_setTotalmass` scales every body's mass and inertia, then
/// `mj_setConst` recomputes the constants derived from them (subtree masses, `dof_M0`, the
/// inverse weights, `actuator_acc0`). In MuJoCo 3.17 `mj_setConst` leaves the model statistics
/// alone, so `meanmass` and `meaninertia` (the second scales the constraint solver's
/// convergence test) are set here as the compiler computes them ([`super::mean_stats`]).
/// Everything then equals Gymnasium's compiled model bit for bit (`tests/tests/sim.rs`,
/// `exporter/tests/test_mjcf.py`). No `unsafe` is needed: mujoco-rs wraps both calls.
fn set_total_mass(model: &mut MjModel, total: f64) {
    model.set_totalmass(total);
    // mj_setConst works in a scratch mjData, which borrows the model and is dropped here
    MjData::new(&mut *model).set_const();
    let (meanmass, meaninertia) = super::mean_stats(model.body_mass(), model.dof_m0());
    let stat = model.stat_mut();
    stat.meanmass = meanmass;
    stat.meaninertia = meaninertia;
}

/// A compiled model (shared between episodes, immutable) and this episode's data.
#[derive(Debug)]
pub(crate) struct Mj317 {
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
}

impl Mj317 {
    pub(crate) fn new(model: Arc<MjModel>) -> Mj317 {
        let data = MjData::new(model.clone());
        Mj317 { model, data }
    }
}

impl Physics for Mj317 {
    fn library(&self) -> Mujoco {
        Mujoco::V317
    }

    fn dims(&self) -> (usize, usize, usize) {
        let m = self.model.ffi();
        (m.nq as usize, m.nv as usize, m.nu as usize)
    }

    fn timestep(&self) -> f64 {
        self.model.opt().timestep
    }

    fn reset(&mut self) {
        self.data.reset();
    }

    fn forward(&mut self) {
        self.data.forward();
    }

    fn step(&mut self) {
        self.data.step();
    }

    fn rne_post_constraint(&mut self) {
        self.data.rne_post_constraint();
    }

    fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    fn qpos_mut(&mut self) -> &mut [f64] {
        self.data.qpos_mut()
    }

    fn qvel_mut(&mut self) -> &mut [f64] {
        self.data.qvel_mut()
    }

    fn ctrl_mut(&mut self) -> &mut [f64] {
        self.data.ctrl_mut()
    }

    fn warning_counts(&self) -> WarningCounts {
        // mjtWarning's order, which WarningKind::ALL follows
        let mut counts = [0; WARNING_KINDS];
        for (c, w) in counts.iter_mut().zip(self.data.warning()) {
            *c = w.number.max(0) as u64;
        }
        counts
    }
}
