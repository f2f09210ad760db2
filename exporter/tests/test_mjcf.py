"""cedm's own MJCF files compile to the same physics as Gymnasium's v4 models (MuJoCo 3.17)."""

from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest

ASSETS = Path(__file__).resolve().parents[2] / "sim" / "assets"
GYM = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
FIELDS = ["body_parentid", "body_pos", "body_quat", "body_mass", "body_inertia", "body_ipos", "body_iquat",
          "jnt_type", "jnt_pos", "jnt_axis", "jnt_range", "jnt_limited", "jnt_stiffness", "jnt_solref", "jnt_solimp",
          "qpos0", "qpos_spring", "dof_damping", "dof_armature", "dof_frictionloss", "geom_type", "geom_size",
          "geom_pos", "geom_quat", "geom_friction", "geom_condim", "geom_contype", "geom_conaffinity",
          "geom_solref", "geom_solimp", "geom_margin", "geom_gap", "actuator_gear", "actuator_ctrlrange",
          "actuator_ctrllimited", "actuator_forcelimited", "actuator_trntype", "actuator_trnid"]


@pytest.mark.parametrize("ours,theirs", [("hopper.xml", "hopper.xml"), ("walker2d.xml", "walker2d.xml"),
                                         ("half_cheetah.xml", "half_cheetah.xml")])
def test_compiled_models_match_gymnasium(ours, theirs):
    assert mujoco.__version__ == "3.17.0"
    a = mujoco.MjModel.from_xml_path(str(ASSETS / ours))
    b = mujoco.MjModel.from_xml_path(str(GYM / theirs))
    assert (a.nq, a.nv, a.nu, a.nbody, a.ngeom, a.njnt) == (b.nq, b.nv, b.nu, b.nbody, b.ngeom, b.njnt)
    assert a.opt.timestep == b.opt.timestep and a.opt.integrator == b.opt.integrator
    np.testing.assert_array_equal(a.opt.gravity, b.opt.gravity)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-9, err_msg=f)
    for i in range(a.njnt):
        assert mujoco.mj_id2name(a, mujoco.mjtObj.mjOBJ_JOINT, i) == mujoco.mj_id2name(b, mujoco.mjtObj.mjOBJ_JOINT, i)
