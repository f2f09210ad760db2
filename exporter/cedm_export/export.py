"""Policy export: a reference checkpoint plus its training dataset become one .safetensors policy
file (weights under the references' names, normalisation, bins, target rows, JSON config)."""

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from . import FORMAT_VERSION, archs
from .binning import dist_to_go_rows, edges_from_range, target_histogram
from .data import episodes, load_dataset
from .dt import BUFFER_SUFFIXES
from .envs import env_info
from .errors import CedmError
from .files import atomic, json_text
from .limits import A_MAX, BINS_MAX, K_MAX, S_MAX

DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}


def fail(msg):
    raise CedmError(msg)


def load_checkpoint(path):
    """A torch state_dict as the references save it (plain, or under 'state_dict'/'model_state'),
    or a `train` checkpoint.pt (under 'model')."""
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"cannot load checkpoint {path}: {e}. Expected a file written by torch.save(model.state_dict()).")
    if isinstance(obj, dict):
        for wrapper in ("state_dict", "model_state", "model"):
            if wrapper in obj and isinstance(obj[wrapper], dict):
                obj = obj[wrapper]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        fail(
            f"checkpoint {path} is not a state_dict (a dict of tensors), plain or under 'state_dict' / "
            "'model_state' / 'model' (a train checkpoint.pt)"
        )
    return {k: v for k, v in obj.items() if not k.endswith(BUFFER_SUFFIXES)}


def shape_of(sd, name, path):
    if name not in sd:
        fail(
            f"checkpoint {path} has no tensor '{name}'; is it a checkpoint in its reference's layout "
            "(kzl/decision-transformer, generalized_dt, Decision-ConvFormer or decision-mamba)?"
        )
    return tuple(sd[name].shape)


def family_shapes(family, sd, path):
    """Dims read from a few tensors' shapes, and the shape every tensor must then have: the
    state dict of the reference module built at those dims (on the meta device: no memory),
    buffers aside, so the expected names and shapes are the module's own."""
    h, s = shape_of(sd, "embed_state.weight", path)
    _, a = shape_of(sd, "embed_action.weight", path)
    _, c = shape_of(sd, "embed_return.weight", path)
    t_ep, _ = shape_of(sd, "embed_timestep.weight", path)
    first = {"dt": "ln_1.weight", "dc": "ln_1.weight", "dmamba": "norm_mamba.weight"}[family]
    n_layer = 0
    while f"transformer.h.{n_layer}.{first}" in sd:
        n_layer += 1
    if n_layer == 0:
        fail(
            f"checkpoint {path} has no transformer.h.0.{first}: "
            f"not a {family.upper()} checkpoint in the reference layout"
        )
    dims = dict(hidden_size=h, state_dim=s, act_dim=a, cond_dim=c, max_ep_len=t_ep, n_layer=n_layer)
    module = archs.get(family).module()  # the family's baseline kind names its reference module
    # sizes that no weight's shape depends on (the heads, the activation, K: only DT's mask buffer)
    k, heads, act = K_MAX, 1, "relu"
    with torch.device("meta"):
        if family == "dt":
            _, inner = shape_of(sd, "transformer.h.0.mlp.c_fc.weight", path)
            dims["n_inner"] = inner
            ref = module(s, a, h, n_layer, heads, inner, act, k, t_ep, c)
        elif family == "dc":
            _, _, w = shape_of(sd, "transformer.h.0.conv.rtg_conv1d.weight", path)
            if "transformer.h.0.conv.act_conv1d.weight" not in sd:
                fail(
                    f"checkpoint {path} has no act_conv1d: "
                    "remove_act_embs checkpoints (2 tokens per step) are not supported"
                )
            dims.update(n_inner=4 * h, conv_window=w)
            ref = module(s, a, h, n_layer, w, k, t_ep, c)
        else:
            e, n = shape_of(sd, "transformer.h.0.mamba.A_log", path)
            _, _, d_conv = shape_of(sd, "transformer.h.0.mamba.conv1d.weight", path)
            rn, _ = shape_of(sd, "transformer.h.0.mamba.x_proj.weight", path)
            inner, _ = shape_of(sd, "transformer.h.0.mlp_channels.0.weight", path)
            dims.update(n_inner=inner, d_inner=e, d_state=n, d_conv=d_conv, dt_rank=rn - 2 * n)
            ref = module(s, a, h, n_layer, k, t_ep, c)
    buffers = {name for name, _ in ref.named_buffers()}
    want = {k: tuple(v.shape) for k, v in ref.state_dict().items() if k not in buffers}
    return dims, want


def checked_dims(family, sd, path):
    dims, want = family_shapes(family, sd, path)
    h = dims["hidden_size"]
    for k, shp in want.items():
        got = shape_of(sd, k, path)
        if got != shp:
            fail(f"checkpoint {path}: tensor '{k}' has shape {list(got)}, expected {list(shp)} for hidden size {h}")
    extra = sorted(set(sd) - set(want))
    if extra:
        fail(
            f"checkpoint {path} has tensors a {family.upper()} does not: {', '.join(extra[:5])}; "
            "HF transformers' DecisionTransformerModel uses other names (encoder.*, wpe) and is not this layout"
        )
    for k, v in sd.items():
        if not torch.isfinite(v.float()).all():
            fail(f"checkpoint {path}: tensor '{k}' holds NaN or Inf; re-train or pick an earlier checkpoint")
    return dims


def dataset_env(path):
    """The env a dataset's metadata names (cedm datagen and the importers write it), or None."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), "np") as f:
            meta = f.metadata() or {}
        return json.loads(meta.get("dataset", "{}")).get("env")
    except Exception:
        return None


def git_commit():
    try:
        here = Path(__file__).resolve().parent
        return (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
            ).stdout.strip()
            or "unknown"
        )
    except Exception:
        return "unknown"


def normalisation(d):
    """State mean/std as the references compute them: over every observation of every (complete)
    trajectory, float32 mean, float32 std + 1e-6."""
    eps = episodes(d)
    if not eps:
        fail("the dataset holds no complete episode (no terminal or timeout is set)")
    obs = np.concatenate([d["observations"][s:e] for s, e in eps], axis=0)
    return obs.mean(axis=0), obs.std(axis=0) + 1e-6, eps


def export(
    arch,
    checkpoint,
    dataset,
    env,
    out,
    *,
    target_return=None,
    return_scale=None,
    context_len=20,
    n_bins=30,
    feature_index=None,
    target="best",
    hist_mode="cdt",
    dtype="f32",
    n_head=1,
    activation="relu",
    overwrite=False,
    state_dict=None,
    training=None,
):
    """Write one policy file. `state_dict` replaces reading `checkpoint` (training exports its
    model directly); `training` (steps, seed, device, held-out episodes ...) joins the provenance.
    Every kind carries the target's histogram and bin edges, so every kind is measured alike; the
    held-out episodes' feature sequences (`cedm.heldout_features`) let `cedm eval --target
    heldout:I` condition on them without the dataset."""
    kind = archs.get(arch)
    if kind.histogram:
        archs.check_bins(n_bins)
    if target_return is not None and not math.isfinite(target_return):
        fail(f"--target-return {target_return} is not a finite number; give the return to condition on")
    if return_scale is not None and not (math.isfinite(return_scale) and return_scale > 0):
        fail(f"--return-scale {return_scale} must be a positive finite number (the references use 1000)")
    info = env_info(env)
    out = Path(out)
    if out.exists() and not overwrite:
        fail(f"{out} exists; pass --force to overwrite it or choose another --out")
    parent = out.parent if str(out.parent) else Path(".")
    if parent.exists() and not os.access(parent, os.W_OK):
        fail(f"cannot write into {parent}; choose an --out in a folder you can write")
    if state_dict is not None:
        sd = {k: v for k, v in state_dict.items() if not k.endswith(BUFFER_SUFFIXES)}
        checkpoint = checkpoint or "(trained in memory)"
    else:
        sd = load_checkpoint(checkpoint)
    family = kind.family
    dims = checked_dims(family, sd, checkpoint)
    if family != "dt":
        n_head, activation = 1, "gelu"  # DC and DMamba hard-code exact GELU and have no heads
    if dims["hidden_size"] % n_head:
        fail(f"hidden size {dims['hidden_size']} is not divisible by --n-head {n_head}")
    if (dims["state_dim"], dims["act_dim"]) != (info["state_dim"], info["act_dim"]):
        fail(
            f"checkpoint has state/action dims {dims['state_dim']}/{dims['act_dim']} but {env} has "
            f"{info['state_dim']}/{info['act_dim']}; check --env"
        )
    d = load_dataset(dataset)
    meta_env = dataset_env(dataset)
    if meta_env is not None and meta_env != env:
        fail(f"dataset {dataset} was made for {meta_env}, not --env {env}; pass --env {meta_env} or the right dataset")
    if d["observations"].shape[1] != dims["state_dim"] or d["actions"].shape[1] != dims["act_dim"]:
        fail(
            f"dataset {dataset} has observation/action dims {d['observations'].shape[1]}/{d['actions'].shape[1]}, "
            f"the checkpoint {dims['state_dim']}/{dims['act_dim']}"
        )
    mean, std, eps = normalisation(d)

    config = dict(
        arch=arch,
        state_dim=dims["state_dim"],
        act_dim=dims["act_dim"],
        hidden_size=dims["hidden_size"],
        n_layer=dims["n_layer"],
        n_head=n_head,
        n_inner=dims["n_inner"],
        context_len=context_len,
        max_ep_len=dims["max_ep_len"],
        activation=activation,
        env=env,
        **{k: dims[k] for k in ("conv_window", "d_inner", "d_state", "d_conv", "dt_rank") if k in dims},
        provenance=dict(
            dataset=str(dataset),
            checkpoint=str(checkpoint),
            exporter_commit=git_commit(),
            **({"training": training} if training else {}),
        ),
    )
    tensors = {k: v.detach().to(DTYPES[dtype]).contiguous() for k, v in sd.items()}
    tensors["cedm.state_mean"] = torch.from_numpy(mean.astype(np.float32))
    tensors["cedm.state_std"] = torch.from_numpy(std.astype(np.float32))

    fi = info["feature_index"] if feature_index is None else feature_index
    if not 0 <= fi < dims["state_dim"]:
        fail(f"--feature-index {fi} is outside the observation (0..{dims['state_dim'] - 1})")
    feats = [d["observations"][s:e, fi] for s, e in eps]
    r_min = min(min(f) for f in feats)  # builtin min over float32 scalars, as CDT
    r_max = max(max(f) for f in feats)
    edges = edges_from_range(r_min, r_max, n_bins)
    # summed in float64 as training sums them (train.prepare): a float32 sum made heldout:0's return
    # differ from the target_return `best` conditions a DT on by 2.5e-4, and the rollouts with it
    returns = np.array([float(d["rewards"][s:e].astype(np.float64).sum()) for s, e in eps])
    if target == "best":
        ti = int(np.argsort(returns)[-1])
    else:
        try:
            ti = int(target)
        except ValueError:
            fail(f"--target {target!r}: use 'best' or an episode index (0..{len(eps) - 1})")
        if not 0 <= ti < len(eps):
            fail(f"--target {ti}: the dataset has {len(eps)} episodes (0..{len(eps) - 1})")
    tensors["cedm.bin_edges"] = torch.from_numpy(edges)
    tensors["cedm.target_hist"] = torch.from_numpy(target_histogram(feats[ti], edges))
    config.update(feature_index=fi, n_bins=n_bins, target_episode=ti, target_len=int(len(feats[ti])))
    if training and training.get("heldout_best"):
        held = list(training["heldout_best"]) + list(training["heldout_median"])
        t_max = max(len(feats[i]) for i in held)
        hf = np.zeros((len(held), t_max), np.float32)
        for j, i in enumerate(held):
            hf[j, : len(feats[i])] = feats[i]
        tensors["cedm.heldout_features"] = torch.from_numpy(hf)
        config["heldout"] = [
            dict(
                episode=int(i),
                rank="best" if j < len(training["heldout_best"]) else "median",
                ret=float(returns[i]),
                len=int(len(feats[i])),
            )
            for j, i in enumerate(held)
        ]
    if not kind.histogram:
        if dims["cond_dim"] != 1:
            fail(
                f"embed_return takes {dims['cond_dim']} inputs: this is a histogram-conditioned checkpoint, "
                f"use --arch ce{arch}"
            )
        config.update(
            conditioning="return_to_go",
            target_return=float(target_return if target_return is not None else info["target_return"]),
            return_scale=float(return_scale if return_scale is not None else info["return_scale"]),
        )
    else:
        if dims["cond_dim"] != n_bins:
            fail(f"embed_return takes {dims['cond_dim']} inputs but --n-bins is {n_bins}")
        rows = dist_to_go_rows(feats[ti], edges, hist_mode)
        tensors["cedm.target_rows"] = torch.from_numpy(rows.astype(np.float32))
        config.update(conditioning="histogram", hist_mode=hist_mode, target_return=float(returns[ti]))
    check_config(config)
    meta = {"format_version": FORMAT_VERSION, "config": json_text(config, "policy config", sort_keys=True)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic(out) as tmp:  # written whole, then renamed: never a partial file
        save_file(tensors, str(tmp), metadata=meta)
    return config


def check_config(c):
    """What the runtime's loader refuses (models/src/format.rs), refused here first with the same words."""
    if c["n_head"] < 1 or c["hidden_size"] % c["n_head"]:
        fail(f"policy config field 'n_head': {c['n_head']} heads do not divide hidden_size {c['hidden_size']}")
    if c["n_layer"] < 1 or c["n_inner"] < 1:
        fail("policy config field 'n_layer': n_layer and n_inner must be positive")
    if not (1 <= c["state_dim"] <= S_MAX and 1 <= c["act_dim"] <= A_MAX and 1 <= c["context_len"] <= K_MAX):
        fail(
            f"policy config field 'state_dim': state {c['state_dim']} / action {c['act_dim']} / context "
            f"{c['context_len']} exceed this runtime's capacities ({S_MAX} / {A_MAX} / {K_MAX})"
        )
    if c.get("conv_window") is not None and c["conv_window"] < 2:
        fail(f"policy config field 'conv_window': {c['conv_window']} is below 2 (a window of 1 mixes no tokens)")
    if c.get("n_bins") is not None and not 2 <= c["n_bins"] <= BINS_MAX:
        fail(f"policy config field 'n_bins': {c['n_bins']} is outside 2..={BINS_MAX}")
