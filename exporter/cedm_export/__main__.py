"""python -m cedm_export {export,golden} ..."""

import argparse
import sys

from .envs import ENVS
from .errors import CedmError


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m cedm_export", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    e = sub.add_parser("export", help="a reference checkpoint + its dataset -> one policy .safetensors")
    e.add_argument("--arch", required=True, choices=["dt", "cedt", "dc", "cedc", "dmamba", "cedmamba"])
    e.add_argument("--checkpoint", required=True, help="torch state_dict (plain, or under state_dict/model_state)")
    e.add_argument("--dataset", required=True, help="the training dataset (.safetensors, D4RL keys)")
    e.add_argument("--env", required=True, choices=sorted(ENVS))
    e.add_argument("--out", required=True)
    e.add_argument("--target-return", type=float, help="DT: initial return (default: kzl's first target per env)")
    e.add_argument("--return-scale", type=float, help="DT: return scale (default 1000)")
    e.add_argument("--context-len", type=int, default=20)
    e.add_argument("--n-bins", type=int, default=30)
    e.add_argument("--feature-index", type=int, help="observation index binned (default: the env's x-velocity)")
    e.add_argument("--target", default="best", help="'best' (highest-return episode) or an episode index")
    e.add_argument("--hist-mode", default="cdt", choices=["cdt", "normalized"])
    e.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"])
    e.add_argument("--n-head", type=int, default=1, help="DT attention heads (not recoverable from shapes)")
    e.add_argument("--activation", default="relu", choices=["relu", "gelu", "gelu_new"])
    e.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    g = sub.add_parser("golden", help="random-weight reference model + expected actions for parity tests")
    g.add_argument("--arch", required=True, choices=["dt", "cedt", "dc", "cedc", "dmamba", "cedmamba"])
    g.add_argument("--env", default="hopper", choices=sorted(ENVS))
    g.add_argument("--out-dir", required=True)
    g.add_argument("--steps", type=int, default=240)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--hidden", type=int, default=128)
    g.add_argument("--layers", type=int, default=3)
    g.add_argument("--heads", type=int, default=1)
    g.add_argument("--context-len", type=int, default=20)
    g.add_argument("--activation", default="relu", choices=["relu", "gelu", "gelu_new"])
    g.add_argument("--hist-mode", default="cdt", choices=["cdt", "normalized"])
    g.add_argument("--force", action="store_true", help="overwrite this kind's files in --out-dir if they exist")

    r = sub.add_parser("simref", help="Gymnasium v4 reference trajectories for cedm-sim parity tests")
    r.add_argument("--out-dir", required=True)
    r.add_argument("--seed", type=int, default=0)

    d = sub.add_parser("dataset", help="import a D4RL .hdf5 file or a Minari dataset folder")
    d.add_argument("--d4rl", help="a D4RL .hdf5 file")
    d.add_argument("--minari", help="a Minari dataset folder (with data/main_data.hdf5)")
    d.add_argument("--env", choices=sorted(ENVS), help="record the env (for `cedm data info`)")
    d.add_argument("--out", required=True)
    d.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    t = sub.add_parser("train", help="train a policy with the paper's recipe, checkpointed and resumable, then export it",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--arch", required=True, choices=["dt", "cedt", "dc", "cedc", "dmamba", "cedmamba"])
    t.add_argument("--dataset", required=True, help="training dataset (.safetensors, D4RL keys; `cedm datagen`)")
    t.add_argument("--env", required=True, choices=sorted(ENVS))
    t.add_argument("--out-dir", required=True, help="run folder: checkpoint.pt, log.jsonl, heldout.safetensors, summary.json")
    t.add_argument("--export", help="policy file written at the end (default: OUT_DIR/policy.safetensors)")
    t.add_argument("--dtype", default="f16", choices=["f32", "f16", "bf16"], help="stored weight type of the export")
    t.add_argument("--steps", type=int, default=100_000, help="gradient steps (10 iterations of 10,000)")
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--weight-decay", type=float, default=1e-4)
    t.add_argument("--warmup", type=int, default=10_000, help="linear warm-up steps")
    t.add_argument("--clip", type=float, default=0.25, help="gradient-norm clip")
    t.add_argument("--dropout", type=float, default=0.1)
    t.add_argument("--hidden", type=int, default=128)
    t.add_argument("--layers", type=int, default=3)
    t.add_argument("--heads", type=int, default=1)
    t.add_argument("--context-len", type=int, default=20)
    t.add_argument("--n-bins", type=int, default=30)
    t.add_argument("--conv-window", type=int, default=6, help="DC's window")
    t.add_argument("--hist-mode", default="cdt", choices=["cdt", "normalized"])
    t.add_argument("--sampling", default="length", choices=["length", "uniform"],
                   help="trajectory sampling: by length (kzl DT, DC, DMamba) or uniform (CDT)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    t.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    t.add_argument("--amp", default="auto", choices=["auto", "bf16", "off"], help="bf16 autocast (auto: on CPU)")
    t.add_argument("--checkpoint-every", type=int, default=1000)
    t.add_argument("--log-every", type=int, default=100)
    t.add_argument("--resume", action="store_true", help="continue the run in --out-dir from its checkpoint")
    t.add_argument("--force", action="store_true", help="overwrite --export if it exists")

    a = p.parse_args(argv)
    try:
        return run(a)
    except CedmError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file we were asked to read or write
        print(f"error: {e.strerror or e}: {e.filename or ''}; check the path and its permissions", file=sys.stderr)
        return 2


def positive(what, v, hi=None):
    if v is None:
        return
    if v < 1 or (hi is not None and v > hi):
        raise CedmError(f"{what} {v} must be between 1 and {hi}" if hi else f"{what} {v} must be at least 1")


def run(a):
    if a.cmd in ("export", "golden"):
        positive("--context-len", a.context_len, 64)
    if a.cmd == "export":
        positive("--n-head", a.n_head)
        positive("--n-bins", a.n_bins, 64)
        if a.return_scale is not None and not a.return_scale > 0:
            raise CedmError(f"--return-scale {a.return_scale} must be positive")
    if a.cmd == "golden":
        for what, v in (("--steps", a.steps), ("--hidden", a.hidden), ("--layers", a.layers), ("--heads", a.heads)):
            positive(what, v)
        if a.hidden % a.heads:
            raise CedmError(f"--hidden {a.hidden} is not divisible by --heads {a.heads}")
    if a.cmd == "train":
        from pathlib import Path

        from .train import train

        out = a.export or str(Path(a.out_dir) / "policy.safetensors")
        s = train(a.arch, a.dataset, a.env, a.out_dir, seed=a.seed, device=a.device, threads=a.threads,
                  checkpoint_every=a.checkpoint_every, log_every=a.log_every, resume=a.resume, export_out=out,
                  dtype=a.dtype, force=a.force or a.resume, hist_mode=a.hist_mode, amp=a.amp, steps=a.steps,
                  batch_size=a.batch_size, lr=a.lr, weight_decay=a.weight_decay, warmup=a.warmup, clip=a.clip,
                  dropout=a.dropout, hidden=a.hidden, layers=a.layers, heads=a.heads, context_len=a.context_len,
                  n_bins=a.n_bins, conv_window=a.conv_window, sampling=a.sampling)
        print(f"trained {a.arch} {s['steps']} steps in {s['wall_seconds']} s (final loss {s['final_loss']:.4f}); wrote {out}")
        return 0
    if a.cmd == "export":
        from .export import export

        cfg = export(a.arch, a.checkpoint, a.dataset, a.env, a.out, a.target_return, a.return_scale, a.context_len,
                     a.n_bins, a.feature_index, a.target, a.hist_mode, a.dtype, a.n_head, a.activation, a.force)
        print(f"wrote {a.out}: {cfg['arch']} {cfg['env']} S={cfg['state_dim']} A={cfg['act_dim']} "
              f"H={cfg['hidden_size']} L={cfg['n_layer']} K={cfg['context_len']} ({a.dtype})")
    elif a.cmd == "golden":
        from .golden import make_golden

        stem = make_golden(a.arch, a.env, a.out_dir, a.steps, a.seed, a.hidden, a.layers, a.heads, a.context_len,
                           a.activation, hist_mode=a.hist_mode, force=a.force)
        print(f"wrote {a.out_dir}/{stem}.*")
    elif a.cmd == "dataset":
        from .dataset import import_dataset

        n, meta = import_dataset(a.out, a.d4rl, a.minari, a.env, a.force)
        print(f"wrote {a.out}: {n} transitions from {meta['source']}")
    elif a.cmd == "simref":
        from .simref import make_simref

        make_simref(a.out_dir, a.seed)
        print(f"wrote {a.out_dir}/sim_*.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
