"""Round-trip latency of `cedm serve` over stdio, a unix socket and UDP on loopback, next to the
bare in-process step that `cedm run` measures. Usage:

    PYTHONPATH=exporter .venv/bin/python bench/serve_rtt.py --cedm target/release/cedm \
        --policy zoo/dt-hopper-demo.f16.safetensors --steps 2000

`--burst N` instead measures a UDP burst: N peers send a request at the same moment, each
round (a RESET, then STEPs), and the peers without a reply in `--wait` seconds are counted,
before and after one retry with the same request id. With `--stall` the server is stopped
(SIGSTOP) while the requests arrive and continued after, as a loaded machine deschedules it:
what its socket's receive buffer holds is then all that is answered.
"""

import argparse
import json
import os
import select
import signal
import socket
import struct
import subprocess
import tempfile
import time
from pathlib import Path

from cedm_export import client as cl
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


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def collect(socks, want, wait):
    """Read replies until each socket in `want` has the one with its id, or `wait` s pass."""
    missing, deadline = dict(want), time.monotonic() + wait
    while missing and (left := deadline - time.monotonic()) > 0:
        for s in select.select(list(missing), [], [], left)[0]:
            reply = s.recv(1 << 16)
            if cl.reply_id(reply) in (missing[s], 0):  # 0: a server from before request ids
                del missing[s]
    return missing


def burst(a):
    port = free_udp_port()
    p = subprocess.Popen([a.cedm, "serve", "--policy", a.policy, "--udp", f"127.0.0.1:{port}"], stderr=subprocess.PIPE)
    note = p.stderr.readline().decode().strip()
    while "listening" not in note:
        print(note)
        note = p.stderr.readline().decode().strip()
    socks = []
    try:
        for _ in range(a.burst):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.connect(("127.0.0.1", port))
            socks.append(s)
        step = cl.message(cl.STEP, struct.pack("<d11f", 0.0, *[0.01 * i for i in range(11)]))
        rounds = []
        for r in range(a.rounds):
            msg = cl.with_id(cl.message(cl.RESET) if r == 0 else step, r + 1)
            if a.stall:
                os.kill(p.pid, signal.SIGSTOP)
            for s in socks:  # all at once, then the replies
                s.send(msg)
            if a.stall:
                os.kill(p.pid, signal.SIGCONT)
            missing = collect(socks, {s: r + 1 for s in socks}, a.wait)
            timed_out = len(missing)
            for s in missing:  # one retry, the same id: the server answers it once
                s.send(msg)
            missing = collect(socks, missing, a.wait)
            rounds.append((timed_out, len(missing)))
    finally:
        for s in socks:
            s.close()
        p.kill()
        p.wait()
    stall = ", the server stopped while they arrive" if a.stall else ""
    print(f"udp burst of {a.burst} peers, {a.cedm}, wait {a.wait} s{stall}:")
    for r, (t, after) in enumerate(rounds):
        what = "RESET" if r == 0 else f"STEP {r}"
        print(f"  round {r} ({what}): {t} timed out; after one retry: {after}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cedm", default="target/release/cedm")
    ap.add_argument("--policy", default="zoo/dt-hopper-demo.f16.safetensors")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--episode", type=int, default=200, help="steps per episode (the context fills at K)")
    ap.add_argument("--burst", type=int, default=0, help="measure a UDP burst of this many peers instead")
    ap.add_argument("--rounds", type=int, default=5, help="burst rounds: a RESET, then STEPs")
    ap.add_argument("--wait", type=float, default=5.0, help="seconds a burst peer waits for its reply")
    ap.add_argument("--stall", action="store_true", help="stop the server while a burst arrives")
    a = ap.parse_args()
    if a.burst:
        burst(a)
        return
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
