"""Training: the paper's recipe (appendix tables 4-6, after Categorical DT) for all six kinds,
with checkpoints that resume exactly, a JSON-lines log, and the result exported straight to a
policy file.

Data follow the references' `get_batch`: a trajectory is drawn with probability proportional to
its length (kzl DT, DC and DMamba; `--sampling uniform` is CDT's choice), a start uniformly in
it, and the next K steps taken; shorter windows are left-padded with state 0 *before*
normalisation, action -10, conditioning 0, timestep 0 and mask 0. The loss is the action MSE
over the real (unpadded) steps. The target protocol is CDT's (`targets`): episodes ranked by
return, the 5 best and the 5 around the median held out of training, the best one the default
target.

Speed: on CPU the model trains with fastops' kernels swapped in (one-pass dropout drawn from a
counter-based generator, DT's block fused between its products, DC's mixer in one loop) and
AdamW's fused step; `--kernels
torch` trains the plain modules on PyTorch's own ops. `bench/train_step.py` measures both.

Resuming: a checkpoint holds the model, AdamW, the warm-up schedule, the step, the batch
sampler's numpy generator, torch's RNG and the dropout generator's state, so a resumed run ends with the same
weights as an uninterrupted one on the same machine and thread count.
"""

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from tqdm import tqdm

from . import archs, fastops
from .binning import edges_from_range
from .data import episodes, load_dataset, save_dataset
from .envs import env_info
from .errors import CedmError
from .files import atomic, json_text, write_text
from .limits import K_MAX

N_HELD = 5


class TrainError(CedmError):
    """A training input the run cannot use; the message names it and the fix."""


def recipe(arch):
    """The paper's defaults (tables 4-6): the same for every kind but the family's own sizes."""
    return dict(
        steps=100_000,
        batch_size=64,
        lr=1e-4,
        weight_decay=1e-4,
        warmup=10_000,
        clip=0.25,
        dropout=0.1,
        hidden=128,
        layers=3,
        heads=1,
        context_len=20,
        n_bins=30,
        activation="relu",
        conv_window=6,
        gamma=1.0,
        sampling="length",
    )


def targets(returns):
    """CDT's split (generalized_dt): indices of the 5 best episodes (best first) and the 5 around
    the median, by ascending argsort of the return. Both are removed from training."""
    order = np.argsort(returns, kind="stable")
    n = len(order)
    # the 5 around the median (n//2 - 2 .. n//2 + 2) stay clear of the 5 best (n - 5 ..) only
    # from 15 episodes on; below that the two sets share episodes and fewer than 10 are distinct
    need = 3 * N_HELD
    if n < need:
        raise TrainError(
            f"the dataset has {n} complete episodes; CDT's protocol holds out the {N_HELD} best and the "
            f"{N_HELD} around the median as distinct targets, which needs at least {need} (and some left to "
            "train on). Generate more with `cedm datagen --transitions N`"
        )
    best = [int(i) for i in order[::-1][:N_HELD]]
    mid = [int(i) for i in order[n // 2 - 2 : n // 2 + 3]]
    return best, mid


def one_hot_bins(x, edges):
    """np.histogram's bin of each value (values clipped to the range, the last bin closed)."""
    lo, hi = np.float32(edges[0]), np.float32(edges[-1])
    xc = np.clip(np.asarray(x, dtype=np.float32), lo, hi).astype(np.float64)
    b = np.searchsorted(edges, xc, side="right") - 1
    return np.clip(b, 0, len(edges) - 2)


def cdt_rows_fast(x, edges, mode):
    """binning.dist_to_go_rows without the Python loop (equal up to rounding): row t holds the
    counts of x[t:], row 0 normalised in 'cdt' mode (the reference's aliasing), every row in
    'normalized' mode."""
    n_bins = len(edges) - 1
    oh = np.zeros((len(x), n_bins))
    oh[np.arange(len(x)), one_hot_bins(x, edges)] = 1.0
    counts = np.cumsum(oh[::-1], axis=0)[::-1]
    if mode == "normalized":
        return counts / counts.sum(axis=1, keepdims=True)
    counts[0] /= counts[0].sum()
    return counts


class Batches:
    """The dataset laid out flat for get_batch, normalised once."""

    def __init__(self, d, eps, train_idx, arch, cfg, scale, feature_index, edges):
        self.K = cfg["context_len"]
        self.hist = archs.get(arch).histogram
        obs = d["observations"].astype(np.float32)
        all_obs = np.concatenate([obs[s:e] for s, e in eps], axis=0)
        self.mean = all_obs.mean(axis=0)
        self.std = all_obs.std(axis=0) + 1e-6
        self.pad_state = ((0.0 - self.mean) / self.std).astype(np.float32)
        sel = [eps[i] for i in train_idx]
        self.starts = np.cumsum([0] + [e - s for s, e in sel[:-1]]).astype(np.int64)
        self.lens = np.array([e - s for s, e in sel], dtype=np.int64)
        self.states = np.concatenate([(obs[s:e] - self.mean) / self.std for s, e in sel]).astype(np.float32)
        self.actions = np.concatenate([d["actions"][s:e] for s, e in sel]).astype(np.float32)
        self.timesteps = np.concatenate([np.minimum(np.arange(e - s), 999) for s, e in sel]).astype(np.int64)
        if self.hist:
            self.cond = np.concatenate(
                [cdt_rows_fast(obs[s:e, feature_index], edges, cfg["hist_mode"]) for s, e in sel]
            ).astype(np.float32)
        else:
            rtg = []
            for s, e in sel:
                r = d["rewards"][s:e].astype(np.float64)
                rtg.append(np.cumsum(r[::-1])[::-1] / scale)  # gamma = 1
            self.cond = np.concatenate(rtg).astype(np.float32)[:, None]
        p = self.lens / self.lens.sum() if cfg["sampling"] == "length" else None
        self.p = p

    def sample(self, rng, b):
        K = self.K
        ep = rng.choice(len(self.lens), size=b, p=self.p)
        si = (rng.random(b) * self.lens[ep]).astype(np.int64)
        tlen = np.minimum(K, self.lens[ep] - si)
        j = np.arange(K)[None, :]
        valid = j >= (K - tlen)[:, None]
        t = si[:, None] + j - (K - tlen)[:, None]
        g = np.where(valid, self.starts[ep][:, None] + t, 0)
        states = np.where(valid[..., None], self.states[g], self.pad_state)
        actions = np.where(valid[..., None], self.actions[g], -10.0).astype(np.float32)
        cond = np.where(valid[..., None], self.cond[g], 0.0).astype(np.float32)
        ts = np.where(valid, self.timesteps[g], 0)
        return (
            torch.from_numpy(states),
            torch.from_numpy(actions),
            torch.from_numpy(cond),
            torch.from_numpy(ts),
            torch.from_numpy(valid.astype(np.int64)),
        )


def build(arch, cfg, state_dim, act_dim):
    """The kind's reference module at the recipe's sizes, DMamba with the fused scan."""
    model = archs.get(arch, TrainError).build(
        state_dim,
        act_dim,
        hidden=cfg["hidden"],
        layers=cfg["layers"],
        context_len=cfg["context_len"],
        n_bins=cfg["n_bins"],
        heads=cfg["heads"],
        activation=cfg["activation"],
        conv_window=cfg["conv_window"],
        dropout=cfg["dropout"],
    )
    for m in model.modules():
        if hasattr(m, "scan"):
            m.scan = "fused"  # fastscan's C loop on CPU (equal to the sequential scan), else a torch loop
    return model


def gradient_step(model, opt, batch, *, with_mask, bf16, clip):
    """One step of the recipe on a batch (states, actions, cond, timesteps, mask): the action MSE
    over the real steps under bf16 autocast (when `bf16`), the gradient norm clipped to `clip`,
    one optimizer step. Returns the loss (a tensor)."""
    states, actions, cond, ts, mask = batch
    with torch.autocast(device_type=states.device.type, dtype=torch.bfloat16, enabled=bf16):
        pred = model(states, actions, cond, ts, mask) if with_mask else model(states, actions, cond, ts)
    m = mask.bool()
    loss = F.mse_loss(pred.float()[m], actions[m])
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()
    return loss


def check_config(arch, cfg):
    kind = archs.get(arch, TrainError)
    for k in ("steps", "batch_size", "hidden", "layers", "heads", "context_len", "n_bins", "conv_window"):
        if int(cfg[k]) < 1:
            raise TrainError(f"--{k.replace('_', '-')} is {cfg[k]}; it must be at least 1")
    if cfg["context_len"] > K_MAX:
        raise TrainError(f"--context-len {cfg['context_len']} is above the runtime's limit of {K_MAX}")
    if cfg["hidden"] % cfg["heads"]:
        raise TrainError(f"--hidden {cfg['hidden']} is not divisible by --heads {cfg['heads']}")
    if kind.histogram:
        archs.check_bins(cfg["n_bins"], TrainError)
    if cfg["conv_window"] < 2:
        raise TrainError(f"--conv-window {cfg['conv_window']} must be at least 2")
    for flag, ok, want in [
        ("lr", 0 < cfg["lr"] < math.inf, "a positive, finite learning rate"),
        ("clip", 0 < cfg["clip"] < math.inf, "a positive, finite gradient-norm clip"),
        ("warmup", cfg["warmup"] >= 0, "a step count of 0 or more"),
        ("dropout", 0 <= cfg["dropout"] < 1, "a probability in [0, 1)"),
    ]:
        if not ok:
            raise TrainError(f"--{flag} {cfg[flag]}: give {want}")


def pick_device(device):
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device is visible to PyTorch; use --device cpu or auto")
    return device


def atomic_save(obj, path):
    with atomic(path) as tmp:
        torch.save(obj, tmp)


@dataclass
class Prepared:
    """What a run trains on: the dataset `d`, its episodes and their returns, CDT's held-out
    targets, the rewards' digest (a checkpoint resumes only on the same data) and the batches."""

    d: dict
    eps: list
    returns: np.ndarray
    best: list
    mid: list
    digest: str
    data: "Batches"
    s_dim: int
    a_dim: int
    feature_index: int


def prepare(arch, dataset, env, cfg, feature_index=None):
    """Read and check the dataset, hold CDT's targets out and lay out the batches (train and
    multirun share it)."""
    info = env_info(env)
    d = load_dataset(dataset)
    from .export import dataset_env

    meta_env = dataset_env(dataset)
    if meta_env is not None and meta_env != env:
        raise TrainError(f"dataset {dataset} was made for {meta_env}, not --env {env}; pass --env {meta_env}")
    s_dim, a_dim = d["observations"].shape[1], d["actions"].shape[1]
    # another dataset of the same size (a regenerated `make data`) must not resume a run
    digest = hashlib.sha256(np.ascontiguousarray(d["rewards"], np.float32).tobytes()).hexdigest()[:16]
    if (s_dim, a_dim) != (info["state_dim"], info["act_dim"]):
        raise TrainError(
            f"dataset {dataset} has observation/action dims {s_dim}/{a_dim}, but {env} has "
            f"{info['state_dim']}/{info['act_dim']}; check --env"
        )
    eps = episodes(d)
    returns = np.array([float(d["rewards"][s:e].astype(np.float64).sum()) for s, e in eps])
    best, mid = targets(returns)
    held = set(best + mid)
    train_idx = [i for i in range(len(eps)) if i not in held]
    fi = info["feature_index"] if feature_index is None else int(feature_index)
    if not 0 <= fi < s_dim:
        raise TrainError(f"--feature-index {fi} is outside the observation (0..{s_dim - 1})")
    feats = np.concatenate([d["observations"][s:e, fi] for s, e in eps])
    edges = edges_from_range(min(feats), max(feats), cfg["n_bins"])
    data = Batches(d, eps, train_idx, arch, cfg, info["return_scale"], fi, edges)
    return Prepared(d, eps, returns, best, mid, digest, data, s_dim, a_dim, fi)


def train(arch, dataset, env, run_dir, **kw):
    """Train one policy in `run_dir` (checkpoint.pt, log.jsonl, heldout.safetensors) and export it to
    `export_out` if given. Returns the summary dict also written to run_dir/summary.json. A run
    refused before it wrote anything (a bad dataset, a bad flag) leaves no empty `run_dir` behind."""
    made = not Path(run_dir).exists()
    try:
        return _train(arch, dataset, env, run_dir, **kw)
    except CedmError:
        if made and Path(run_dir).is_dir() and not any(Path(run_dir).iterdir()):
            Path(run_dir).rmdir()
        raise


def _train(
    arch,
    dataset,
    env,
    run_dir,
    *,
    seed=0,
    device="auto",
    threads=None,
    checkpoint_every=1000,
    log_every=100,
    resume=False,
    export_out=None,
    dtype="f16",
    force=False,
    hist_mode="cdt",
    feature_index=None,
    progress=True,
    amp="auto",
    kernels="fast",
    resume_or_start=False,
    **overrides,
):
    """`train`'s work. `resume_or_start`: with `resume`, start afresh when there is no checkpoint
    (the study's segments; the CLI's --resume refuses instead)."""
    cfg = recipe(arch)
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise TrainError(f"unknown training options: {', '.join(sorted(unknown))}")
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    cfg["hist_mode"] = hist_mode
    check_config(arch, cfg)
    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise TrainError(f"{ckpt_path} exists: pass --resume to continue that run, or choose another --out-dir")
    if resume and not ckpt_path.exists() and not resume_or_start:
        raise TrainError(
            f"--resume: {run_dir} holds no checkpoint.pt to continue; check --out-dir, or drop --resume to start a run"
        )
    if export_out is not None:
        export_out = Path(export_out)
        if export_out.exists() and not force:
            raise TrainError(f"{export_out} exists; pass --force to overwrite it or choose another --export")
        check_writable(export_out.parent)
    run_dir.mkdir(parents=True, exist_ok=True)
    check_writable(run_dir)
    device = pick_device(device)
    if threads:
        torch.set_num_threads(int(threads))
    use_bf16 = (amp == "bf16") or (amp == "auto" and device == "cpu")

    prep = prepare(arch, dataset, env, cfg, feature_index)
    d, eps, returns, best, mid, digest, data = (
        prep.d,
        prep.eps,
        prep.returns,
        prep.best,
        prep.mid,
        prep.digest,
        prep.data,
    )
    s_dim, a_dim, fi = prep.s_dim, prep.a_dim, prep.feature_index

    torch.manual_seed(seed)
    model = build(arch, cfg, s_dim, a_dim).to(device)
    # the fast CPU kernels (fastops: one-pass dropout from a counter-based generator, bf16 ReLU,
    # DC's mixer; AdamW's fused CPU step) compute the same functions of the same parameters
    drop_rng = fastops.DropoutRng(seed)
    fast = kernels == "fast" and device == "cpu" and bool(fastops.speed_up(model, drop_rng))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"], fused=fast or None)
    warm = max(cfg["warmup"], 1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min((s + 1) / warm, 1.0))
    rng = np.random.default_rng(seed)
    step, wall = 0, 0.0
    log_path = run_dir / "log.jsonl"
    if resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        same = {k: v for k, v in ck["cfg"].items() if k != "steps"} == {k: v for k, v in cfg.items() if k != "steps"}
        # the dataset by its rewards' digest (checkpoints before it had only the episode count)
        other_data = ck["dataset_episodes"] != len(eps) or ck.get("dataset_digest", digest) != digest
        if ck["arch"] != arch or not same or other_data or ck["seed"] != seed:
            raise TrainError(
                f"{ckpt_path} is from another run (arch, recipe or dataset differ); "
                "resume with the same arguments and dataset or choose another --out-dir"
            )
        if ck["step"] > cfg["steps"]:
            raise TrainError(
                f"{ckpt_path} is at step {ck['step']}, past --steps {cfg['steps']}: resuming cannot train backwards; "
                f"give --steps {ck['step']} or more, or export that checkpoint (`python -m cedm_export export "
                f"--checkpoint {ckpt_path} ...`)"
            )
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        step, wall = ck["step"], ck["wall"]
        # a checkpoint from before fastops (torch's dropout) resumes with masks no run drew before
        drop_rng.set_state(ck.get("drop_rng", {"seed": drop_rng.seed, "calls": 1 << 40 | step}))
        keep = (
            [ln for ln in log_path.read_text().splitlines() if json.loads(ln)["step"] <= step]
            if log_path.exists()
            else []
        )
        write_text(log_path, "".join(ln + "\n" for ln in keep))
    elif log_path.exists():
        log_path.unlink()

    write_heldout(run_dir / "heldout.safetensors", d, eps, best, mid, returns, env, dataset)

    saved_step = step if resume and ckpt_path.exists() else None  # the step the checkpoint on disk holds

    def save_ckpt():
        nonlocal saved_step
        atomic_save(
            dict(
                arch=arch,
                cfg=cfg,
                step=step,
                wall=wall,
                model=model.state_dict(),
                opt=opt.state_dict(),
                sched=sched.state_dict(),
                np_rng=rng.bit_generator.state,
                torch_rng=torch.get_rng_state(),
                drop_rng=drop_rng.state(),
                dataset_episodes=len(eps),
                dataset_digest=digest,
                seed=seed,
            ),
            ckpt_path,
        )
        saved_step = step

    # a progress bar on a terminal only (the log file is the record)
    bar = tqdm(
        total=cfg["steps"],
        initial=step,
        disable=not (progress and sys.stderr.isatty()),
        unit="step",
        dynamic_ncols=True,
    )
    model.train()
    family_has_mask = archs.get(arch).takes_mask()
    t_log, loss_acc, n_acc = time.perf_counter(), 0.0, 0
    with open(log_path, "a") as log:
        while step < cfg["steps"]:
            t0 = time.perf_counter()
            batch = [x.to(device) for x in data.sample(rng, cfg["batch_size"])]
            loss = gradient_step(model, opt, batch, with_mask=family_has_mask, bf16=use_bf16, clip=cfg["clip"])
            sched.step()
            step += 1
            wall += time.perf_counter() - t0
            lv = loss.item()
            loss_acc += lv
            n_acc += 1
            if not math.isfinite(lv):
                last = (
                    f"the last good checkpoint is {ckpt_path}, from step {saved_step}"
                    if saved_step is not None and ckpt_path.exists()
                    else "no checkpoint was written yet"
                )
                raise TrainError(f"the loss became {lv} at step {step}; lower --lr or check the dataset ({last})")
            if step % log_every == 0 or step == cfg["steps"]:
                now = time.perf_counter()
                rec = dict(
                    step=step, loss=loss_acc / n_acc, lr=sched.get_last_lr()[0], seconds_per_step=(now - t_log) / n_acc
                )
                log.write(json_text(rec, "training log line") + "\n")
                log.flush()
                bar.update(step - bar.n)
                bar.set_postfix(loss=f"{rec['loss']:.4f}", refresh=False)
                t_log, loss_acc, n_acc = now, 0.0, 0
            if step % checkpoint_every == 0 or step == cfg["steps"]:
                save_ckpt()
    bar.close()
    summary = write_summary(
        run_dir, arch, env, dataset, seed, step, device, use_bf16, "fast" if fast else "torch", wall, prep, cfg
    )
    if export_out is not None:
        export_trained(arch, model, cfg, dataset, env, export_out, dtype, summary, fi, hist_mode)
    return summary


def write_summary(run_dir, arch, env, dataset, seed, steps, device, bf16, kernels, wall, prep, cfg):
    """The run's summary.json (train and multirun write the same record); returns it."""
    summary = dict(
        arch=arch,
        env=env,
        dataset=str(dataset),
        seed=seed,
        steps=steps,
        device=device,
        threads=torch.get_num_threads(),
        bf16_autocast=bf16,
        kernels=kernels,
        wall_seconds=round(wall, 1),
        final_loss=last_loss(Path(run_dir) / "log.jsonl"),
        heldout_best=prep.best,
        heldout_median=prep.mid,
        target_episode=prep.best[0],
        target_return=float(prep.returns[prep.best[0]]),
        recipe=cfg,
    )
    write_text(Path(run_dir) / "summary.json", json_text(summary, "training summary", indent=1) + "\n")
    return summary


def export_trained(arch, model, cfg, dataset, env, out, dtype, summary, feature_index, hist_mode):
    from .export import export

    sd = {k: v.detach().float().cpu() for k, v in model.state_dict().items()}
    training = {
        k: summary[k]
        for k in (
            "steps",
            "seed",
            "device",
            "threads",
            "bf16_autocast",
            "wall_seconds",
            "final_loss",
            "heldout_best",
            "heldout_median",
        )
    }
    return export(
        arch,
        None,
        dataset,
        env,
        out,
        target_return=summary["target_return"],
        context_len=cfg["context_len"],
        n_bins=cfg["n_bins"],
        feature_index=feature_index,
        target="best",
        hist_mode=hist_mode,
        dtype=dtype,
        n_head=cfg["heads"],
        activation=cfg["activation"],
        overwrite=True,
        state_dict=sd,
        training=training,
    )


def last_loss(log_path):
    lines = log_path.read_text().splitlines() if log_path.exists() else []
    return json.loads(lines[-1])["loss"] if lines else None


def write_heldout(path, d, eps, best, mid, returns, env, dataset):
    """The 10 held-out episodes as a dataset file of their own (D4RL keys, best first, then the
    median ones), for `cedm eval --target FILE` and `cedm eace --dataset`."""
    idx = best + mid
    keys = [
        k
        for k in (
            "observations",
            "actions",
            "rewards",
            "terminals",
            "timeouts",
            "next_observations",
            "infos/qpos",
            "infos/qvel",
        )
        if k in d
    ]
    cat = {k: np.concatenate([d[k][eps[i][0] : eps[i][1]] for i in idx]) for k in keys}
    tout = cat["timeouts"].copy()
    ends = np.cumsum([eps[i][1] - eps[i][0] for i in idx]) - 1
    tout[ends] = np.where(cat["terminals"][ends] > 0, 0, 1)  # every episode ends on a flag
    extra = {k: cat[k] for k in keys if k not in ("observations", "actions", "rewards", "terminals", "timeouts")}
    meta = dict(
        env=env,
        level="heldout",
        source=str(dataset),
        episodes=[int(i) for i in idx],
        ranks=["best"] * len(best) + ["median"] * len(mid),
        returns=[float(returns[i]) for i in idx],
    )
    # the generator of the dataset the episodes come from (cedm datagen names it), so a replay's
    # drift can be told apart (generator 1 acted in float64; docs/datasets.md)
    with safe_open(str(dataset), "np") as f:
        source = json.loads((f.metadata() or {}).get("dataset", "{}"))
    if isinstance(source, dict) and "generator" in source:
        meta["generator"] = source["generator"]
    save_dataset(  # atomic: written whole, then renamed
        path,
        cat["observations"],
        cat["actions"],
        cat["rewards"],
        cat["terminals"],
        tout,
        extra,
        metadata={"dataset": json_text(meta, "held-out dataset metadata", sort_keys=True)},
    )


def check_writable(folder):
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not os.access(folder, os.W_OK):
        raise TrainError(f"cannot write into {folder}; choose a folder you can write")
