"""The two command lines as the tests call them: `python -m cedm_export` and the `cedm` binary."""

import json
import os
import subprocess
import sys

import numpy as np


def exporter(*args, cwd=None):
    """`python -m cedm_export ARGS` -> (exit status, stderr)."""
    r = subprocess.run([sys.executable, "-m", "cedm_export", *map(str, args)], capture_output=True, text=True, cwd=cwd)
    return r.returncode, r.stderr


def export_args(arch, ckpt, ds, out, env="hopper"):
    """The arguments of `export` for a checkpoint, its dataset and the policy file to write."""
    return ["export", "--arch", arch, "--checkpoint", ckpt, "--dataset", ds, "--env", env, "--out", out]


def cedm_bin():
    cedm = os.environ.get("CEDM_BIN")
    assert cedm, "set CEDM_BIN to the cedm binary (make test-py does)"
    return cedm


def replay_actions(policy, trajectory):
    """`cedm replay --json` of a policy over a trajectory file: the actions, float32 (T, A)."""
    r = subprocess.run(
        [cedm_bin(), "replay", "--policy", str(policy), "--trajectory", str(trajectory), "--json"],
        check=True,
        capture_output=True,
        text=True,
    )
    return np.array(json.loads(r.stdout)["actions"], np.float32)
