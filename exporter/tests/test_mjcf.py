"""cedm's own MJCF files compile to the same physics as Gymnasium's v4 models (MuJoCo 3.17), bit
for bit."""

from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest

ASSETS = Path(__file__).resolve().parents[2] / "sim" / "assets"
GYM = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
FIELDS = [
    "body_parentid",
    "body_pos",
    "body_quat",
    "body_mass",
    "body_inertia",
    "body_ipos",
    "body_iquat",
    "jnt_type",
    "jnt_pos",
    "jnt_axis",
    "jnt_range",
    "jnt_limited",
    "jnt_stiffness",
    "jnt_solref",
    "jnt_solimp",
    "qpos0",
    "qpos_spring",
    "dof_damping",
    "dof_armature",
    "dof_frictionloss",
    "geom_type",
    "geom_size",
    "geom_pos",
    "geom_quat",
    "geom_friction",
    "geom_condim",
    "geom_contype",
    "geom_conaffinity",
    "geom_solref",
    "geom_solimp",
    "geom_margin",
    "geom_gap",
    "actuator_gear",
    "actuator_ctrlrange",
    "actuator_ctrllimited",
    "actuator_forcelimited",
    "actuator_trntype",
    "actuator_trnid",
    # derived from the masses by mj_setConst
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "dof_M0",
    "actuator_acc0",
    "actuator_length0",
    "dof_length",
]
STATS = ["meanmass", "meaninertia", "meansize", "extent", "center"]
# Gymnasium's half_cheetah.xml has <compiler settotalmass="14">; cedm-sim compiles its own file at
# the default density and then scales the compiled model (sim/src/locomotion.rs, set_total_mass).
TOTAL_MASS = {"half_cheetah.xml": 14.0}


def compile_as_cedm_sim(name):
    """What Locomotion::new does: compile, then for HalfCheetah mj_setTotalmass, mj_setConst and
    the two statistics that mj_setConst leaves alone."""
    m = mujoco.MjModel.from_xml_path(str(ASSETS / name))
    if name in TOTAL_MASS:
        mujoco.mj_setTotalmass(m, TOTAL_MASS[name])
        mujoco.mj_setConst(m, mujoco.MjData(m))
        s = 0.0
        for x in m.body_mass[1:]:
            s += x
        m.stat.meanmass = s / (m.nbody - 1)
        s = 0.0
        for x in m.dof_M0:
            s += x
        m.stat.meaninertia = s / m.nv
    return m


@pytest.mark.parametrize(
    "ours,theirs",
    [("hopper.xml", "hopper.xml"), ("walker2d.xml", "walker2d.xml"), ("half_cheetah.xml", "half_cheetah.xml")],
)
def test_compiled_models_match_gymnasium(ours, theirs):
    assert mujoco.__version__ == "3.17.0"
    a = compile_as_cedm_sim(ours)
    b = mujoco.MjModel.from_xml_path(str(GYM / theirs))
    assert (a.nq, a.nv, a.nu, a.nbody, a.ngeom, a.njnt) == (b.nq, b.nv, b.nu, b.nbody, b.ngeom, b.njnt)
    assert a.opt.timestep == b.opt.timestep and a.opt.integrator == b.opt.integrator
    np.testing.assert_array_equal(a.opt.gravity, b.opt.gravity)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for f in STATS:
        np.testing.assert_array_equal(getattr(a.stat, f), getattr(b.stat, f), err_msg=f"stat.{f}")
    for i in range(a.njnt):
        assert mujoco.mj_id2name(a, mujoco.mjtObj.mjOBJ_JOINT, i) == mujoco.mj_id2name(b, mujoco.mjtObj.mjOBJ_JOINT, i)
