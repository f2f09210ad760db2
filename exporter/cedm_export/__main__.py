"""python -m cedm_export {export,import-hf,import-corl,golden,simref,dataset,train,sweep,report} ...

export: a reference checkpoint + its dataset -> one policy .safetensors.
golden: random-weight reference models and their expected actions, for the Rust parity tests.
simref: Gymnasium v4 reference trajectories, for the cedm-sim parity tests.
dataset: import a D4RL .hdf5 file or a Minari dataset folder.
train: train a policy with the paper's recipe, checkpointed and resumable, then export it.
sweep: a study's grid of trials on Ray (study/grid.toml), results in study/results/.
report: docs/results.md from the study's results.
import-hf: a Hugging Face DecisionTransformerModel save_pretrained folder -> one policy .safetensors.
import-corl: CORL's DT checkpoint (dt_checkpoint.pt + config.yaml) -> one policy .safetensors.
"""

import argparse
import sys

from . import archs
from .envs import ENVS
from .errors import CedmError, Interrupted
from .limits import BINS_MAX, K_MAX

ARCHS = list(archs.NAMES)


class DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """Each flag's default after its help, where there is one to show (not None, not False)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class _Help(DefaultsHelp, argparse.RawDescriptionHelpFormatter):
    """Defaults shown, and the description's lines kept as written."""


def size_flags(p):
    """The model-size flags golden and train share (export reads the sizes from the checkpoint)."""
    p.add_argument("--hidden", type=int, default=128, help="hidden size")
    p.add_argument("--layers", type=int, default=3, help="blocks")
    p.add_argument("--heads", type=int, default=1, help="DT attention heads")
    p.add_argument("--context-len", type=int, default=20, help="context length K (steps)")


def conditioning_flags(p):
    """The histogram flags of the CE kinds, the same for export, golden and train."""
    p.add_argument("--n-bins", type=int, default=30, help="CE kinds: histogram bins")
    p.add_argument(
        "--hist-mode",
        default="cdt",
        choices=["cdt", "normalized"],
        help="CE kinds: distribution-to-go rows, CDT's reference form or normalised",
    )


def activation_flag(p):
    p.add_argument("--activation", default="relu", choices=["relu", "gelu", "gelu_new"], help="the MLPs' activation")


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m cedm_export", description=__doc__, formatter_class=_Help)
    sub = p.add_subparsers(
        dest="cmd", required=True, metavar="{export,import-hf,import-corl,golden,simref,dataset,train,sweep,report}"
    )

    e = sub.add_parser(
        "export", help="a reference checkpoint + its dataset -> one policy .safetensors", formatter_class=DefaultsHelp
    )
    e.add_argument("--arch", required=True, choices=ARCHS, help="architecture of the checkpoint")
    e.add_argument("--checkpoint", required=True, help="torch state_dict (plain, or under state_dict/model_state)")
    e.add_argument("--dataset", required=True, help="the training dataset (.safetensors, D4RL keys)")
    e.add_argument("--env", required=True, choices=sorted(ENVS), help="the env the policy was trained in")
    e.add_argument("--out", required=True, help="the policy .safetensors to write")
    e.add_argument("--target-return", type=float, help="DT: initial return (default: kzl's first target per env)")
    e.add_argument("--return-scale", type=float, help="DT: return scale (default 1000)")
    e.add_argument("--context-len", type=int, default=20, help="context length K (steps)")
    e.add_argument("--feature-index", type=int, help="observation index binned (default: the env's x-velocity)")
    e.add_argument("--target", default="best", help="'best' (highest-return episode) or an episode index")
    conditioning_flags(e)
    e.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"], help="stored weight type")
    e.add_argument(
        "--n-head",
        "--heads",
        dest="n_head",
        type=int,
        default=1,
        help="DT attention heads (not recoverable from shapes)",
    )
    activation_flag(e)
    e.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    g = sub.add_parser(
        "golden", help="random-weight reference model + expected actions for parity tests", formatter_class=DefaultsHelp
    )
    g.add_argument("--arch", required=True, choices=ARCHS, help="architecture of the reference model")
    g.add_argument("--env", default="hopper", choices=sorted(ENVS), help="the env whose dims the model takes")
    g.add_argument(
        "--out",
        "--out-dir",
        dest="out",
        required=True,
        help="folder for this kind's files (ARCH_ENV.{f32,f16,bf16}.policy, .golden, .trajectory, ...)",
    )
    g.add_argument("--steps", type=int, default=240, help="steps of the recorded trajectory")
    g.add_argument("--seed", type=int, default=0, help="seed of the weights and the synthetic dataset")
    size_flags(g)
    activation_flag(g)
    conditioning_flags(g)
    g.add_argument("--force", action="store_true", help="overwrite this kind's files in --out if they exist")

    r = sub.add_parser(
        "simref", help="Gymnasium v4 reference trajectories for cedm-sim parity tests", formatter_class=DefaultsHelp
    )
    r.add_argument("--out", "--out-dir", dest="out", required=True, help="folder for the sim_*.safetensors files")
    r.add_argument("--seed", type=int, default=0, help="seed of the first case's reset and actions")
    r.add_argument("--force", action="store_true", help="overwrite the sim_*.safetensors files in --out if they exist")

    d = sub.add_parser(
        "dataset", help="import a D4RL .hdf5 file or a Minari dataset folder", formatter_class=DefaultsHelp
    )
    d.add_argument("--d4rl", help="a D4RL .hdf5 file")
    d.add_argument("--minari", help="a Minari dataset folder (with data/main_data.hdf5)")
    d.add_argument(
        "--env",
        choices=sorted(ENVS),
        help="record the env (for `cedm data info`); a Minari folder's metadata names its own (env_spec)",
    )
    d.add_argument("--out", required=True, help="the dataset .safetensors to write (D4RL keys)")
    d.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    t = sub.add_parser(
        "train",
        help="train a policy with the paper's recipe, checkpointed and resumable, then export it",
        formatter_class=DefaultsHelp,
    )
    t.add_argument("--arch", required=True, choices=ARCHS, help="architecture to train")
    t.add_argument("--dataset", required=True, help="training dataset (.safetensors, D4RL keys; `cedm datagen`)")
    t.add_argument("--env", required=True, choices=sorted(ENVS), help="the dataset's env")
    t.add_argument(
        "--out-dir", required=True, help="run folder: checkpoint.pt, log.jsonl, heldout.safetensors, summary.json"
    )
    t.add_argument("--export", help="policy file written at the end (default: OUT_DIR/policy.safetensors)")
    t.add_argument("--dtype", default="f16", choices=["f32", "f16", "bf16"], help="stored weight type of the export")
    t.add_argument("--steps", type=int, default=100_000, help="gradient steps (10 iterations of 10,000)")
    t.add_argument("--batch-size", type=int, default=64, help="sequences per gradient step")
    t.add_argument("--lr", type=float, default=1e-4, help="AdamW learning rate")
    t.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay")
    t.add_argument("--warmup", type=int, default=10_000, help="linear warm-up steps")
    t.add_argument("--clip", type=float, default=0.25, help="gradient-norm clip")
    t.add_argument("--dropout", type=float, default=0.1, help="dropout probability")
    size_flags(t)
    t.add_argument("--conv-window", type=int, default=6, help="DC's window")
    conditioning_flags(t)
    t.add_argument(
        "--sampling",
        default="length",
        choices=["length", "uniform"],
        help="trajectory sampling: by length (kzl DT, DC, DMamba) or uniform (CDT)",
    )
    t.add_argument(
        "--keep-targets",
        action="store_true",
        help="train on the held-out target episodes too (CDT's protocol holds the 5 best and 5 median out)",
    )
    t.add_argument("--seed", type=int, default=0, help="seed of the weights, the sampling and dropout")
    t.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="where torch trains")
    t.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    t.add_argument(
        "--amp",
        default="auto",
        choices=["auto", "bf16", "off"],
        help="bf16 autocast (auto: on a CPU with AVX-512's bf16 products; float32 elsewhere)",
    )
    t.add_argument(
        "--kernels",
        default="fast",
        choices=["fast", "torch"],
        help="CPU: fastops' kernels and fused AdamW (fast), or the plain modules on PyTorch's ops",
    )
    t.add_argument("--checkpoint-every", type=int, default=1000, help="steps between checkpoints")
    t.add_argument("--log-every", type=int, default=100, help="steps between log lines")
    t.add_argument("--resume", action="store_true", help="continue the run in --out-dir from its checkpoint")
    t.add_argument("--force", action="store_true", help="overwrite --export if it exists")

    w = sub.add_parser(
        "sweep",
        help="a study's grid of trials on Ray: train in segments, export, cedm eval, results in study/results",
        formatter_class=DefaultsHelp,
    )
    w.add_argument("--grid", required=True, help="the grid (TOML), e.g. study/grid.toml")
    w.add_argument("--address", help="a Ray cluster's address (default: a local Ray runtime, no set-up)")
    w.add_argument("--lanes", type=int, default=1, help="local runtime: trials trained at once, one core each")
    w.add_argument("--root", default=".", help="the repository: study/results, runs/study, data/")
    w.add_argument("--cedm", default="target/release/cedm", help="the cedm binary that evaluates")
    w.add_argument("--max-segments", type=int, help="stop after this many segments (default: all)")
    w.add_argument(
        "--save",
        action="store_true",
        help="copy the unfinished trials' checkpoints into study/checkpoints/ (to commit) and exit",
    )
    w.add_argument(
        "--missing-data",
        action="store_true",
        help="print 'ENV LEVEL PATH' for each dataset the grid needs and lacks (make study makes them), and exit",
    )

    rp = sub.add_parser(
        "report", help="docs/results.md from the study's results (study/results/*.jsonl)", formatter_class=DefaultsHelp
    )
    rp.add_argument("--results", default="study/results", help="the folder of result files")
    rp.add_argument("--out", default="docs/results.md", help="the document to write")
    rp.add_argument("--figures", default="docs/figures", help="where the plots go")
    rp.add_argument(
        "--at",
        type=int,
        default=None,
        metavar="STEPS",
        help="read the tables at this step count (where the curves flatten); default: the largest every seed reached",
    )

    import_flags(sub)

    a = p.parse_args(argv)
    try:
        return run(a)
    except Interrupted as e:
        print(f"interrupted: {e}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"interrupted: {a.cmd} stopped before it finished", file=sys.stderr)
        return 130
    except CedmError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file we were asked to read or write
        print(f"error: {e.strerror or e}: {e.filename or ''}; check the path and its permissions", file=sys.stderr)
        return 2


def import_flags(sub):
    """The importers' subcommands (cedm_export.importers)."""
    hf = sub.add_parser(
        "import-hf",
        help="a Hugging Face DecisionTransformerModel save_pretrained folder -> one policy .safetensors",
        formatter_class=DefaultsHelp,
    )
    hf.add_argument("folder", help="the folder model.save_pretrained(DIR) wrote (config.json, model.safetensors)")
    hf.add_argument("--env", required=True, choices=sorted(ENVS), help="the env the model was trained in")
    hf.add_argument("--out", required=True, help="the policy .safetensors to write")
    hf.add_argument("--dataset", help="the training dataset: state mean and std + 1e-6 (the blog's), bins for eval")
    hf.add_argument(
        "--state-mean", help="the state mean the training used (.npy, .json list or text), with --state-std"
    )
    hf.add_argument("--state-std", help="the state std the training used (.npy, .json list or text), with --state-mean")
    hf.add_argument("--target-return", type=float, help="initial return (default: the blog's, 3600 for hopper)")
    hf.add_argument("--return-scale", type=float, help="the return-to-go's divisor (default: the blog's 1000)")
    hf.add_argument("--context-len", type=int, help="window K (default: config max_length, else the blog's 20)")
    hf.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"], help="stored weight type")
    hf.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    co = sub.add_parser(
        "import-corl",
        help="CORL's DT checkpoint (dt_checkpoint.pt, config.yaml) -> one policy .safetensors",
        formatter_class=DefaultsHelp,
    )
    co.add_argument("checkpoint", help="dt_checkpoint.pt ({model_state, state_mean, state_std})")
    co.add_argument("--config", help="the run's config.yaml (default: the one beside the checkpoint)")
    co.add_argument("--env", required=True, choices=sorted(ENVS), help="the env the model was trained in")
    co.add_argument("--out", required=True, help="the policy .safetensors to write")
    co.add_argument("--num-heads", type=int, help="attention heads, where there is no config.yaml to say")
    co.add_argument("--target-return", type=float, help="initial return (default: config's first target_returns)")
    co.add_argument("--dataset", help="the training dataset: bins of the env's x-velocity, so `cedm eval` can measure")
    co.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"], help="stored weight type")
    co.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def run_import(a):
    if a.cmd == "import-hf":
        from .importers.hf import import_hf

        positive("--context-len", a.context_len, K_MAX)
        cfg = import_hf(
            a.folder,
            a.env,
            a.out,
            dataset=a.dataset,
            state_mean=a.state_mean,
            state_std=a.state_std,
            target_return=a.target_return,
            return_scale=a.return_scale,
            context_len=a.context_len,
            dtype=a.dtype,
            overwrite=a.force,
        )
    else:
        from .importers.corl import import_corl

        positive("--num-heads", a.num_heads)
        cfg = import_corl(
            a.checkpoint,
            a.env,
            a.out,
            config=a.config,
            num_heads=a.num_heads,
            target_return=a.target_return,
            dataset=a.dataset,
            dtype=a.dtype,
            overwrite=a.force,
        )
    print(
        f"wrote {a.out}: dt {cfg['env']} S={cfg['state_dim']} A={cfg['act_dim']} H={cfg['hidden_size']} "
        f"L={cfg['n_layer']} heads={cfg['n_head']} K={cfg['context_len']} {cfg['activation']} ({a.dtype}), "
        f"from {cfg['provenance']['source']}"
    )
    return 0


def positive(what, v, hi=None):
    if v is None:
        return
    if v < 1 or (hi is not None and v > hi):
        raise CedmError(f"{what} {v} must be between 1 and {hi}" if hi else f"{what} {v} must be at least 1")


def run(a):
    if a.cmd in ("import-hf", "import-corl"):
        return run_import(a)
    if a.cmd in ("export", "golden", "train"):
        positive("--context-len", a.context_len, K_MAX)
        positive("--n-bins", a.n_bins, BINS_MAX)
    if a.cmd == "export":
        positive("--n-head", a.n_head)
        if a.return_scale is not None and not a.return_scale > 0:
            raise CedmError(f"--return-scale {a.return_scale} must be positive")
    if a.cmd == "golden":
        for what, v in (("--steps", a.steps), ("--hidden", a.hidden), ("--layers", a.layers), ("--heads", a.heads)):
            positive(what, v)
        if a.hidden % a.heads:
            raise CedmError(f"--hidden {a.hidden} is not divisible by --heads {a.heads}")
    if a.cmd == "train":
        from dataclasses import fields
        from pathlib import Path

        from .train import TrainConfig, train

        out = a.export or str(Path(a.out_dir) / "policy.safetensors")
        if a.warmup > a.steps:
            print(
                f"warning: --warmup {a.warmup} is longer than --steps {a.steps}: the learning rate ends at "
                f"{a.lr * min(a.steps / a.warmup, 1.0):.3g}, never reaching --lr {a.lr:g}; pass --warmup {a.steps} "
                "or fewer to reach it",
                file=sys.stderr,
            )
        # the flags that name a TrainConfig field, by name: the one hand-off from argparse
        conf = TrainConfig.of(**{f.name: getattr(a, f.name) for f in fields(TrainConfig) if hasattr(a, f.name)})
        s = train(a.arch, a.dataset, a.env, a.out_dir, conf, resume=a.resume, export_out=out, force=a.force or a.resume)
        print(
            f"trained {a.arch} {s['steps']} steps in {s['wall_seconds']} s "
            f"(final loss {s['final_loss']:.4f}); wrote {out}"
        )
        return 0
    if a.cmd == "export":
        from .export import export

        cfg = export(
            a.arch,
            a.checkpoint,
            a.dataset,
            a.env,
            a.out,
            target_return=a.target_return,
            return_scale=a.return_scale,
            context_len=a.context_len,
            n_bins=a.n_bins,
            feature_index=a.feature_index,
            target=a.target,
            hist_mode=a.hist_mode,
            dtype=a.dtype,
            n_head=a.n_head,
            activation=a.activation,
            overwrite=a.force,
        )
        print(
            f"wrote {a.out}: {cfg['arch']} {cfg['env']} S={cfg['state_dim']} A={cfg['act_dim']} "
            f"H={cfg['hidden_size']} L={cfg['n_layer']} K={cfg['context_len']} ({a.dtype})"
        )
    elif a.cmd == "golden":
        from .golden import make_golden

        stem = make_golden(
            a.arch,
            a.env,
            a.out,
            steps=a.steps,
            seed=a.seed,
            hidden=a.hidden,
            layers=a.layers,
            heads=a.heads,
            context_len=a.context_len,
            activation=a.activation,
            n_bins=a.n_bins,
            hist_mode=a.hist_mode,
            force=a.force,
        )
        print(f"wrote {a.out}/{stem}.*")
    elif a.cmd == "dataset":
        from .dataset import import_dataset

        n, meta = import_dataset(a.out, a.d4rl, a.minari, a.env, a.force)
        env = f", env {meta['env']}" if "env" in meta else ""
        print(f"wrote {a.out}: {n} transitions from {meta['source']}{env}")
    elif a.cmd == "sweep":
        from .sweep import sweep

        positive("--lanes", a.lanes)
        if a.save:
            from .study import Study, load_grid, save

            trials, data = load_grid(a.grid)
            for p in save(Study(a.root, data=data, cedm=a.cedm), trials):
                print(f"saved {p}")
            return 0
        if a.missing_data:
            from .study import Study, load_grid, missing_datasets

            trials, data = load_grid(a.grid)
            for env, level, p in missing_datasets(Study(a.root, data=data, cedm=a.cedm), trials):
                print(env, level, p)
            return 0
        sweep(a.grid, root=a.root, address=a.address, lanes=a.lanes, cedm=a.cedm, max_segments=a.max_segments)
    elif a.cmd == "report":
        from .report import write_report

        positive("--at", a.at)
        print(f"wrote {write_report(a.results, a.out, a.figures, a.at)}")
    elif a.cmd == "simref":
        from .simref import make_simref

        make_simref(a.out, a.seed, force=a.force)
        print(f"wrote {a.out}/sim_*.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
