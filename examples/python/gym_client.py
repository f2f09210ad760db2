"""Drive `cedm serve` from a Gymnasium Hopper-v4 env: the env runs in Python, the policy in cedm.

    cargo build --release -p cedm-deploy
    PYTHONPATH=exporter .venv/bin/python examples/python/gym_client.py \
        --cedm target/release/cedm --policy zoo/dt-hopper-demo.f16.safetensors --episodes 3

With --unix PATH it connects to a running `cedm serve --policy P --unix PATH` instead of
starting one on stdio. The server's context holds the actions it served; an action clipped
here before it is applied is fed back with `feed` so the context holds what was done.
The defaults of --cedm and --policy are found from this file's folder, so the example runs from
any working directory of a built checkout.

Seeds: episode i resets Gymnasium's env with `seed + i`, Gymnasium's own seeding (its
`np_random`), which is not cedm's: `cedm rollout --seed 0` draws the same v4 reset noise from
another generator, so the same number starts another pose and gives other returns (Hopper seed 0:
508 steps here against rollout's 494). Compare this example with itself, or `rollout` with
`eval`, not one with the other.
"""

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from cedm_export.client import Client, ServerError

ROOT = Path(__file__).resolve().parents[2]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cedm", default=str(ROOT / "target" / "release" / "cedm"), help="the cedm binary")
    ap.add_argument("--policy", default=str(ROOT / "zoo" / "dt-hopper-demo.f16.safetensors"))
    ap.add_argument("--unix", help="connect to a running server at this socket")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target-return", type=float)
    args = ap.parse_args()

    if args.unix:
        c = Client.unix(args.unix)
    else:
        if not Path(args.cedm).is_file():
            sys.exit(
                f"error: no cedm binary at {args.cedm}: build it with `cargo build --release -p cedm-deploy` "
                "in the checkout, or pass --cedm PATH"
            )
        if not Path(args.policy).is_file():
            sys.exit(f"error: no policy file at {args.policy}; pass --policy PATH (a cedm .safetensors)")
        c = Client.stdio([args.cedm, "serve", "--policy", args.policy, "--stdio"])
    env = gym.make("Hopper-v4")
    with c:
        info = c.hello()
        assert (info.state_dim, info.act_dim) == env.observation_space.shape + env.action_space.shape
        print(f"serving {info.arch}: S={info.state_dim} A={info.act_dim} K={info.context_len}")
        for ep in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + ep)
            c.reset(args.target_return)
            ret, reward, steps, t0 = 0.0, 0.0, 0, time.perf_counter()
            for _ in range(env.spec.max_episode_steps or 1000):
                try:
                    action = np.asarray(c.step(obs, reward), dtype=np.float32)
                except ServerError as e:  # the policy's episode ended (max_ep_len, target)
                    print(f"  server: {e}")
                    break
                clipped = np.clip(action, env.action_space.low, env.action_space.high)
                if not np.array_equal(clipped, action):
                    c.feed(clipped)
                obs, reward, terminated, truncated, _ = env.step(clipped)
                ret += reward
                steps += 1
                if terminated or truncated:
                    break
            ms = (time.perf_counter() - t0) * 1e3 / max(steps, 1)
            print(f"episode {ep}: {steps} steps, return {ret:.2f}, {ms:.3f} ms per step (env + round trip)")


if __name__ == "__main__":
    main()
