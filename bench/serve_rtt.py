"""Round-trip latency of `cedm serve` over stdio, a unix socket and UDP on loopback, next to the
bare in-process step that `cedm run` measures. Usage:

    PYTHONPATH=exporter .venv/bin/python bench/serve_rtt.py --cedm target/release/cedm \
        --policy zoo/dt-hopper-demo.f16.safetensors --steps 2000
"""

import argparse
import json
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from cedm_export.client import Client


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(-(-q * len(xs) // 1)) - 1))]


def measure(c, steps, episode):
    info = c.hello()
    obs = [0.01 * i for i in range(info.state_dim)]
    rtt = []
    for t in range(steps):
        if t % episode == 0:
            c.reset()
        t0 = time.perf_counter_ns()
        c.step(obs, 1.0)
        rtt.append((time.perf_counter_ns() - t0) / 1e3)
    return {"p50_us": pct(rtt, 0.5), "p99_us": pct(rtt, 0.99), "p999_us": pct(rtt, 0.999), "max_us": max(rtt)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cedm", default="target/release/cedm")
    ap.add_argument("--policy", default="zoo/dt-hopper-demo.f16.safetensors")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--episode", type=int, default=200, help="steps per episode (the context fills at K)")
    a = ap.parse_args()
    out = {}
    with Client.stdio([a.cedm, "serve", "--policy", a.policy, "--stdio"]) as c:
        out["stdio"] = measure(c, a.steps, a.episode)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s.sock"
        p = subprocess.Popen([a.cedm, "serve", "--policy", a.policy, "--unix", str(path)], stderr=subprocess.PIPE)
        p.stderr.readline()
        try:
            with Client.unix(path) as c:
                out["unix"] = measure(c, a.steps, a.episode)
        finally:
            p.kill()
            p.wait()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.Popen([a.cedm, "serve", "--policy", a.policy, "--udp", f"127.0.0.1:{port}"], stderr=subprocess.PIPE)
    p.stderr.readline()
    try:
        with Client.udp(port) as c:
            out["udp"] = measure(c, a.steps, a.episode)
    finally:
        p.kill()
        p.wait()
    bare = json.loads(
        subprocess.run(
            [a.cedm, "run", "--policy", a.policy, "--episodes", "20", "--json"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )["step_latency"]
    out["bare_step (cedm run)"] = {k: bare[k] for k in ("p50_us", "p99_us", "p999_us", "max_us")}
    for k, v in out.items():
        print(
            f"{k:22s} p50 {v['p50_us']:8.1f} us  p99 {v['p99_us']:8.1f} us  "
            f"p99.9 {v['p999_us']:8.1f} us  max {v['max_us']:8.1f} us"
        )


if __name__ == "__main__":
    main()
