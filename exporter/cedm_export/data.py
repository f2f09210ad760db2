"""Dataset files (.safetensors with the D4RL keys) and episodes."""

import numpy as np
from safetensors.numpy import load_file, save_file

from .errors import CedmError
from .files import atomic

REQUIRED = {"observations": 2, "actions": 2, "rewards": 1, "terminals": 1, "timeouts": 1}
FINITE = ("observations", "actions", "rewards", "next_observations")  # the float columns a model reads


def first_non_finite(d, keys=FINITE):
    """(key, row, column or None, "NaN"/"Inf"/"-Inf") of the first NaN or Inf in `keys` (those
    present), in that key order, or None when every value is finite."""
    for k in keys:
        if k not in d:
            continue
        v = np.asarray(d[k])
        if not np.issubdtype(v.dtype, np.floating):
            continue
        bad = ~np.isfinite(v)
        if not bad.any():
            continue
        at = np.argwhere(bad)[0]
        x = v[tuple(at)]
        what = "NaN" if np.isnan(x) else ("Inf" if x > 0 else "-Inf")
        return k, int(at[0]), (int(at[1]) if len(at) > 1 else None), what
    return None


def check_finite(d, path, then="run again"):
    """Refuse a dataset with a NaN or Inf where a model reads it, naming the key and the row."""
    bad = first_non_finite(d)
    if bad is not None:
        k, row, col, what = bad
        where = f"row {row}" + (f" (column {col})" if col is not None else "")
        if "terminals" in d and "timeouts" in d:  # the episode it is in, counted as `episodes` does
            done = d["terminals"][:row].astype(bool) | d["timeouts"][:row].astype(bool)
            where += f", in episode {int(np.count_nonzero(done))}"
        raise CedmError(f"dataset {path}: '{k}' holds {what} at {where}; fix or drop that episode and {then}")


def load_dataset(path):
    try:
        d = load_file(str(path))
    except Exception as e:  # safetensors raises several types for a bad file
        raise CedmError(
            f"cannot read dataset {path}: {e}. Expected a .safetensors file with the D4RL keys "
            f"{', '.join(REQUIRED)} (make one with `cedm datagen` or `python -m cedm_export dataset`)."
        ) from e
    for k, nd in REQUIRED.items():
        if k not in d:
            raise CedmError(f"dataset {path} has no '{k}' tensor; it needs {', '.join(REQUIRED)}")
        if d[k].ndim != nd:
            raise CedmError(f"dataset {path}: '{k}' has {d[k].ndim} dims, expected {nd}")
    n = d["observations"].shape[0]
    for k in REQUIRED:
        if d[k].shape[0] != n:
            raise CedmError(f"dataset {path}: '{k}' has {d[k].shape[0]} rows but observations has {n}")
    check_finite(d, path)
    return d


def episodes(d):
    """(start, end) of each complete episode: it ends at a terminal or a timeout; a trailing
    partial episode is dropped, as the references' loaders do."""
    done = (d["terminals"].astype(bool)) | (d["timeouts"].astype(bool))
    out, start = [], 0
    for i in np.nonzero(done)[0]:
        out.append((start, int(i) + 1))
        start = int(i) + 1
    return out


def save_dataset(path, obs, act, rew, term, tout, extra=None, metadata=None):
    t = {
        "observations": np.ascontiguousarray(obs, dtype=np.float32),
        "actions": np.ascontiguousarray(act, dtype=np.float32),
        "rewards": np.ascontiguousarray(rew, dtype=np.float32),
        "terminals": np.ascontiguousarray(term, dtype=np.uint8),
        "timeouts": np.ascontiguousarray(tout, dtype=np.uint8),
    }
    for k, v in (extra or {}).items():
        t[k] = np.ascontiguousarray(v)
    with atomic(path) as tmp:
        save_file(t, str(tmp), metadata=metadata)


def synthetic_dataset(env, seed, n_episodes=6, ep_len=300):
    """A small random dataset with the env's dims, for golden files and tests. Observations have
    per-dimension offsets and scales so that normalisation matters."""
    from .envs import env_info

    info = env_info(env)
    rng = np.random.default_rng(seed)
    s, a = info["state_dim"], info["act_dim"]
    n = n_episodes * ep_len
    loc = rng.normal(0, 2, s)
    scale = rng.uniform(0.3, 3.0, s)
    obs = (rng.normal(0, 1, (n, s)) * scale + loc).astype(np.float32)
    act = np.tanh(rng.normal(0, 1, (n, a))).astype(np.float32)
    rew = rng.normal(1.0, 1.5, n).astype(np.float32)
    term = np.zeros(n, np.uint8)
    tout = np.zeros(n, np.uint8)
    tout[ep_len - 1 :: ep_len] = 1
    return dict(observations=obs, actions=act, rewards=rew, terminals=term, timeouts=tout)
