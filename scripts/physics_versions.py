"""docs/physics-versions.md: MuJoCo 2.2.2 against 3.17 (issue #18), measured by the cedm binary.

Per task, the open-loop gap between the two libraries over 1000 control periods of three fixed
action sequences (`cedm mujoco-diff`), and every bundled policy's D4RL-normalised return and W1
under each library (`cedm eval --mujoco`, 20 episodes, reset seeds 0-19, the same on both).
Needs a cedm built with the mujoco22 feature and Debian's libmujoco2.2.2 (`make physics-versions`).

usage: python scripts/physics_versions.py [--cedm target/release/cedm] [--out docs/physics-versions.md]
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

from cedm_export.cbuild import cpu_model

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["halfcheetah", "hopper", "walker2d"]
AT = [1, 10, 100, 1000]
EPISODES, SEED = 20, 0


def cedm(binary, *args):
    cmd = [binary, *args, "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed: {r.stderr.strip()}")
    return json.loads(r.stdout)


def signed(d):
    """`+1.2`, `-0.9`, and `0.0` where the rounding leaves nothing (never `-0.0`)."""
    t = f"{d:+.1f}"
    return "0.0" if t in ("+0.0", "-0.0") else t


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cedm", default=str(ROOT / "target/release/cedm"))
    p.add_argument("--out", default=str(ROOT / "docs/physics-versions.md"))
    a = p.parse_args()

    gap_rows = []
    for task in TASKS:
        r = cedm(a.cedm, "mujoco-diff", "--env", task, "--steps", str(max(AT)))
        for s in r["sequences"]:
            first = s["first_above_1e6"]
            cells = " | ".join(f"{s['qpos'][t - 1]:.1e}" for t in AT)
            vcells = " | ".join(f"{s['qvel'][t - 1]:.1e}" for t in AT)
            gap_rows.append(f"| {task} | {s['actions']} | {cells} | {vcells} | {first if first else 'never'} |")

    pol_rows = []
    policies = sorted(ROOT.glob("zoo/*/*.safetensors"))
    policies = [q for q in policies if not q.name.endswith("heldout.safetensors")]
    for pol in policies:
        rel = str(pol.relative_to(ROOT))
        res = {}
        for m in ["3.17", "2.2"]:
            res[m] = cedm(
                a.cedm, "eval", "--policy", rel, "--episodes", str(EPISODES), "--seed", str(SEED),
                "--threads", "1", "--mujoco", m,
            )  # fmt: skip
        x, y = res["3.17"], res["2.2"]
        pol_rows.append(
            f"| `{rel}` | {x['normalized_mean']:.1f} ± {x['normalized_std']:.1f} | "
            f"{y['normalized_mean']:.1f} ± {y['normalized_std']:.1f} | "
            f"{signed(y['normalized_mean'] - x['normalized_mean'])} | "
            f"{x['metrics']['w1']:.3f} | {y['metrics']['w1']:.3f} | "
            f"{sum(e['steps'] for e in x['episodes']) / EPISODES:.0f} | "
            f"{sum(e['steps'] for e in y['episodes']) / EPISODES:.0f} |"
        )
        print(pol_rows[-1], file=sys.stderr)

    demo = "zoo/dt-hopper-demo.f16.safetensors"  # random weights, no bins: rollout, not eval
    demo_rows = []
    for m in ["3.17", "2.2"]:
        r = cedm(a.cedm, "rollout", "--policy", demo, "--episodes", str(EPISODES), "--seed", str(SEED), "--mujoco", m)
        demo_rows.append(f"{r['normalized_mean']:.2f} ± {r['normalized_std']:.2f} on {r['mujoco']}")

    at = " | ".join(str(t) for t in AT)
    dashes = "|".join(["---"] * 11)
    text = (
        f"""# Physics versions: MuJoCo 2.2.2 against 3.17

`cedm` steps its tasks on MuJoCo 3.17.0 (linked through mujoco-rs, the default) or, in a build with
the `mujoco22` feature, on MuJoCo 2.2.2, the version of the D4RL era (Debian's `libmujoco2.2.2`,
opened at run time: `sim/src/physics/mj22.rs`). Choose with `--mujoco 3.17|2.2` on `sim`,
`rollout`, `eval`, `run` and `bench-sim`; every `--json` output says which (`"mujoco": "3.17.0"`).

Set-up: `make setup MUJOCO22=1` (installs `libmujoco-dev` and `libmujoco2.2.2` with apt-get), then
`make build MUJOCO22=1`. This page is written by `make physics-versions`
(`scripts/physics_versions.py`), measured on {cpu_model()}.

**The same MJCF on both.** The three files in `sim/assets/` load unchanged in 2.2.2, and compile
to the same sizes and timestep. HalfCheetah's total mass of 14 (Gymnasium's `<compiler
settotalmass="14">`, an attribute MuJoCo 3 dropped) is applied after compiling on both libraries
(`mj_setTotalmass`, `mj_setConst`, the compiler's statistics); on 2.2.2 that gives bit for bit the
model 2.2.2's own compiler makes from the attribute (`sim/src/physics/mj22.rs`, unit test), so no
2.2 variant of the files is kept.

## Open loop: the same state, the same actions

Both start from `reset(seed 0)`'s state (set on each with `mj_resetData`, the state, `mj_forward`)
and step the same fixed actions for 1000 control periods, past where an episode would end (`cedm
mujoco-diff --env ENV`): zero, `1.2 sin(0.05 t + 0.7 i)` (the `bench-sim` sequence, clamped to
±1 by MuJoCo), and uniform in [-1, 1] from a fixed seed. The cells are the largest absolute
difference over `qpos`, then over `qvel`, after 1, 10, 100 and 1000 periods; the last column is the
first period after which the qpos gap passes 1e-6.

| task | actions | qpos {at} | qvel {at} | qpos gap > 1e-6 after |
|{dashes}|
"""
        + "\n".join(gap_rows)
        + f"""

After one period the libraries agree to round-off, except Hopper under zero actions (3e-9 in
qpos, 1e-6 in qvel; which part of the step differs between the versions is not traced here). The
gaps then grow as any two integrations of a contact-rich system do: fastest on Hopper (past 1e-6
within 12 periods under every sequence), slowest on Walker2d; HalfCheetah under zero or smooth
actions stays within 1e-7 for 1000 periods.
`tests/tests/physics_versions.rs` holds the first period's gap (below 1e-8 in qpos, 5e-6 in qvel)
and prints the table.

## The bundled policies under each library

`cedm eval --policy P --episodes {EPISODES} --seed {SEED} --mujoco 3.17|2.2`: the D4RL-normalised
return (mean ± std over the episodes) and W1 against the policy's own target, and the mean episode
length, with the same reset seeds on both.

| policy | normalised, 3.17 | normalised, 2.2.2 | difference | W1, 3.17 | W1, 2.2.2 | steps, 3.17 | steps, 2.2.2 |
|---|---|---|---|---|---|---|---|
"""
        + "\n".join(pol_rows)
        + f"""

The random-weight `{demo}` (no bins, so `cedm rollout` rather than `eval`, same seeds): normalised
{demo_rows[0]}, {demo_rows[1]}.
"""
    )
    Path(a.out).write_text(text)
    print(f"wrote {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
