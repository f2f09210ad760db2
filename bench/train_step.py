"""`make bench-train`: seconds per training step, cedm's CPU training against a plain eager loop.

For each kind, two copies of the same model (the paper's sizes: H = 128, 3 layers, K = 20,
batch 64, one thread, at the precision `train --amp auto` picks: bf16 autocast where the CPU has
bf16 products, float32 on an AVX2-only CPU) train on the same batches in alternating rounds in this
one process, pinned to one core:
- plain: the reference modules on PyTorch's own ops, `torch.optim.AdamW` (a plain eager loop);
- cedm: what `train` runs on CPU (fastops' kernels swapped in, AdamW's fused step).
Both run `train.gradient_step`. Printed: the median seconds per step of each and their ratio,
with the CPU model.

    PYTHONPATH=exporter .venv/bin/python bench/train_step.py [--core 1] [--kinds dt,dc] [--rounds 5] [--steps 10]
"""

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from cedm_export import archs, fastops
from cedm_export.cbuild import cpu_model
from cedm_export.envs import env_info
from cedm_export.train import build, gradient_step, recipe, use_bf16

# what `train --amp auto` trains at on this CPU
BF16 = use_bf16("auto", "cpu")

ROOT = Path(__file__).resolve().parent.parent


def batches(arch, env, n, seed=0):
    """`n` batches of the recipe's shapes (random, as training's are after normalisation), with
    the left padding a short window has."""
    info, cfg = env_info(env), recipe(arch)
    b, k = cfg["batch_size"], cfg["context_len"]
    cond = cfg["n_bins"] if arch.startswith("ce") else 1
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        mask = torch.ones(b, k, dtype=torch.int64)
        mask[: b // 8, : k // 4] = 0
        out.append(
            [
                torch.randn(b, k, info["state_dim"], generator=g),
                torch.rand(b, k, info["act_dim"], generator=g) * 2 - 1,
                torch.rand(b, k, cond, generator=g),
                torch.randint(0, 1000, (b, k), generator=g),
                mask,
            ]
        )
    return out


def runner(arch, env, fast):
    cfg = recipe(arch)
    cfg["hist_mode"] = "cdt"
    info = env_info(env)
    torch.manual_seed(0)
    model = build(arch, cfg, info["state_dim"], info["act_dim"])
    swapped = fastops.speed_up(model, fastops.DropoutRng(0)) if fast else []
    if fast and not swapped:
        sys.exit("bench-train: fastops' kernels could not be built (is a C compiler installed?)")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"], fused=fast or None)
    model.train()
    with_mask = archs.get(arch).takes_mask()

    def run(bs):
        t0 = time.perf_counter()
        for b in bs:
            gradient_step(model, opt, b, with_mask=with_mask, bf16=BF16, clip=cfg["clip"])
        return (time.perf_counter() - t0) / len(bs)

    return run


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--core", type=int, default=1, help="the core both loops are pinned to")
    p.add_argument("--kinds", default="dt,dc", help="comma-separated kinds (dt, cedt, dc, cedc, dmamba, cedmamba)")
    p.add_argument("--env", default="hopper")
    p.add_argument("--rounds", type=int, default=5, help="alternating rounds (plain, cedm) per kind")
    p.add_argument("--steps", type=int, default=10, help="steps per round")
    p.add_argument("--json", help="also write the figures to this JSON file")
    a = p.parse_args()
    os.sched_setaffinity(0, {a.core})
    torch.set_num_threads(1)
    rows = []
    for arch in a.kinds.split(","):
        bs = batches(arch, a.env, a.steps)
        run = {"plain": runner(arch, a.env, False), "cedm": runner(arch, a.env, True)}
        for r in run.values():  # warm-up: first-call allocations, oneDNN primitives, the C build
            r(bs[:3])
        t = {"plain": [], "cedm": []}
        for _ in range(a.rounds):
            for name, r in run.items():
                t[name].append(r(bs))
        plain, cedm = statistics.median(t["plain"]), statistics.median(t["cedm"])
        rows.append(dict(kind=arch, plain_s=plain, cedm_s=cedm, speedup=plain / cedm, rounds=t))
        print(
            f"{arch:9s} plain {plain * 1000:7.1f} ms/step   cedm {cedm * 1000:7.1f} ms/step   "
            f"{plain / cedm:4.2f}x   (rounds: plain {[round(x * 1000) for x in t['plain']]}, "
            f"cedm {[round(x * 1000) for x in t['cedm']]})",
            flush=True,
        )
    precision = "bf16 autocast" if BF16 else "float32 (no bf16 products on this CPU)"
    print(f"one thread on core {a.core} of a {cpu_model()}; torch {torch.__version__}, {precision}, batch 64")
    if a.json:
        Path(a.json).write_text(json.dumps(dict(cpu=cpu_model(), core=a.core, rows=rows), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
