"""`make bench-peers`: one policy step, context full, on one pinned core, in cedm and its peers.

For each kind (DT, DC, DMamba; K = 20, H = 128, 3 layers, random weights from the golden
helpers) the same weights are stepped in PyTorch eager (inference_mode, one thread), TorchScript
(traced), ONNX Runtime (one intra-op and one inter-op thread, all graph optimisations) and
`cedm bench`, in alternating rounds, all on one core. Writes a table to docs/benchmarks.md
(between the `peers:begin` / `peers:end` markers) and prints it.

    PYTHONPATH=exporter .venv/bin/python bench/peers.py [--core 1] [--rounds 3] [--steps 300]
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from cedm_export.cbuild import cpu_model
from cedm_export.data import save_dataset, synthetic_dataset
from cedm_export.envs import env_info
from cedm_export.export import export
from cedm_export.golden import build_model, randomise

ROOT = Path(__file__).resolve().parent.parent
KINDS = [("dt", "window"), ("dc", "window"), ("dc", "stream"), ("dmamba", "window")]


class Step(torch.nn.Module):
    """The reference forward on a full K-step window: the newest step's action."""

    def __init__(self, model, arch):
        super().__init__()
        self.model, self.dt = model, arch == "dt"
        if self.dt:
            self.register_buffer("mask", torch.ones((1, model.max_length), dtype=torch.long))

    def forward(self, states, actions, cond, timesteps):
        if self.dt:
            return self.model(states, actions, cond, timesteps, self.mask)[0, -1]
        return self.model(states, actions, cond, timesteps)[0, -1]


def time_calls(fn, steps):
    lat = np.empty(steps)
    for i in range(steps):
        t0 = time.perf_counter_ns()
        fn()
        lat[i] = (time.perf_counter_ns() - t0) / 1e3
    return lat


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--core", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--cedm", default=str(ROOT / "target/release/cedm"))
    ap.add_argument("--out", default=str(ROOT / "docs/benchmarks.md"))
    args = ap.parse_args()
    os.sched_setaffinity(0, {args.core})
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    import onnxruntime as ort

    work = Path(tempfile.mkdtemp(prefix="cedm-peers-"))
    env, K = "hopper", 20
    info = env_info(env)
    S, A = info["state_dim"], info["act_dim"]
    data = synthetic_dataset(env, 0, ep_len=300)
    ds = work / "dataset.safetensors"
    save_dataset(ds, data["observations"], data["actions"], data["rewards"], data["terminals"], data["timeouts"])
    g = torch.Generator().manual_seed(0)
    inputs = (
        torch.randn((1, K, S), generator=g),
        torch.randn((1, K, A), generator=g),
        torch.randn((1, K, 1), generator=g),
        torch.arange(100, 100 + K).reshape(1, K),
    )
    rows = []
    for arch, mode in KINDS:
        model = build_model(arch, env, 128, 3, 1, K, "relu", 30).eval()
        randomise(model, 3)
        ckpt = work / f"{arch}.pt"
        torch.save(model.state_dict(), ckpt)
        policy = work / f"{arch}.f32.policy.safetensors"
        if not policy.exists():
            export(arch, ckpt, ds, env, policy, dtype="f32", n_head=1, activation="relu", context_len=K, overwrite=True)
        step = Step(model, arch).eval()
        peers = {}
        if mode == "window":

            def eager(step=step):
                with torch.inference_mode():
                    step(*inputs)

            peers["pytorch"] = eager
            try:
                with torch.inference_mode():
                    ts = torch.jit.trace(step, inputs, check_trace=False)
                    ts = torch.jit.freeze(ts.eval())

                def script(ts=ts):
                    with torch.inference_mode():
                        ts(*inputs)

                peers["torchscript"] = script
            except Exception as e:  # noqa: BLE001 - a peer that cannot run is reported, not fatal
                print(f"{arch}: torchscript failed: {e}", file=sys.stderr)
            try:
                onnx_path = work / f"{arch}.onnx"
                with torch.no_grad():
                    torch.onnx.export(
                        step, inputs, str(onnx_path), dynamo=False, opset_version=17, input_names=["s", "a", "c", "t"]
                    )
                so = ort.SessionOptions()
                so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
                so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
                sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
                feed = {n: v.numpy() for n, v in zip(["s", "a", "c", "t"], inputs, strict=True)}
                peers["onnxruntime"] = lambda sess=sess, feed=feed: sess.run(None, feed)
            except Exception as e:  # noqa: BLE001
                print(f"{arch}: onnxruntime failed: {e}", file=sys.stderr)
        lat = {name: [] for name in ["cedm", *peers]}
        for _ in range(args.rounds):
            out = subprocess.run(
                [
                    "taskset",
                    "-c",
                    str(args.core),
                    args.cedm,
                    "bench",
                    "--policy",
                    str(policy),
                    "--mode",
                    mode,
                    "--steps",
                    str(args.steps),
                    "--json",
                ],
                check=True,
                capture_output=True,
                text=True,
            ).stdout
            res = json.loads(out)
            lat["cedm"].append(res)
            for name, fn in peers.items():
                time_calls(fn, max(10, args.steps // 10))  # warm-up
                lat[name].append(time_calls(fn, args.steps))
        c50 = float(np.median([r["p50_us"] for r in lat["cedm"]]))
        c99 = float(np.median([r["p99_us"] for r in lat["cedm"]]))
        row = dict(
            kind=arch,
            mode=mode,
            kernels=lat["cedm"][0]["kernels"],
            allocs=lat["cedm"][0]["allocations_per_step"],
            cedm=(c50, c99),
        )
        for name in peers:
            allv = np.concatenate(lat[name])
            row[name] = (float(np.percentile(allv, 50)), float(np.percentile(allv, 99)))
        rows.append(row)
        print(row, file=sys.stderr)
    # the streaming step computes the same action as the window: compare it with the window peers
    for r in rows:
        if r["mode"] == "stream":
            w = next(x for x in rows if x["kind"] == r["kind"] and x["mode"] == "window")
            r.update({p: w[p] for p in ("pytorch", "torchscript", "onnxruntime") if p in w})
    table = render(rows, args)
    print(table)
    out = Path(args.out)
    text = out.read_text() if out.exists() else ""  # a new file gets just the table
    begin, end = "<!-- peers:begin -->", "<!-- peers:end -->"
    if begin in text:
        text = re.sub(re.escape(begin) + ".*?" + re.escape(end), begin + "\n" + table + end, text, flags=re.S)
    else:
        text += "\n" + begin + "\n" + table + end + "\n"
    from cedm_export.files import write_text  # atomic: written whole, then renamed

    write_text(out, text)


def fmt(v):
    return f"{v:,.0f}" if v >= 100 else f"{v:.1f}"


def render(rows, args):
    peers = ["pytorch", "torchscript", "onnxruntime"]
    lines = [
        "## Policy step: cedm vs PyTorch, TorchScript, ONNX Runtime (`make bench-peers`)",
        "",
        f"CPU: {cpu_model()}, one core (`taskset -c {args.core}`), every peer single-threaded; "
        f"{time.strftime('%Y-%m-%d')}. Command: `make bench-peers` "
        f"(`bench/peers.py --core {args.core} --rounds {args.rounds} --steps {args.steps}`). "
        "K = 20, H = 128, 3 layers, context full, the same random f32 weights everywhere; "
        "p50 / p99 in microseconds over alternating rounds; ratio = peer p50 / cedm p50.",
        "",
        "| kind | mode | cedm (kernels) | PyTorch eager | TorchScript | ONNX Runtime | vs eager | vs ORT |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c50, c99 = r["cedm"]
        cells = []
        for p in peers:
            cells.append(f"{fmt(r[p][0])} / {fmt(r[p][1])}" if p in r else "–")

        def ratio(p, r=r, c50=c50):
            return f"{r[p][0] / c50:.2f}x" if p in r else "–"

        lines.append(
            f"| {r['kind']} | {r['mode']} | {fmt(c50)} / {fmt(c99)} ({r['kernels']}, "
            f"{r['allocs']:g} alloc/step) | {' | '.join(cells)} | {ratio('pytorch')} | "
            f"{ratio('onnxruntime')} |"
        )
    lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
