"""Check that the C example (examples/c/replay.c, through the C ABI) predicts the same actions as
`cedm replay --json --feed recorded` on the same policy and trajectory files.

Both run the same Rust code (cedm_runtime::Policy over cedm_models::Model, teacher-forced), so
the actions must be identical as float32: the bound is 0. The C program prints 9 significant
digits and `cedm` prints JSON numbers; both read back to the exact float32. Against a `cedm` of
another ISA (the aarch64 example under qemu against the x86 `cedm`, scripts/test_aarch64.sh)
the kernels sum in another order: `--bound` then says by how much they may differ.

    python compare_replay.py --cedm target/release/cedm --policy P --trajectory T REPLAY [REPLAY...]
    python compare_replay.py --cedm "qemu-aarch64-static cedm" --runner qemu-aarch64-static ...

Each binary is also given a folder for its policy, which it must refuse by name.
"""

import argparse
import json
import shlex
import subprocess
import sys
import tempfile

import numpy as np


def run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"capi: {' '.join(cmd)} failed ({r.returncode}):\n{r.stderr}")
    return r.stdout


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cedm", required=True, help="the cedm command (split like a shell line)")
    ap.add_argument("--policy", required=True)
    ap.add_argument("--trajectory", required=True)
    ap.add_argument("--runner", default="", help="what runs the C binaries (e.g. qemu-aarch64-static)")
    ap.add_argument("--bound", type=float, default=0.0, help="max |C - cedm replay| (0: the same build)")
    ap.add_argument("replay", nargs="+", help="C example binaries to check")
    a = ap.parse_args()
    bound = a.bound

    cedm = shlex.split(a.cedm)
    ref = json.loads(
        run([*cedm, "replay", "--policy", a.policy, "--trajectory", a.trajectory, "--feed", "recorded", "--json"])
    )
    want = np.array(ref["actions"], dtype=np.float64).astype(np.float32)
    failed = False
    for exe in a.replay:
        rows = [line.split() for line in run([*shlex.split(a.runner), exe, a.policy, a.trajectory]).splitlines()]
        steps = [int(r[0]) for r in rows]
        got = np.array([[float(v) for v in r[1:]] for r in rows], dtype=np.float64).astype(np.float32)
        if steps != list(range(len(rows))) or got.shape != want.shape:
            print(f"capi: {exe}: {got.shape} actions (steps {steps[:3]}...), cedm replay gave {want.shape}")
            failed = True
            continue
        diff = np.abs(got.astype(np.float64) - want.astype(np.float64))
        worst = float(diff.max())
        t, i = np.unravel_index(int(diff.argmax()), diff.shape)
        ok = worst <= bound
        where = "" if ok else f" at step {t}, action {i}: {float(got[t, i])} vs {float(want[t, i])}"
        print(
            f"capi: {exe}: {got.shape[0]} steps x {got.shape[1]}, max |C - cedm replay| = "
            f"{worst:.3g} (bound {bound:g}){where} -> {'ok' if ok else 'FAILED'}"
        )
        failed |= not ok
        failed |= not refuses_a_folder([*shlex.split(a.runner), exe], a.trajectory)
    sys.exit(1 if failed else 0)


def refuses_a_folder(exe, trajectory):
    """A folder given as the policy is named as one (it used to read as "out of memory")."""
    with tempfile.TemporaryDirectory() as folder:
        r = subprocess.run([*exe, folder, trajectory], capture_output=True, text=True)
    ok = r.returncode != 0 and "is a folder; give a policy file" in r.stderr
    print(f"capi: {exe[-1]} given a folder: {r.stderr.strip()!r} -> {'ok' if ok else 'FAILED'}")
    return ok


if __name__ == "__main__":
    main()
