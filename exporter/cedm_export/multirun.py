"""Many runs of one kind trained as one batched model: N seeds of the same recipe stacked with
`torch.func.stack_module_state` and stepped together by `torch.vmap` over
`torch.func.functional_call`, which on CUDA turns N tiny steps into one.

Each run is what `train.train` would make of its seed: weights from `build` after
`torch.manual_seed(seed)`, batches from its own `np.random.default_rng(seed)`, its own dropout
masks, its gradient norm clipped to `clip` alone, and AdamW with the recipe's LambdaLR warm-up.
AdamW is elementwise, so one AdamW over the stacked parameters steps every run as its own would.

Dropout: torch's dropout under vmap draws one set of masks for all runs (or refuses), so the
mask here is a pure function of (key, element index), fastops' counter-based hash written in
torch integer ops: element i of a call with 64-bit key k keeps its value iff
fmix32(fmix32(i ^ lo32(k)) + hi32(k)) >= round(p * 2^32), fmix32 being MurmurHash3's finaliser.
The keys come from each run's `fastops.DropoutRng`, one per dropout call in call order, so a run
draws the masks that fastops' C loop draws for it on CPU, and its checkpoint's generator state
resumes the same stream in `train --resume`.

Shapes: N runs, b batch, K steps, S state dim, A action dim, C conditioning dim. A multi-run
batch is the single-run batch with N in front: states (N, b, K, S), actions (N, b, K, A), cond
(N, b, K, C), timesteps and mask (N, b, K).
"""

import copy
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.func import functional_call, stack_module_state

from . import archs, fastops, train
from .files import json_text

M32 = 0xFFFFFFFF


def _mul32(h, c):
    """The low 32 bits of h * c for h in [0, 2^32), in int64 without overflow: c split in 16-bit
    halves keeps every product below 2^49."""
    lo, hi = c & 0xFFFF, c >> 16
    return (h * lo + (((h * hi) & 0xFFFF) << 16)) & M32


def _fmix32(h):
    """MurmurHash3's finaliser on int64 tensors holding uint32 values."""
    h = h ^ (h >> 16)
    h = _mul32(h, 0x85EBCA6B)
    h = h ^ (h >> 13)
    h = _mul32(h, 0xC2B2AE35)
    return h ^ (h >> 16)


def hash_bits(key, index):
    """fastops' `bits(key, i)`: 32 random bits (as int64) of element `index` under `key`, an int64
    in [0, 2^63) (a tensor, batched under vmap, or an int)."""
    return _fmix32((_fmix32((index ^ key) & M32) + (key >> 32)) & M32)


def keep_mask(shape, key, p, device):
    """The keep mask (bool, `shape`) of a dropout call with `key`: fastops.mask's."""
    index = torch.arange(math.prod(shape), dtype=torch.int64, device=device).view(shape)
    return hash_bits(key, index) >= fastops.threshold(p)


class RunKeys:
    """One run trained alone: each dropout call takes its run's next key."""

    def __init__(self, rng):
        self.rng = rng

    def take(self, device):
        return torch.tensor(self.rng.next_key(), dtype=torch.int64, device=device)


class StepKeys:
    """A forward pass under vmap: the keys of its dropout calls, loaded per step as a (calls,)
    tensor (batched over runs), taken in call order."""

    def __init__(self):
        self.keys, self.used = None, 0

    def load(self, keys):
        self.keys, self.used = keys, 0

    def take(self, device):
        key = self.keys[self.used]
        self.used += 1
        return key


class CountKeys:
    """A dry forward pass that counts the dropout calls of one step."""

    def __init__(self):
        self.used = 0

    def take(self, device):
        self.used += 1
        return torch.zeros((), dtype=torch.int64, device=device)


class HashDropout(nn.Module):
    """`nn.Dropout(p)` with fastops' mask, its key taken from `feed`; vmap-safe (no torch RNG).
    Kept values are scaled by 1 / (1 - p), as fastops and torch scale them."""

    def __init__(self, p, feed):
        super().__init__()
        self.p, self.feed = p, feed

    def forward(self, x):
        if not self.training or self.p == 0:
            return x
        keep = keep_mask(x.shape, self.feed.take(x.device), self.p, x.device)
        return torch.where(keep, x * (1.0 / (1.0 - self.p)), torch.zeros((), dtype=x.dtype, device=x.device))

    def extra_repr(self):
        return f"p={self.p}, counter-based hash"


def hash_dropout(model, feed):
    """Swap every dropout of `model` (nn.Dropout or fastops.FastDropout) for a HashDropout taking
    keys from `feed`, in place; the state dict does not change. Returns the model."""
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if type(child) in (nn.Dropout, fastops.FastDropout):
                setattr(parent, name, HashDropout(child.p, feed))
    return model


def plain_scan(model):
    """DMamba's selective scan as the torch loop ('training'): fastscan's C loop cannot run under
    vmap. The same function (fastscan is tested equal to it)."""
    for m in model.modules():
        if hasattr(m, "scan"):
            m.scan = "training"
    return model


def masked_mse(pred, actions, mask):
    """train.gradient_step's `F.mse_loss(pred[m], actions[m])` without the data-dependent shape of
    boolean indexing (vmap cannot batch it): the mean squared error over the real steps."""
    m = mask.to(torch.float32)[..., None]  # (b, K, 1)
    return (((pred.float() - actions) ** 2) * m).sum() / (m.sum() * actions.shape[-1])


def clip_per_run(grads, clip):
    """clip_grad_norm_ for each run alone: grads are (N, ...) tensors; run r's total norm is over
    its slices of all of them, and only its slices are scaled. Returns the (N,) norms."""
    n = grads[0].shape[0]
    norms = torch.stack([torch.linalg.vector_norm(g.reshape(n, -1), dim=1) for g in grads])  # (P, N)
    total = torch.linalg.vector_norm(norms, dim=0)  # (N,)
    coef = torch.clamp(clip / (total + 1e-6), max=1.0)
    for g in grads:
        g.mul_(coef.view(n, *(1,) * (g.dim() - 1)))
    return total


class MultiRun:
    """N runs of `arch` under one recipe `cfg` (train.recipe plus overrides), one seed each,
    stacked on `device`. `step(batch)` trains all of them one step on an (N, ...) batch."""

    def __init__(self, arch, cfg, state_dim, act_dim, seeds, device="cpu", bf16=False):
        self.arch, self.cfg, self.seeds = arch, cfg, [int(s) for s in seeds]
        self.device, self.bf16 = torch.device(device), bf16
        self.with_mask = archs.get(arch).takes_mask()
        self.models, self.torch_rng = [], []
        for s in self.seeds:
            torch.manual_seed(s)
            self.models.append(build_run(arch, cfg, state_dim, act_dim, self.device))
            self.torch_rng.append(torch.get_rng_state())  # what train.py's checkpoint holds: unused by CPU training
        self.drop_rngs = [fastops.DropoutRng(s) for s in self.seeds]
        self.names = [k for k, _ in self.models[0].named_parameters()]
        params, buffers = stack_module_state(self.models)
        self.params = {k: params[k] for k in self.names}  # leaves (N, ...), in parameters() order
        # buffers are the recipe's constants (the causal mask): run 0's serve every run
        self.buffers = {k: b[0] for k, b in buffers.items()}
        for k, b in buffers.items():
            if not torch.equal(b, b[:1].expand_as(b)):
                raise ValueError(f"buffer {k} differs between runs; multirun shares buffers")
        self.feed = StepKeys()
        self.skeleton = hash_dropout(plain_scan(copy.deepcopy(self.models[0])), self.feed).train()
        self.opt = torch.optim.AdamW(list(self.params.values()), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
        # the AdamW train.py makes on this device, for the checkpoint (train --resume keeps it)
        self.ckpt_fused = (self.device.type == "cpu" and fastops.available()) or None
        warm = max(cfg["warmup"], 1)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: min((s + 1) / warm, 1.0))
        self.calls = None  # dropout calls per forward pass, counted on the first step
        self.step_count = 0

    def _count_calls(self, batch):
        count = CountKeys()
        probe = hash_dropout(plain_scan(copy.deepcopy(self.models[0])), count).train()
        with torch.no_grad():
            probe(*self._args([x[0] for x in batch]))
        return count.used

    def _args(self, batch):
        states, actions, cond, ts, mask = batch
        return (states, actions, cond, ts, mask) if self.with_mask else (states, actions, cond, ts)

    def _loss(self, params, keys, states, actions, cond, ts, mask):
        """One run's loss (vmapped over runs)."""
        self.feed.load(keys)
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            pred = functional_call(self.skeleton, (params, self.buffers), self._args((states, actions, cond, ts, mask)))
        if self.feed.used != self.calls:
            raise RuntimeError(f"a forward pass made {self.feed.used} dropout calls where the first made {self.calls}")
        return masked_mse(pred, actions, mask)

    def step(self, batch):
        """One step of every run on `batch` (states, actions, cond, timesteps, mask), each (N, ...)
        and on the device. Returns the (N,) losses (detached)."""
        if self.calls is None:
            self.calls = self._count_calls(batch)
        keys = torch.tensor([[r.next_key() for _ in range(self.calls)] for r in self.drop_rngs], dtype=torch.int64).to(
            self.device
        )  # (N, calls)
        losses = torch.vmap(self._loss)(self.params, keys, *batch)  # (N,)
        self.opt.zero_grad(set_to_none=True)
        losses.sum().backward()  # run r's loss depends on run r's slices alone
        # parameters the loss does not reach (DT's predict_state) keep no gradient, as alone
        clip_per_run([p.grad for p in self.params.values() if p.grad is not None], self.cfg["clip"])
        self.opt.step()
        self.sched.step()
        self.step_count += 1
        return losses.detach()

    def model(self, r):
        """Run r as a plain model (its nn.Dropout and build's scan), holding the stacked weights."""
        m = self.models[r]
        with torch.no_grad():
            for k, p in m.named_parameters():
                p.copy_(self.params[k][r])
        return m

    def opt_state(self, r):
        """Run r's AdamW state dict, as its own AdamW over model(r).parameters() would hold it."""
        sd = self.opt.state_dict()
        state = {
            i: {"step": s["step"].clone(), "exp_avg": s["exp_avg"][r].clone(), "exp_avg_sq": s["exp_avg_sq"][r].clone()}
            for i, s in sd["state"].items()
        }
        groups = [{**g, "fused": self.ckpt_fused} for g in sd["param_groups"]]
        return {"state": state, "param_groups": groups}


def build_run(arch, cfg, state_dim, act_dim, device):
    """train.py's model of one run (call after torch.manual_seed(seed))."""
    return train.build(arch, cfg, state_dim, act_dim).to(device)


def stack_batches(data, rngs, batch_size, device):
    """One batch per run, each from its own generator (as train.py samples), stacked (N, ...)."""
    per_run = [data.sample(rng, batch_size) for rng in rngs]
    return [torch.stack(xs).to(device) for xs in zip(*per_run, strict=True)]


def train_alone(arch, cfg, state_dim, act_dim, seed, batches, device="cpu", bf16=False):
    """The reference: one run trained by train.gradient_step, its dropout HashDropout from its own
    DropoutRng, on `batches` (a list of single-run batches). Returns (model, losses)."""
    device = torch.device(device)
    torch.manual_seed(seed)
    model = hash_dropout(
        plain_scan(build_run(arch, cfg, state_dim, act_dim, device)), RunKeys(fastops.DropoutRng(seed))
    )
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    warm = max(cfg["warmup"], 1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min((s + 1) / warm, 1.0))
    losses = []
    for batch in batches:
        mask = archs.get(arch).takes_mask()
        loss = train.gradient_step(model, opt, batch, with_mask=mask, bf16=bf16, clip=cfg["clip"])
        sched.step()
        losses.append(loss.item())
    return model, losses


def train_many(
    arch,
    dataset,
    env,
    seeds,
    steps,
    out_dirs,
    device="auto",
    *,
    amp="auto",
    hist_mode="cdt",
    feature_index=None,
    log_every=100,
    checkpoint_every=1000,
    **overrides,
):
    """Train one run per seed of `arch` as one batched model, run i in out_dirs[i], each written as
    train.train writes it (checkpoint.pt, log.jsonl, heldout.safetensors, summary.json) so that
    `train --resume` and `export` take it over. Fresh runs only (a folder with a checkpoint is
    refused). Checkpoints are written every `checkpoint_every` steps and at the end; the wall time and
    seconds per step each run records are the batched step's. Returns the summaries."""
    seeds, out_dirs = [int(s) for s in seeds], [Path(p) for p in out_dirs]
    if len(seeds) != len(out_dirs) or not seeds:
        raise train.TrainError(f"{len(seeds)} seeds for {len(out_dirs)} run folders: give one folder per seed")
    cfg = train.recipe(arch)
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise train.TrainError(f"unknown training options: {', '.join(sorted(unknown))}")
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    cfg["steps"], cfg["hist_mode"] = int(steps), hist_mode
    train.check_config(arch, cfg)
    for p in out_dirs:
        if (p / "checkpoint.pt").exists():
            raise train.TrainError(f"{p / 'checkpoint.pt'} exists: continue it with `train --resume`")
    device = train.pick_device(device)
    bf16 = train.use_bf16(amp, device)
    prep = train.prepare(arch, dataset, env, cfg, feature_index)
    runs = MultiRun(arch, cfg, prep.s_dim, prep.a_dim, seeds, device, bf16)
    rngs = [np.random.default_rng(s) for s in seeds]
    for p in out_dirs:
        train.check_writable(p)
        train.write_heldout(
            p / "heldout.safetensors", prep.d, prep.eps, prep.best, prep.mid, prep.returns, env, dataset
        )

    def save_checkpoints():
        for r, (seed, p) in enumerate(zip(seeds, out_dirs, strict=True)):
            train.atomic_save(
                dict(
                    arch=arch,
                    cfg=cfg,
                    step=runs.step_count,
                    wall=wall,
                    model=runs.model(r).state_dict(),
                    opt=runs.opt_state(r),
                    sched=runs.sched.state_dict(),
                    np_rng=rngs[r].bit_generator.state,
                    torch_rng=runs.torch_rng[r],
                    drop_rng=runs.drop_rngs[r].state(),
                    dataset_episodes=len(prep.eps),
                    dataset_digest=prep.digest,
                    seed=seed,
                ),
                p / "checkpoint.pt",
            )

    logs = [open(p / "log.jsonl", "w") for p in out_dirs]
    wall, t_log = 0.0, time.perf_counter()
    acc, n_acc = torch.zeros(len(seeds), dtype=torch.float64), 0
    try:
        while runs.step_count < cfg["steps"]:
            t0 = time.perf_counter()
            losses = runs.step(stack_batches(prep.data, rngs, cfg["batch_size"], device)).cpu().double()
            wall += time.perf_counter() - t0
            step = runs.step_count
            bad = [s for s, v in zip(seeds, losses.tolist(), strict=True) if not math.isfinite(v)]
            if bad:
                raise train.TrainError(f"the loss became non-finite at step {step} for seeds {bad}; lower --lr")
            acc += losses
            n_acc += 1
            if step % log_every == 0 or step == cfg["steps"]:
                now = time.perf_counter()
                for log, v in zip(logs, (acc / n_acc).tolist(), strict=True):
                    rec = dict(
                        step=step, loss=v, lr=runs.sched.get_last_lr()[0], seconds_per_step=(now - t_log) / n_acc
                    )
                    log.write(json_text(rec, "training log line") + "\n")
                    log.flush()
                t_log, acc, n_acc = now, torch.zeros_like(acc), 0
            if step % checkpoint_every == 0 and step < cfg["steps"]:
                save_checkpoints()  # a job stopped at its time limit keeps the last ones
    finally:
        for log in logs:
            log.close()
    save_checkpoints()
    summaries = [
        train.write_summary(
            p, arch, env, dataset, seed, runs.step_count, device, bf16, f"multirun x{len(seeds)}", wall, prep, cfg
        )
        for seed, p in zip(seeds, out_dirs, strict=True)
    ]
    return summaries
