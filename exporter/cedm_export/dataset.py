"""Import real D4RL (.hdf5) and Minari datasets into the project's dataset format (.safetensors
with the D4RL keys observations, actions, rewards, terminals, timeouts; plus
next_observations and infos/qpos, infos/qvel when present)."""

import json
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file

from .data import check_finite
from .envs import ENVS, env_info
from .errors import CedmError
from .files import atomic, json_text


def fail(msg):
    raise CedmError(f"{msg}")


def _h5():
    try:
        import h5py
    except ImportError:
        fail("h5py is needed to read HDF5 files; run `make setup`")
    return h5py


def from_d4rl(path):
    h5py = _h5()
    try:
        f = h5py.File(str(path), "r")
    except OSError as e:
        fail(f"cannot open {path} as HDF5: {e}")
    with f:
        need = ["observations", "actions", "rewards", "terminals"]
        missing = [k for k in need if k not in f]
        if missing:
            fail(f"{path} is not a D4RL file: no {', '.join(missing)} (keys: {', '.join(sorted(f.keys()))})")
        out = {
            "observations": np.asarray(f["observations"], np.float32),
            "actions": np.asarray(f["actions"], np.float32),
            "rewards": np.asarray(f["rewards"], np.float32).reshape(-1),
            "terminals": np.asarray(f["terminals"]).reshape(-1).astype(np.uint8),
        }
        n = len(out["rewards"])
        # qlearning-style files lack timeouts: D4RL's own loaders then cut every 1000 steps
        if "timeouts" in f:
            out["timeouts"] = np.asarray(f["timeouts"]).reshape(-1).astype(np.uint8)
        else:
            t = np.zeros(n, np.uint8)
            t[999::1000] = 1
            out["timeouts"] = t & (1 - out["terminals"])
        if "next_observations" in f:
            out["next_observations"] = np.asarray(f["next_observations"], np.float32)
        for k in ("infos/qpos", "infos/qvel"):
            if k in f:
                out[k] = np.asarray(f[k], np.float64)
        meta = {"source": "d4rl", "file": str(path)}
        for k in ("env_name", "dataset_name"):
            if k in f.attrs:
                meta[k] = str(f.attrs[k])
    check_lengths(out, path)
    return out, meta


def from_minari(directory):
    h5py = _h5()
    d = Path(directory)
    main = next((p for p in (d / "data" / "main_data.hdf5", d / "main_data.hdf5") if p.exists()), None)
    if main is None:
        fail(f"{d} is not a Minari dataset folder: no data/main_data.hdf5")
    cols = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")}
    with h5py.File(str(main), "r") as f:
        names = sorted((k for k in f.keys() if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            fail(f"{main} holds no episode_* groups")
        for name in names:
            ep = f[name]
            obs = np.asarray(ep["observations"], np.float32)
            act = np.asarray(ep["actions"], np.float32)
            T = len(act)
            if obs.shape[0] != T + 1:
                fail(f"{main}:{name}: {obs.shape[0]} observations for {T} actions (Minari stores T + 1)")
            cols["observations"].append(obs[:-1])
            cols["next_observations"].append(obs[1:])
            cols["actions"].append(act)
            cols["rewards"].append(np.asarray(ep["rewards"], np.float32).reshape(-1))
            term = np.asarray(ep["terminations"]).reshape(-1).astype(np.uint8)
            trunc = np.asarray(ep["truncations"]).reshape(-1).astype(np.uint8)
            trunc[-1] = trunc[-1] | (1 - term[-1])  # an episode always ends at its last step
            cols["terminals"].append(term)
            cols["timeouts"].append(trunc & (1 - term))
    out = {k: np.concatenate(v) for k, v in cols.items()}
    meta = {"source": "minari", "folder": str(d), "episodes": len(names)}
    md = d / "metadata.json"
    if md.exists():
        try:
            m = json.loads(md.read_text())
            meta.update({k: str(m[k]) for k in ("dataset_id", "env_spec") if k in m})
            gym_id = gym_id_of(m.get("env_spec"))
            if gym_id:
                meta["env_id"] = gym_id
        except ValueError:
            pass
    check_lengths(out, main)
    return out, meta


# Gymnasium's names of the envs known here
GYM_NAMES = {"Hopper": "hopper", "HalfCheetah": "halfcheetah", "Walker2d": "walker2d"}


def gym_id_of(spec):
    """The Gymnasium id a Minari `env_spec` names ("Hopper-v4"): Minari writes the spec as a JSON
    string, an object or (older files) the id alone. None where it names none."""
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except ValueError:
            pass
    gym_id = spec.get("id") if isinstance(spec, dict) else spec
    return gym_id if isinstance(gym_id, str) and gym_id else None


def env_of_gym_id(gym_id):
    """This project's name of a Gymnasium id ("Hopper-v4" -> "hopper"), None for an env not here."""
    return GYM_NAMES.get(gym_id.split("/")[-1].split("-v")[0])


def env_from_metadata(meta, directory, env):
    """The env of a Minari dataset: the one its metadata names, refusing an --env that differs."""
    gym_id = meta.get("env_id")
    if gym_id is None:
        return env
    named = env_of_gym_id(gym_id)
    if named is None:
        fail(
            f"{directory}'s metadata names the env {gym_id}, which is none of the envs known here "
            f"({', '.join(sorted(ENVS))}); this dataset cannot be run by cedm"
        )
    if env is not None and env != named:
        fail(
            f"{directory}'s metadata names the env {gym_id} ({named}), but --env {env} was given: "
            f"drop --env (the metadata's env is taken), or import the dataset of {env}"
        )
    return named


def check_lengths(out, path):
    n = len(out["rewards"])
    for k, v in out.items():
        if len(v) != n:
            fail(f"{path}: '{k}' has {len(v)} rows, rewards has {n}")
    check_finite(out, path, then="import again")


def check_env(out, path, env):
    """Refuse labelling a dataset with an env whose observation/action dims it does not have."""
    s, a = (out[k].shape[1] if out[k].ndim == 2 else None for k in ("observations", "actions"))
    info = env_info(env)
    if (s, a) == (info["state_dim"], info["act_dim"]):
        return
    fits = [e for e, i in sorted(ENVS.items()) if (i["state_dim"], i["act_dim"]) == (s, a)]
    if len(fits) == 1:
        fix = f"pass --env {fits[0]}, whose dims match"
    elif fits:
        fix = f"pass {' or '.join(f'--env {e}' for e in fits)}, whose dims match (the file's dims cannot tell which)"
    else:
        known = ", ".join(f"{e} {i['state_dim']}/{i['act_dim']}" for e, i in sorted(ENVS.items()))
        fix = f"no env known here has those dims ({known}); import it without --env"
    fail(f"{path} has observation/action dims {s}/{a} but --env {env} has {info['state_dim']}/{info['act_dim']}; {fix}")


def import_dataset(out_path, d4rl=None, minari=None, env=None, overwrite=False):
    out_path = Path(out_path)
    if out_path.exists() and not overwrite:
        fail(f"{out_path} exists; pass --force to overwrite it or choose another --out")
    if (d4rl is None) == (minari is None):
        fail("give exactly one of --d4rl FILE.hdf5 or --minari DIR")
    arrays, meta = from_d4rl(d4rl) if d4rl else from_minari(minari)
    if minari:
        env = env_from_metadata(meta, minari, env)
    if env:
        check_env(arrays, d4rl or minari, env)
        meta["env"] = env
    with atomic(out_path) as tmp:
        save_file(
            {k: np.ascontiguousarray(v) for k, v in arrays.items()},
            str(tmp),
            metadata={"dataset": json_text(meta, sort_keys=True)},
        )
    return len(arrays["rewards"]), meta
