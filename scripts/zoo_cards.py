"""Model cards for the bundled policies: zoo/cards.json (read by the zoo tests) and zoo/README.md.

For every zoo/<env>-<dataset>/<kind>.safetensors with its <kind>.summary.json and
<kind>.heldout.safetensors (written by scripts/zoo.sh), runs `cedm eval` (20 episodes, the paper's
protocol, and EACE over the policy's held-out targets) and a short check run (the one
deploy/tests/zoo.rs repeats), and writes the cards. A policy taken from a finished study trial
(its summary names `study_trial`) gets the trial and its result file on its card.

usage: python scripts/zoo_cards.py [--cedm target/release/cedm] [--only ENV-DATASET/KIND ...]
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

from cedm_export.cbuild import cpu_model

ROOT = Path(__file__).resolve().parents[1]
ZOO = ROOT / "zoo"
CHECK = dict(episodes=5, seed=100)  # the check run the tests repeat
FULL = dict(episodes=20, seed=0)


def eval_args(policy, episodes, seed, eace=None):
    """`cedm eval`'s arguments for a card, as a user would type them (without --json)."""
    args = ["eval", "--policy", str(policy.relative_to(ROOT)), "--episodes", str(episodes), "--seed", str(seed)]
    if eace:
        args += ["--eace-dataset", str(eace.relative_to(ROOT))]
    return args


def run_eval(cedm, policy, episodes, seed, eace=None):
    """Run `cedm eval --json` for a card: (its result, the command a user copies, without --json)."""
    args = eval_args(policy, episodes, seed, eace)
    cmd = [cedm, *args, "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed: {r.stderr.strip()}")
    return json.loads(r.stdout), " ".join(["cedm", *args])


def heldout_path(policy):
    """The held-out targets training wrote beside a policy: <kind>.heldout.safetensors."""
    return policy.with_name(policy.stem + ".heldout.safetensors")


def is_policy(path):
    return not path.name.endswith(".heldout.safetensors")


def dataset_meta(path):
    from safetensors import safe_open

    p = ROOT / path
    if not p.exists():
        return {}
    with safe_open(str(p), "np") as f:
        return json.loads((f.metadata() or {}).get("dataset", "{}"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cedm", default=str(ROOT / "target/release/cedm"))
    ap.add_argument("--only", nargs="*", help="cards to remake (ENV-DATASET/KIND); others are kept")
    a = ap.parse_args(argv)
    cards_path = ZOO / "cards.json"
    cards = json.loads(cards_path.read_text()) if cards_path.exists() else {}
    for pol in sorted(filter(is_policy, ZOO.glob("*-*/*.safetensors"))):
        key = f"{pol.parent.name}/{pol.stem}"
        if a.only and key not in a.only:
            continue
        summary = json.loads(pol.with_suffix(".summary.json").read_text())
        heldout = heldout_path(pol)
        if not heldout.is_file():
            sys.exit(f"error: {heldout.relative_to(ROOT)} is missing: `make zoo` copies it beside the policy")
        full, full_cmd = run_eval(a.cedm, pol, **FULL, eace=heldout)
        check, check_cmd = run_eval(a.cedm, pol, **CHECK)
        meta = dataset_meta(summary["dataset"])
        rec = summary["recipe"]
        trial = summary.get("study_trial")
        train_command = (
            f"python -m cedm_export train --arch {summary['arch']} --dataset {summary['dataset']} "
            f"--env {summary['env']} --out-dir runs/{pol.parent.name}/{pol.stem} --steps {summary['steps']} "
            f"--seed {summary['seed']} --threads 1 --export {pol.relative_to(ROOT)}"
        )
        cards[key] = dict(
            policy=str(pol.relative_to(ROOT)),
            arch=summary["arch"],
            env=summary["env"],
            dataset=summary["dataset"],
            dataset_seed=meta.get("seed"),
            # the held-out file is the run's own; the dataset path may since hold newer data
            dataset_generator=dataset_meta(heldout.relative_to(ROOT)).get("generator", meta.get("generator")),
            dataset_level=meta.get("level"),
            training_steps=summary["steps"],
            recipe_steps=100_000,
            seed=summary["seed"],
            device=summary["device"],
            threads=summary["threads"],
            bf16_autocast=summary["bf16_autocast"],
            wall_seconds=summary["wall_seconds"],
            final_loss=summary["final_loss"],
            cpu=cpu_model(),
            train_command=train_command,
            heldout=str(heldout.relative_to(ROOT)),
            lr=rec["lr"],
            warmup=rec["warmup"],
            batch_size=rec["batch_size"],
            eval=dict(
                command=full_cmd,
                episodes=FULL["episodes"],
                return_mean=full["return_mean"],
                return_std=full["return_std"],
                normalized_mean=full["normalized_mean"],
                normalized_std=full["normalized_std"],
                w1=full["metrics"]["w1"],
                kl=full["metrics"]["kl"],
                tv=full["metrics"]["tv"],
                eace=full["eace"]["eace"],
                mean_action_error=full["eace"]["mean_error"],
                mean_length=sum(e["steps"] for e in full["episodes"]) / len(full["episodes"]),
                step_p50_us=full["step_latency"]["p50_us"],
                target_return=full["target"]["return"],
            ),
            check=dict(
                command=check_cmd,
                episodes=CHECK["episodes"],
                seed=CHECK["seed"],
                normalized_mean=check["normalized_mean"],
                w1=check["metrics"]["w1"],
            ),
        )
        if trial:
            # trained by `make study` in segments (exact resume), evaluated after each one
            cards[key]["study"] = dict(
                trial=trial,
                results=f"study/results/{trial}.jsonl",
                command="make study",
                kernels=summary.get("kernels"),
            )
        print(
            f"{key}: normalised {full['normalized_mean']:.1f} ± {full['normalized_std']:.1f}, "
            f"W1 {full['metrics']['w1']:.3f}, EACE {full['eace']['eace']:.3f} "
            f"(mean action error {full['eace']['mean_error']:.3f})",
            file=sys.stderr,
        )
    from cedm_export.files import json_text, write_text  # atomic: written whole, then renamed

    write_text(cards_path, json_text(cards, "zoo card", indent=1, sort_keys=True) + "\n")
    write_text(ZOO / "README.md", readme(cards))


def readme(cards):
    lines = [
        "# The zoo: bundled policies",
        "",
        "Trained here with `python -m cedm_export train` (the paper's recipe: 3 layers, hidden 128, 1 head,",
        "K 20, batch 64, dropout 0.1, AdamW lr 1e-4 / wd 1e-4, 10,000-step linear warm-up, clip 0.25, 30 bins;",
        "CDT's protocol: the 5 best and the 5 median episodes held out, the best one the target) on datasets",
        "made by `make data`, stored f16. `make zoo` remakes all of them (`scripts/zoo.sh`, then this card",
        "file by `scripts/zoo_cards.py`). The full recipe is 100,000 steps; the column *steps* says how far each",
        "policy got. Policies at 100,000 steps come from the study (`make study`, docs/results.md): the",
        "column *study trial* names the trial, whose result lines (every 10,000 steps, every held-out",
        "target) are `study/results/<trial>.jsonl`; they evaluate `--target heldout:0`, the same episode as",
        "the cards' `best`, but a policy exported before export.py summed returns in float64 stores that",
        "target's return as a float32 sum, so a return-conditioned kind's card and its study line differ",
        "as two nearby targets do. With a 10,000-step warm-up, a 10,000-step policy ends",
        "just as its learning rate reaches 1e-4: those are early-training policies, which act and are",
        "measured but are not the paper's final scores.",
        "",
        "Each policy's held-out targets are `<kind>.heldout.safetensors` beside it: a run holds out its own",
        "dataset's best and median episodes, so policies trained on different data (the column *data*:",
        "the dataset generator's version) hold out different episodes, and `cedm eval` refuses another",
        "run's file.",
        "",
        "Scores are `cedm eval` with 20 episodes (reset seeds 0-19) against each policy's own target (its",
        "training dataset's best episode): D4RL-normalised return (mean ± std over episodes), and W1 / KL /",
        "TV between the pooled rollout x-velocity histogram and the target's (KL is KL(rollout || target)",
        "with 1e-6 added to every bin); EACE is teacher-forced over the policy's 10 held-out targets,",
        "with the mean action error over the same steps beside",
        "it: EACE alone rewards a policy that is wrong with low confidence (docs/training.md), so a low EACE",
        "means something only with a low error. Return-conditioned kinds (dt, dc, dmamba) are conditioned",
        "on the target's return.",
        "",
        "| policy | dataset (seed) | data | steps | study trial | wall (s) | device | normalised | W1 | KL | TV "
        "| EACE | mean action error |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for _key, c in sorted(cards.items()):
        e = c["eval"]
        lines.append(
            f"| `{c['policy']}` | {c['env']}-{c['dataset_level'] or '?'} ({c['dataset_seed']}) | "
            f"{c['dataset_generator'] or '?'} | {c['training_steps']:,} / {c['recipe_steps']:,} | "
            f"{'`' + c['study']['trial'] + '`' if 'study' in c else '-'} | "
            f"{c['wall_seconds']:.0f} | {c['device']}, {c['threads']} thread | "
            f"{e['normalized_mean']:.1f} ± {e['normalized_std']:.1f} | {e['w1']:.3f} | {e['kl']:.3f} | {e['tv']:.3f} | "
            f"{e['eace']:.3f} | {e['mean_action_error']:.3f} |"
        )
    required = [f"hopper-medium-replay/{k}" for k in ("dt", "cedt", "dc", "cedc", "dmamba", "cedmamba")] + [
        "hopper-medium/dt",
        "hopper-medium/cedt",
    ]
    missing = [k for k in required if k not in cards]
    if missing:
        lines += [
            "",
            "Not trained yet (their runs resume with `make zoo`): " + ", ".join(f"`{k}`" for k in missing) + ".",
        ]
    cpus = sorted({c["cpu"] for c in cards.values()})
    lines += [
        "",
        f"Measured on {', '.join(cpus)} (2 cores, shared with other training runs, so wall times are",
        "loaded figures; step latency belongs to `cedm bench`). Each policy's training command, final loss and "
        "check run are in",
        "`cards.json`; `deploy/tests/zoo.rs` repeats each check run (5 episodes, seeds 100-104) and requires",
        "the normalised return within 5 points and W1 within 0.1 of it (on the machine that made the cards the",
        "rollouts are bit-identical; the margin is for other CPUs, whose float rounding may differ).",
        "",
        "`dt-hopper-demo.f16.safetensors` is an untrained random-weight DT kept for the C and replay",
        "examples; `hopper-demo.trajectory.safetensors` is a recorded episode for `cedm replay`.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
