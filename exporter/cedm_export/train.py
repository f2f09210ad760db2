"""Training: the paper's recipe (appendix tables 4-6, after Categorical DT) for all six kinds,
with checkpoints that resume exactly, a JSON-lines log, and the result exported straight to a
policy file.

Data follow the references' `get_batch`: a trajectory is drawn with probability proportional to
its length (kzl DT, DC and DMamba; `--sampling uniform` is CDT's choice), a start uniformly in
it, and the next K steps taken; shorter windows are left-padded with state 0 *before*
normalisation, action -10, conditioning 0, timestep 0 and mask 0. The loss is the action MSE
over the real (unpadded) steps. The target protocol is CDT's (`targets`): episodes ranked by
return, the 5 best and the 5 around the median held out of training, the best one the default
target. `--keep-targets` (recipe `keep_targets`) trains on every episode, the targets included,
and still evaluates against the same 10 (the protocol ablation of docs/results.md: the paper
says only that it takes each dataset's best trajectory as the target).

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
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace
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
from .errors import CedmError, Interrupted
from .files import atomic, json_text, write_text
from .limits import K_MAX

N_HELD = 5


class TrainError(CedmError):
    """A training input the run cannot use; the message names it and the fix."""


@dataclass(frozen=True)
class TrainConfig:
    """One run of `train`, laid out as CORL's `TrainConfig`: first the recipe (the paper's tables
    4-6, and the CE kinds' histogram mode), which a checkpoint must share to be resumed and which
    every result line records; then how this run goes, which it need not. Built once, from the
    CLI's flags or a caller's keywords (`of`), and stored in each checkpoint."""

    # the recipe (`recipe()`; DC reads conv_window alone, DT heads and activation alone)
    steps: int = 100_000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup: int = 10_000
    clip: float = 0.25
    dropout: float = 0.1
    hidden: int = 128
    layers: int = 3
    heads: int = 1
    context_len: int = 20
    n_bins: int = 30
    activation: str = "relu"
    conv_window: int = 6
    gamma: float = 1.0
    sampling: str = "length"
    keep_targets: bool = False
    hist_mode: str = "cdt"
    # the run
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    checkpoint_every: int = 1000
    log_every: int = 100
    dtype: str = "f16"
    feature_index: int | None = None
    amp: str = "auto"
    kernels: str = "fast"
    progress: bool = True

    @classmethod
    def of(cls, **kw):
        """From keywords, each a field (None: its default); an unknown one is refused by name."""
        names = {f.name for f in fields(cls)}
        unknown = set(kw) - names
        if unknown:
            raise TrainError(f"unknown training options: {', '.join(sorted(unknown))}")
        return cls(**{k: v for k, v in kw.items() if v is not None})

    def recipe(self):
        """The recipe as the dict checkpoints and result lines hold (`recipe()`'s keys, then the
        hist mode)."""
        return {k: getattr(self, k) for k in RECIPE_KEYS}


_FIELDS = [f.name for f in fields(TrainConfig)]
RECIPE_KEYS = tuple(_FIELDS[: _FIELDS.index("seed")])  # the fields before the run's own


def recipe(arch):
    """The paper's defaults (tables 4-6), one dict for every kind: `conv_window` is read by DC
    alone, `heads` and `activation` by DT alone (DMamba's sizes are its module's). `arch` is
    checked, so that a caller names the kind whose recipe it means."""
    archs.get(arch, TrainError)
    return {k: v for k, v in TrainConfig().recipe().items() if k != "hist_mode"}


# recipe keys added after checkpoints were written with the recipe dict: an older checkpoint's
# cfg lacks them and meant their default, so a resume compares it with these filled in
RECIPE_SINCE = {"keep_targets": False}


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


def bin_indices(x, edges):
    """The index of np.histogram's bin of each value (values clipped to the range, the last bin closed)."""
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
    oh[np.arange(len(x)), bin_indices(x, edges)] = 1.0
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
    held = set() if cfg.get("keep_targets") else set(best + mid)
    train_idx = [i for i in range(len(eps)) if i not in held]
    fi = info["feature_index"] if feature_index is None else int(feature_index)
    if not 0 <= fi < s_dim:
        raise TrainError(f"--feature-index {fi} is outside the observation (0..{s_dim - 1})")
    feats = np.concatenate([d["observations"][s:e, fi] for s, e in eps])
    edges = edges_from_range(min(feats), max(feats), cfg["n_bins"])
    data = Batches(d, eps, train_idx, arch, cfg, info["return_scale"], fi, edges)
    return Prepared(d, eps, returns, best, mid, digest, data, s_dim, a_dim, fi)


def train(arch, dataset, env, run_dir, config=None, *, resume=False, resume_or_start=False, export_out=None,
          force=False, **kw):  # fmt: skip
    """Train one policy in `run_dir` (checkpoint.pt, log.jsonl, heldout.safetensors) and export it to
    `export_out` if given. `config` is a TrainConfig; keywords build one (`TrainConfig.of`) or
    replace its fields. `resume` continues the run's checkpoint (with `resume_or_start`, a run
    with none starts afresh: the study's segments); `force` overwrites `export_out`. Returns the
    summary dict also written to run_dir/summary.json. A run refused before it wrote anything (a
    bad dataset, a bad flag) leaves no empty `run_dir` behind."""
    conf = TrainConfig.of(**kw)  # the keywords' names checked here
    if config is not None:
        conf = replace(config, **{k: v for k, v in kw.items() if v is not None})
    made = not Path(run_dir).exists()
    try:
        return _train(arch, dataset, env, Path(run_dir), conf, resume, resume_or_start, export_out, force)
    except CedmError:
        if made and Path(run_dir).is_dir() and not any(Path(run_dir).iterdir()):
            Path(run_dir).rmdir()
        raise


def use_bf16(amp, device):
    """Whether to train under bf16 autocast: when asked (`--amp bf16`), or by default (`auto`) on a
    CPU whose oneDNN has bf16 products (AVX-512). An AVX2-only CPU has none: aten's bf16 product
    there took 1190 ms where float32's took 15 ms ((3840 x 128) @ (128 x 512), one core of an AVX2
    EPYC), and a DT step 4.6 s, so `auto` trains in float32 there (the summary's `bf16_autocast`
    says which). The precision is not part of the recipe: a run may resume on another machine."""
    if amp == "bf16":
        return True
    return amp == "auto" and device == "cpu" and fastops.ONEDNN_BF16


def _train(arch, dataset, env, run_dir, conf, resume, resume_or_start, export_out, force):
    """`train`'s work, in the order it happens: check, read the data, build, resume, train, export."""
    cfg = conf.recipe()
    check_config(arch, cfg)
    ckpt_path = run_dir / "checkpoint.pt"
    export_out = check_outputs(run_dir, ckpt_path, resume, resume_or_start, export_out, force)
    device = pick_device(conf.device)
    if conf.threads:
        torch.set_num_threads(int(conf.threads))
    bf16 = use_bf16(conf.amp, device)
    prep = prepare(arch, dataset, env, cfg, conf.feature_index)
    run = Run.build(arch, conf, prep, device)
    log_path = run_dir / "log.jsonl"
    if resume and ckpt_path.exists():
        run.resume(ckpt_path, arch, conf, prep, device)
        keep = (
            [ln for ln in log_path.read_text().splitlines() if json.loads(ln)["step"] <= run.step]
            if log_path.exists()
            else []
        )
        write_text(log_path, "".join(ln + "\n" for ln in keep))
    elif log_path.exists():
        log_path.unlink()
    write_heldout(run_dir / "heldout.safetensors", prep.d, prep.eps, prep.best, prep.mid, prep.returns, env, dataset)
    run.loop(arch, conf, prep, device, bf16, ckpt_path, log_path)
    kernels = "fast" if run.fast else "torch"
    summary = write_summary(
        run_dir, arch, env, dataset, conf.seed, run.step, device, bf16, kernels, run.wall, prep, cfg
    )
    if export_out is not None:
        export_trained(
            arch, run.model, cfg, dataset, env, export_out, conf.dtype, summary, prep.feature_index, conf.hist_mode
        )
    return summary


def check_outputs(run_dir, ckpt_path, resume, resume_or_start, export_out, force):
    """Refuse a run that would overwrite what it was not asked to, or resume what is not there;
    make `run_dir`. Returns `export_out` as a Path (or None)."""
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
    return export_out


@dataclass
class Run:
    """What a run changes as it trains: the model, AdamW and its schedule, the batch sampler's and
    dropout's generators, the step and the wall time; `saved_step` is the step the checkpoint on
    disk holds (None before one is written)."""

    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: object
    rng: np.random.Generator
    drop_rng: fastops.DropoutRng
    fast: bool
    step: int = 0
    wall: float = 0.0
    saved_step: int | None = None

    @classmethod
    def build(cls, arch, conf, prep, device):
        torch.manual_seed(conf.seed)
        model = build(arch, conf.recipe(), prep.s_dim, prep.a_dim).to(device)
        # the fast CPU kernels (fastops: one-pass dropout from a counter-based generator, bf16 ReLU,
        # DC's mixer; AdamW's fused CPU step) compute the same functions of the same parameters
        drop_rng = fastops.DropoutRng(conf.seed)
        fast = conf.kernels == "fast" and device == "cpu" and bool(fastops.speed_up(model, drop_rng))
        opt = torch.optim.AdamW(model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay, fused=fast or None)
        warm = max(conf.warmup, 1)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min((s + 1) / warm, 1.0))
        return cls(model, opt, sched, np.random.default_rng(conf.seed), drop_rng, fast)

    def resume(self, ckpt_path, arch, conf, prep, device):
        """Continue from the checkpoint, refusing one of another run (kind, recipe, dataset, seed)
        or past the steps asked for."""
        ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        cfg = conf.recipe()
        old_cfg = {**RECIPE_SINCE, **ck["cfg"]}
        same = {k: v for k, v in old_cfg.items() if k != "steps"} == {k: v for k, v in cfg.items() if k != "steps"}
        # the dataset by its rewards' digest (checkpoints before it had only the episode count)
        other_data = ck["dataset_episodes"] != len(prep.eps) or ck.get("dataset_digest", prep.digest) != prep.digest
        if ck["arch"] != arch or not same or other_data or ck["seed"] != conf.seed:
            raise TrainError(
                f"{ckpt_path} is from another run (arch, recipe or dataset differ); "
                "resume with the same arguments and dataset or choose another --out-dir"
            )
        if ck["step"] > conf.steps:
            raise TrainError(
                f"{ckpt_path} is at step {ck['step']}, past --steps {conf.steps}: resuming cannot train backwards; "
                f"give --steps {ck['step']} or more, or export that checkpoint (`python -m cedm_export export "
                f"--checkpoint {ckpt_path} ...`)"
            )
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["opt"])
        self.sched.load_state_dict(ck["sched"])
        self.rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        self.step, self.wall = ck["step"], ck["wall"]
        self.saved_step = self.step
        # a checkpoint from before fastops (torch's dropout) resumes with masks no run drew before
        self.drop_rng.set_state(ck.get("drop_rng", {"seed": self.drop_rng.seed, "calls": 1 << 40 | self.step}))

    def save(self, arch, conf, prep, ckpt_path):
        atomic_save(
            dict(
                arch=arch,
                cfg=conf.recipe(),
                config=asdict(conf),
                step=self.step,
                wall=self.wall,
                model=self.model.state_dict(),
                opt=self.opt.state_dict(),
                sched=self.sched.state_dict(),
                np_rng=self.rng.bit_generator.state,
                torch_rng=torch.get_rng_state(),
                drop_rng=self.drop_rng.state(),
                dataset_episodes=len(prep.eps),
                dataset_digest=prep.digest,
                seed=conf.seed,
            ),
            ckpt_path,
        )
        self.saved_step = self.step

    def loop(self, arch, conf, prep, device, bf16, ckpt_path, log_path):
        """Gradient steps to `conf.steps`: a log line every `log_every`, a checkpoint every
        `checkpoint_every` and at the end; a non-finite loss or Ctrl-C stops it with the step and
        the checkpoint to go on from."""
        # a progress bar on a terminal only (the log file is the record)
        bar = tqdm(
            total=conf.steps,
            initial=self.step,
            disable=not (conf.progress and sys.stderr.isatty()),
            unit="step",
            dynamic_ncols=True,
        )
        self.model.train()
        with_mask = archs.get(arch).takes_mask()
        t_log, loss_acc, n_acc = time.perf_counter(), 0.0, 0
        with open(log_path, "a") as log, interrupted_at(lambda: self.step, lambda: self.saved_step, ckpt_path):
            while self.step < conf.steps:
                t0 = time.perf_counter()
                batch = [x.to(device) for x in prep.data.sample(self.rng, conf.batch_size)]
                loss = gradient_step(self.model, self.opt, batch, with_mask=with_mask, bf16=bf16, clip=conf.clip)
                self.sched.step()
                self.step += 1
                self.wall += time.perf_counter() - t0
                lv = loss.item()
                loss_acc += lv
                n_acc += 1
                if not math.isfinite(lv):
                    last = (
                        f"the last good checkpoint is {ckpt_path}, from step {self.saved_step}"
                        if self.saved_step is not None and ckpt_path.exists()
                        else "no checkpoint was written yet"
                    )
                    raise TrainError(
                        f"the loss became {lv} at step {self.step}; lower --lr or check the dataset ({last})"
                    )
                if self.step % conf.log_every == 0 or self.step == conf.steps:
                    now = time.perf_counter()
                    rec = dict(
                        step=self.step,
                        loss=loss_acc / n_acc,
                        lr=self.sched.get_last_lr()[0],
                        seconds_per_step=(now - t_log) / n_acc,
                    )
                    log.write(json_text(rec, "training log line") + "\n")
                    log.flush()
                    bar.update(self.step - bar.n)
                    bar.set_postfix(loss=f"{rec['loss']:.4f}", refresh=False)
                    t_log, loss_acc, n_acc = now, 0.0, 0
                if self.step % conf.checkpoint_every == 0 or self.step == conf.steps:
                    self.save(arch, conf, prep, ckpt_path)
        bar.close()


@contextmanager
def interrupted_at(step, saved_step, ckpt_path):
    """Ctrl-C in the training loop becomes one `Interrupted` line: the step reached and the
    checkpoint that a `--resume` continues from (the step in flight is not saved: it may be half
    applied), instead of a KeyboardInterrupt traceback."""
    try:
        yield
    except KeyboardInterrupt:
        kept = (
            f"{ckpt_path} holds step {saved_step()}: resume with --resume"
            if saved_step() is not None and ckpt_path.exists()
            else "no checkpoint was written yet: start again"
        )
        raise Interrupted(f"training interrupted at step {step()}; {kept}") from None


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
