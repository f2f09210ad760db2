"""Reference trajectories from Gymnasium's v4 locomotion envs (MuJoCo 3.17), for step-by-step
parity tests of cedm-sim: the same start state, the same actions, what Gymnasium observes."""

from pathlib import Path

import numpy as np
from safetensors.numpy import save_file

from .errors import CedmError
from .files import atomic

GYM_IDS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}


def balancing(rng, t, a, env):
    """A PD controller towards the standing pose, plus noise: keeps Hopper and Walker2d up for
    1000 steps, so that the long case exercises contacts over a whole episode. For HalfCheetah
    it is a noisy gait-like signal."""
    if a == 6 and env.model.nq == 9 and env.model.opt.timestep == 0.01:  # HalfCheetah
        return 0.6 * np.sin(0.07 * t + np.arange(a)) + 0.3 * rng.uniform(-1, 1, a)
    q, v = env.data.qpos, env.data.qvel
    u = -0.5 * q[3:] - 0.1 * v[3:]
    u[0] -= q[2]
    if a == 6:
        u[3] -= q[2]
    return np.clip(u + 0.05 * rng.uniform(-1, 1, a), -1, 1)


# case: (steps, action generator); the recorded actions are replayed open loop. Every case runs
# a whole episode (1000 steps) unless the env terminates first: under random and saturating
# actions HalfCheetah's contacts make a 1-ulp difference in the model grow to order 1 within a
# few hundred steps, so these catch any model difference.
CASES = {
    "random": (1000, lambda rng, t, a, env: rng.uniform(-1, 1, a)),
    "saturating": (1000, lambda rng, t, a, env: rng.uniform(-3, 3, a)),
    "long": (1000, balancing),
}

# Gymnasium's compiled model: the mass-derived fields that the compiler and mj_setConst
# compute, and the statistics (meaninertia scales the constraint solver's convergence test).
MODEL_FIELDS = [
    "body_mass",
    "body_inertia",
    "body_ipos",
    "body_iquat",
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "dof_M0",
    "actuator_acc0",
    "actuator_length0",
]
MODEL_STATS = ["meanmass", "meaninertia", "meansize", "extent", "center"]


def model_constants(env_name):
    import gymnasium

    m = gymnasium.make(GYM_IDS[env_name]).unwrapped.model
    d = {f: np.array(getattr(m, f), np.float64) for f in MODEL_FIELDS}
    d.update({f"stat_{f}": np.atleast_1d(np.array(getattr(m.stat, f), np.float64)) for f in MODEL_STATS})
    return d


def record(env_name, case, seed):
    import gymnasium

    steps, gen = CASES[case]
    env = gymnasium.make(GYM_IDS[env_name]).unwrapped
    obs0, _ = env.reset(seed=seed)
    qpos0, qvel0 = env.data.qpos.copy(), env.data.qvel.copy()
    rng = np.random.default_rng(seed + 1000)
    A = env.action_space.shape[0]
    obs, acts, rews, terms, xv = [obs0], [], [], [], []
    qposs, qvels = [], []  # the state before each step, for re-synced comparisons
    for t in range(steps):
        qposs.append(env.data.qpos.copy())
        qvels.append(env.data.qvel.copy())
        a = gen(rng, t, A, env).astype(np.float64)
        o, r, term, trunc, info = env.step(a)
        obs.append(o)
        acts.append(a)
        rews.append(r)
        terms.append(term)
        xv.append(info["x_velocity"])
        if term:
            break
    return dict(
        qpos=qpos0,
        qvel=qvel0,
        actions=np.array(acts),
        observations=np.array(obs),
        rewards=np.array(rews, np.float64),
        terminated=np.array(terms, np.uint8),
        x_velocity=np.array(xv, np.float64),
        qpos_before=np.array(qposs),
        qvel_before=np.array(qvels),
    )


def make_simref(out_dir, seed=0, force=False):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    existing = sorted(out_dir.glob("sim_*.safetensors"))
    if existing and not force:
        raise CedmError(
            f"{existing[0]} exists (and {len(existing) - 1} more sim_* files); pass --force to overwrite "
            "them or choose another --out"
        )
    for env_name in GYM_IDS:
        with atomic(out_dir / f"sim_{env_name}_model.safetensors") as tmp:
            save_file(
                {k: np.ascontiguousarray(v) for k, v in model_constants(env_name).items()},
                str(tmp),
                metadata={"env": env_name, "gymnasium_id": GYM_IDS[env_name]},
            )
        for i, case in enumerate(CASES):
            d = record(env_name, case, seed + i)
            with atomic(out_dir / f"sim_{env_name}_{case}.safetensors") as tmp:
                save_file(
                    {k: np.ascontiguousarray(v) for k, v in d.items()},
                    str(tmp),
                    metadata={"env": env_name, "case": case, "gymnasium_id": GYM_IDS[env_name]},
                )
