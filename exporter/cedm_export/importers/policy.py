"""What both importers share: the state normalisation (from a dataset, files, or the source
itself), the measure a dataset gives (bins, the target's histogram, for `cedm eval`), and
writing the policy file with its provenance."""

import json
import math
import os
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from .. import FORMAT_VERSION
from ..binning import edges_from_range, target_histogram
from ..data import load_dataset
from ..envs import env_info
from ..errors import CedmError
from ..export import check_config, dataset_env, git_commit, normalisation
from ..files import atomic, json_text

DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}


def fail(msg):
    raise CedmError(msg)


def check_out(out, overwrite):
    out = Path(out)
    if out.exists() and not overwrite:
        fail(f"{out} exists; pass --force to overwrite it or choose another --out")
    parent = out.parent if str(out.parent) else Path(".")
    if parent.exists() and not os.access(parent, os.W_OK):
        fail(f"cannot write into {parent}; choose an --out in a folder you can write")
    return out


def check_env_dims(env, state_dim, act_dim, source):
    """The env's dims against the source's; returns the env's facts."""
    info = env_info(env)
    if (state_dim, act_dim) != (info["state_dim"], info["act_dim"]):
        fail(
            f"{source} has state/action dims {state_dim}/{act_dim} but {env} has "
            f"{info['state_dim']}/{info['act_dim']}; check --env"
        )
    return info


def read_vector(path, what, n):
    """A vector of `n` floats from a .npy, .json (a list) or text file (whitespace or commas)."""
    p = Path(path)
    try:
        if p.suffix == ".npy":
            v = np.load(p, allow_pickle=False)
        elif p.suffix == ".json":
            v = np.array(json.loads(p.read_text()), np.float64)
        else:
            v = np.array(p.read_text().replace(",", " ").split(), np.float64)
    except (ValueError, OSError) as e:
        fail(f"cannot read {what} from {path}: {e}; give {n} numbers (.npy, a .json list, or text)")
    v = np.asarray(v, np.float64).reshape(-1)
    if v.size != n:
        fail(f"{what} {path} holds {v.size} numbers but the policy's state_dim is {n}")
    if not np.isfinite(v).all():
        fail(f"{what} {path} holds NaN or Inf at index {int(np.argmin(np.isfinite(v)))}")
    return v.astype(np.float32)


def load_env_dataset(dataset, env, state_dim, act_dim):
    d = load_dataset(dataset)
    meta_env = dataset_env(dataset)
    if meta_env is not None and meta_env != env:
        fail(f"dataset {dataset} was made for {meta_env}, not --env {env}; pass --env {meta_env} or the right dataset")
    if d["observations"].shape[1] != state_dim or d["actions"].shape[1] != act_dim:
        fail(
            f"dataset {dataset} has observation/action dims {d['observations'].shape[1]}/{d['actions'].shape[1]}, "
            f"the policy {state_dim}/{act_dim}; check --env and --dataset"
        )
    return d


def dataset_normalisation(d, dataset):
    """Mean and std + 1e-6 over the dataset's complete episodes, float32: what the HF blog's
    collator, kzl and CORL's loader compute."""
    mean, std, eps = normalisation(d)
    return mean, std, f"dataset {dataset}: mean and std + 1e-6 over its {len(eps)} complete episodes"


def check_std(std, what):
    bad = np.nonzero(~(std > 0))[0]
    if bad.size:
        fail(f"{what}: entry {int(bad[0])} of the state std is {std[bad[0]]}, not positive; the std must be > 0")


def measure(d, info, n_bins=30):
    """The bins of the env's x-velocity over the dataset and the best episode's histogram: what
    `cedm eval` measures a policy by (as `export` writes them)."""
    from ..data import episodes

    eps = episodes(d)
    fi = info["feature_index"]
    feats = [d["observations"][s:e, fi] for s, e in eps]
    edges = edges_from_range(min(min(f) for f in feats), max(max(f) for f in feats), n_bins)
    returns = np.array([float(d["rewards"][s:e].astype(np.float64).sum()) for s, e in eps])
    ti = int(np.argsort(returns)[-1])
    tensors = {
        "cedm.bin_edges": torch.from_numpy(edges),
        "cedm.target_hist": torch.from_numpy(target_histogram(feats[ti], edges)),
    }
    return tensors, dict(feature_index=fi, n_bins=n_bins, target_episode=ti, target_len=int(len(feats[ti])))


def write_policy(
    out,
    weights,
    mean,
    std,
    config,
    *,
    source,
    normalisation_note,
    checkpoint,
    dataset=None,
    d=None,
    info=None,
    dtype="f32",
    overwrite=False,
):
    """Write the policy file: `weights` (DT layout names -> tensors), the normalisation, the
    measure when a dataset `d` is given, and `config` with its provenance. Returns the config."""
    out = check_out(out, overwrite)
    for k, v in weights.items():
        if not torch.isfinite(v.float()).all():
            fail(f"{checkpoint}: tensor '{k}' holds NaN or Inf; re-train or pick an earlier checkpoint")
    check_std(std, normalisation_note)
    tensors = {k: v.detach().to(DTYPES[dtype]).contiguous() for k, v in weights.items()}
    tensors["cedm.state_mean"] = torch.from_numpy(np.asarray(mean, np.float32).copy())
    tensors["cedm.state_std"] = torch.from_numpy(np.asarray(std, np.float32).copy())
    if d is not None:
        t, extra = measure(d, info)
        tensors.update(t)
        config.update(extra)
    for k in ("target_return", "return_scale", "max_action"):
        if k in config and not math.isfinite(config[k]):
            fail(f"policy config field '{k}' is {config[k]}; give a finite number")
    if not config["return_scale"] > 0:
        fail(f"--return-scale {config['return_scale']} must be positive")
    config["provenance"] = dict(
        dataset=str(dataset or ""),
        checkpoint=str(checkpoint),
        exporter_commit=git_commit(),
        source=source,
        normalisation=normalisation_note,
    )
    check_config(config)
    meta = {"format_version": FORMAT_VERSION, "config": json_text(config, "policy config", sort_keys=True)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic(out) as tmp:  # written whole, then renamed: never a partial file
        save_file(tensors, str(tmp), metadata=meta)
    return config
