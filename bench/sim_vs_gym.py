"""Env steps per second: cedm-sim (through `cedm bench-sim`) and Gymnasium v4, side by side in
one run, alternating so that machine noise hits both. The same action sequence
(1.2 sin(0.05 t + 0.7 i), resets on termination or truncation) drives both.

usage: .venv/bin/python bench/sim_vs_gym.py [--steps N] [--repeats R] [--cedm target/release/cedm]
"""

import argparse
import json
import statistics
import subprocess
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore")
IDS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}


def gym_steps_per_s(env_name, steps):
    import gymnasium

    env = gymnasium.make(IDS[env_name])  # with the TimeLimit wrapper, as users run it
    a_dim = env.action_space.shape[0]
    idx = np.arange(a_dim)
    seed = 0
    env.reset(seed=seed)
    start = time.perf_counter()
    for t in range(steps):
        _, _, term, trunc, _ = env.step(1.2 * np.sin(0.05 * t + 0.7 * idx))
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
    return steps / (time.perf_counter() - start)


def cedm_steps_per_s(cedm, env_name, steps):
    r = subprocess.run(
        [cedm, "bench-sim", "--env", env_name, "--steps", str(steps), "--json"],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(r.stdout)["steps_per_s"]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cedm", default="target/release/cedm")
    a = p.parse_args()
    print(f"| env | cedm-sim steps/s | Gymnasium v4 steps/s | ratio |  ({a.steps} steps, median of {a.repeats})")
    print("|---|---|---|---|")
    for env_name in IDS:
        rs, gs = [], []
        for _ in range(a.repeats):
            rs.append(cedm_steps_per_s(a.cedm, env_name, a.steps))
            gs.append(gym_steps_per_s(env_name, a.steps))
        r, g = statistics.median(rs), statistics.median(gs)
        print(f"| {env_name} | {r:,.0f} | {g:,.0f} | {r / g:.2f}x |")


if __name__ == "__main__":
    main()
