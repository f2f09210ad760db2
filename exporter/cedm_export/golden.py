"""Golden files: a random-weight reference model of one kind, exported as a policy, and its
actions at every step of a recorded sequence, computed by the reference evaluation loop."""

import math
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file as save_np

from . import archs
from .data import episodes, save_dataset, synthetic_dataset
from .envs import env_info
from .errors import CedmError
from .export import export
from .files import atomic


def randomise(model, seed):
    """Weights large enough that every path matters (PyTorch's GPT-2 init makes near-zero actions)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            owner = name.split(".")[-2] if "." in name else ""
            if name.endswith("A_log"):
                p.copy_(torch.log(torch.rand(p.shape, generator=g) * 4 + 0.5))
            elif name.endswith("mamba.D"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
            elif name.endswith("dt_proj.bias"):
                p.copy_(
                    torch.log(torch.expm1(torch.rand(p.shape, generator=g) * 0.09 + 0.01))
                )  # softplus^-1 of U(.01,.1)
            elif p.dim() == 3:  # depthwise conv (C, 1, W)
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(p.shape[-1]))
            elif p.dim() == 1 and ("ln" in owner or owner in ("embed_ln", "norm_mamba")):
                p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.1 * torch.randn(p.shape, generator=g))
            elif p.dim() == 1:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
            else:
                conv1d_hf = ".attn." in name or ".mlp.c_" in name or name == "transformer.wte.weight"
                fan_in = p.shape[0] if conv1d_hf else p.shape[-1]
                if name == "embed_timestep.weight":
                    fan_in = 1
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(fan_in))


def build_model(arch, env, hidden, layers, heads, context_len, activation, n_bins):
    info = env_info(env)
    return archs.get(arch).build(
        info["state_dim"],
        info["act_dim"],
        hidden=hidden,
        layers=layers,
        context_len=context_len,
        n_bins=n_bins,
        heads=heads,
        activation=activation,
    )


def rollout(model, obs, act, rew, mean, std, cond_rows, target, scale, feed):
    """The reference eval loop (kzl evaluate_episode_rtg / CDT eval) over a recorded episode:
    states from the recording, RTG from its rewards, actions in the context recorded or own."""
    T, S = obs.shape
    A = act.shape[1]
    mean_t, std_t = torch.from_numpy(mean), torch.from_numpy(std)
    states = torch.from_numpy(obs[0]).reshape(1, S).to(dtype=torch.float32)
    actions = torch.zeros((0, A), dtype=torch.float32)
    if cond_rows is None:
        conds = torch.tensor(target / scale, dtype=torch.float32).reshape(1, 1)
    else:
        conds = torch.from_numpy(cond_rows[0:1].astype(np.float32))
    timesteps = torch.tensor(0, dtype=torch.long).reshape(1, 1)
    out = np.zeros((T, A), np.float32)
    for t in range(T):
        actions = torch.cat([actions, torch.zeros((1, A))], dim=0)
        a = model.get_action(
            (states.to(dtype=torch.float32) - mean_t) / std_t,
            actions,
            conds.reshape(-1, conds.shape[-1]) if cond_rows is not None else conds.reshape(-1, 1),
            timesteps,
        )
        out[t] = a.numpy()
        actions[-1] = torch.from_numpy(act[t]) if feed == "recorded" else a
        if t + 1 == T:
            break
        states = torch.cat([states, torch.from_numpy(obs[t + 1]).reshape(1, S)], dim=0)
        reward = float(rew[t])
        if cond_rows is None:
            pred = conds[0, -1] - (reward / scale)
            conds = torch.cat([conds, pred.reshape(1, 1)], dim=1)
        else:
            conds = torch.cat([conds, torch.from_numpy(cond_rows[t + 1 : t + 2].astype(np.float32))], dim=0)
        timesteps = torch.cat([timesteps, torch.ones((1, 1), dtype=torch.long) * (t + 1)], dim=1)
    return out


def conditioning_from_dataset(data, env, n_bins, hist_mode, target_episode):
    """What the golden reference feeds the model, computed here from the dataset and never read
    from the policy file the exporter wrote (so an exporter bug cannot hide in both): the
    references' normalisation (float32 mean and std + 1e-6 over every observation of every
    complete episode, ddof 0) and, for the histogram kinds, CDT's bin edges over the feature's
    range and the target episode's distribution-to-go rows, from an own histogram loop."""
    eps = episodes(data)
    obs = np.concatenate([data["observations"][s:e] for s, e in eps])
    mean, std = obs.mean(axis=0), obs.std(axis=0) + 1e-6
    if target_episode is None:
        return mean, std, None
    fi = env_info(env)["feature_index"]
    feats = [data["observations"][s:e, fi] for s, e in eps]
    lo32 = min(float(f.min()) for f in feats)
    hi32 = max(float(f.max()) for f in feats)
    a, b = float(np.float32(lo32)), float(np.float32(hi32))
    edges = a + np.arange(n_bins + 1, dtype=np.float64) * ((b - a) / n_bins)
    edges[-1] = b
    x = np.clip(feats[target_episode].astype(np.float32), np.float32(a), np.float32(b))
    onehot = np.stack([np.histogram(v, bins=edges)[0] for v in x]).astype(np.float64)  # (T, B)
    to_go = onehot[::-1].cumsum(axis=0)[::-1]  # counts from each step to the end
    if hist_mode == "normalized":
        rows = to_go / to_go.sum(axis=1, keepdims=True)
    else:  # CDT's loop leaves row 0 normalised and the later rows as raw counts (its aliasing)
        rows = to_go.copy()
        rows[0] /= rows[0].sum()
    return mean, std, rows


def agree(name, ours, theirs, tol):
    """The exporter's tensor against the one computed here; a disagreement is an exporter bug."""
    theirs = np.asarray(theirs, dtype=np.float64)
    ours = np.asarray(ours, dtype=np.float64)
    if ours.shape != theirs.shape or not np.allclose(ours, theirs, rtol=tol, atol=tol):
        worst = np.max(np.abs(ours - theirs)) if ours.shape == theirs.shape else float("nan")
        raise CedmError(
            f"golden: the exporter's {name} and the one computed from the dataset disagree "
            f"(shapes {theirs.shape} and {ours.shape}, max difference {worst:.3g}); the exporter is wrong"
        )


def make_golden(
    arch,
    env,
    out_dir,
    *,
    steps=240,
    seed=0,
    hidden=128,
    layers=3,
    heads=1,
    context_len=20,
    activation="relu",
    n_bins=30,
    hist_mode="cdt",
    dtypes=("f32", "f16", "bf16"),
    force=False,
):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    stem = f"{arch}_{env}" + (f"_{hist_mode}" if archs.get(arch).histogram and hist_mode != "cdt" else "")
    existing = sorted(out_dir.glob(f"{stem}.*"))
    if existing and not force:
        raise CedmError(
            f"{existing[0]} exists (and {len(existing) - 1} more of {stem}); pass --force to overwrite "
            "them or choose another --out"
        )
    data = synthetic_dataset(env, seed, ep_len=max(steps + 20, 300))
    ds_path = out_dir / f"{stem}.dataset.safetensors"
    save_dataset(ds_path, data["observations"], data["actions"], data["rewards"], data["terminals"], data["timeouts"])
    model = build_model(arch, env, hidden, layers, heads, context_len, activation, n_bins).eval()
    randomise(model, seed)
    ckpt = out_dir / f"{stem}.pt"
    with atomic(ckpt) as tmp:
        torch.save(model.state_dict(), tmp)
    configs = {}
    for dt in dtypes:
        configs[dt] = export(
            arch,
            ckpt,
            ds_path,
            env,
            out_dir / f"{stem}.{dt}.policy.safetensors",
            dtype=dt,
            n_head=heads,
            activation=activation,
            context_len=context_len,
            n_bins=n_bins,
            hist_mode=hist_mode,
            overwrite=True,
        )
    cfg = configs[dtypes[0]]
    # the recorded sequence: a dataset episode (the target itself for CEDT, whose rows bound its length)
    eps = episodes(data)
    s, _ = eps[cfg.get("target_episode", 1)]
    obs, act, rew = (data[k][s : s + steps] for k in ("observations", "actions", "rewards"))
    from safetensors.numpy import load_file

    pol = load_file(str(out_dir / f"{stem}.{dtypes[0]}.policy.safetensors"))
    hist = archs.get(arch).histogram
    mean, std, rows = conditioning_from_dataset(
        data, env, n_bins, hist_mode, cfg.get("target_episode") if hist else None
    )
    agree("state mean", mean, pol["cedm.state_mean"], 1e-6)
    agree("state std", std, pol["cedm.state_std"], 1e-6)
    if hist:
        agree("target rows", rows, pol["cedm.target_rows"], 1e-6)
    target, scale = cfg.get("target_return", 0.0), cfg.get("return_scale", 1.0)
    golden = dict(observations=obs, actions=act, rewards=rew)
    mean32, std32 = mean.astype(np.float32), std.astype(np.float32)
    for feed in ("recorded", "own"):
        golden[f"expected_{feed}"] = rollout(model, obs, act, rew, mean32, std32, rows, target, scale, feed)
    with atomic(out_dir / f"{stem}.golden.safetensors") as tmp:
        save_np(golden, str(tmp), metadata={"arch": arch, "env": env, "steps": str(steps), "seed": str(seed)})
    # a trajectory file for `cedm replay`
    with atomic(out_dir / f"{stem}.trajectory.safetensors") as tmp:
        save_np(dict(observations=obs, actions=act, rewards=rew), str(tmp))
    return stem
