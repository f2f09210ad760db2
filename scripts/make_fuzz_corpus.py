"""Write the committed fuzz seed corpus (tests/fuzz-corpus/) from the bundled zoo files.

Small seeds, a few KB each, that the property tests of `make fuzz` and `cargo test` mutate:
  policy/<kind>_<env>.<dtype>.safetensors  tiny random-weight policies of every kind (hidden 8,
                                           one layer, context 4), by the exporter's `golden`
  k1/<kind>_hopper.{f16.policy,golden}.safetensors  DT, DC and DMamba with context_len 1 and
                                           their PyTorch reference actions over 12 steps (a
                                           one-step window once made the DT stream step panic)
  trajectory.safetensors                   the first 12 steps of zoo/hopper-demo.trajectory
  dataset.safetensors                      three short episodes cut from zoo/hopper-medium/heldout
                                           (D4RL keys and its cedm metadata, episodes re-cut)
  ars.safetensors                          an ARS cache of two Hopper snapshots (the layout of
                                           sim::datagen::snapshots_to_bytes)
  init.safetensors, actions.safetensors    a `cedm sim` start state and 6 actions (Hopper)

Run from the repository root: `PYTHONPATH=exporter .venv/bin/python scripts/make_fuzz_corpus.py`.
The tests read these files only; they never need the script at test time.
"""

import json
import os
import subprocess
import sys
import tempfile

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

OUT = "tests/fuzz-corpus"
KINDS = [
    ("dt", "hopper"),
    ("cedt", "hopper"),
    ("dc", "hopper"),
    ("cedc", "walker2d"),
    ("dmamba", "hopper"),
    ("cedmamba", "halfcheetah"),
]


def read(path):
    with safe_open(path, "np") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, (f.metadata() or {})


def golden(arch, env, out_dir, context_len, steps, seed):
    """A tiny random-weight golden of one kind (hidden 8, one layer, one head) into out_dir."""
    args = ["golden", "--arch", arch, "--env", env, "--out-dir", out_dir, "--hidden", "8", "--layers", "1"]
    args += ["--heads", "1", "--context-len", str(context_len), "--steps", str(steps), "--seed", str(seed)]
    subprocess.run([sys.executable, "-m", "cedm_export", *args, "--force"], check=True, stdout=subprocess.DEVNULL)


def copy(src, dst):
    with open(src, "rb") as f, open(dst, "wb") as g:
        g.write(f.read())


def main():
    os.makedirs(f"{OUT}/policy", exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for arch, env in KINDS:
            golden(arch, env, tmp, context_len=4, steps=3, seed=1)
            dtypes = ["f16", "bf16", "f32"] if arch == "dt" else ["f16"]
            for dt in dtypes:
                name = f"{arch}_{env}.{dt}.policy.safetensors"
                copy(f"{tmp}/{name}", f"{OUT}/policy/{name}")

    os.makedirs(f"{OUT}/k1", exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for arch in ["dt", "dc", "dmamba"]:
            golden(arch, "hopper", tmp, context_len=1, steps=12, seed=2)
            for part in ["f16.policy", "golden"]:
                name = f"{arch}_hopper.{part}.safetensors"
                copy(f"{tmp}/{name}", f"{OUT}/k1/{name}")

    traj, _ = read("zoo/hopper-demo.trajectory.safetensors")
    save_file({k: np.ascontiguousarray(v[:12]) for k, v in traj.items()}, f"{OUT}/trajectory.safetensors")

    data, md = read("zoo/hopper-medium/cedt.heldout.safetensors")
    n, cut = 18, [5, 11, 17]  # three episodes ending at rows 5, 11 and 17
    small = {k: np.ascontiguousarray(v[:n]) for k, v in data.items()}
    small["terminals"] = np.zeros(n, np.uint8)
    small["timeouts"] = np.zeros(n, np.uint8)
    small["terminals"][cut[0]] = 1
    small["timeouts"][cut[1:]] = 1
    meta = json.loads(md["dataset"])
    meta.update({"episodes": [6, 6, 6], "note": "fuzz seed cut from zoo/hopper-medium/heldout"})
    meta = {k: v for k, v in meta.items() if k not in ("returns", "ranks")}
    save_file(small, f"{OUT}/dataset.safetensors", metadata={"dataset": json.dumps(meta)})

    rng = np.random.default_rng(0)
    i, a, s = 2, 3, 11
    save_file(
        {
            "w": rng.normal(0, 0.1, (i, a, s)),
            "mu": rng.normal(0, 1, (i, s)),
            "sigma": rng.uniform(0.5, 2, (i, s)),
            "eval_return": np.array([10.0, 20.0]),
            "env_steps": np.array([1000.0, 2000.0]),
        },
        f"{OUT}/ars.safetensors",
        metadata={
            "ars": json.dumps(
                {"env": "hopper", "seed": 0, "iterations": i, "generator": "fuzz seed", "algorithm": "ARS V2-t"}
            )
        },
    )

    save_file({"qpos": data["infos/qpos"][0], "qvel": data["infos/qvel"][0]}, f"{OUT}/init.safetensors")
    save_file({"actions": np.ascontiguousarray(data["actions"][:6])}, f"{OUT}/actions.safetensors")
    for root, _, files in os.walk(OUT):
        for f in sorted(files):
            print(f"{os.path.getsize(os.path.join(root, f)):7d}  {os.path.join(root, f)}")


if __name__ == "__main__":
    main()
