"""Training at tiny size: it runs, lowers the loss, resumes exactly, holds CDT's targets out, and
its export loads in the Rust runtime."""

import json
import os
import re
import subprocess

import numpy as np
import pytest
import torch
from cedm_export import train as train_module
from cedm_export.binning import dist_to_go_rows, edges_from_range
from cedm_export.data import save_dataset
from cedm_export.dmamba import selective_scan
from cedm_export.errors import CedmError
from cedm_export.train import Batches, TrainError, cdt_rows_fast, recipe, targets, train
from commands import exporter
from safetensors import safe_open
from safetensors.numpy import load_file

TINY = dict(hidden=16, layers=1, warmup=20, log_every=10, checkpoint_every=10, progress=False)


def dataset(path, n_episodes=16, seed=0):
    """Episodes whose actions are a fixed function of the observation, so there is something to
    learn, of different lengths and returns."""
    rng = np.random.default_rng(seed)
    obs, act, rew, term, tout = [], [], [], [], []
    w = rng.normal(0, 0.5, (11, 3))
    for e in range(n_episodes):
        n = 30 + 7 * e
        o = rng.normal(0, 1, (n, 11)).astype(np.float32) + np.arange(11, dtype=np.float32)
        obs.append(o)
        act.append(np.tanh((o - np.arange(11)) @ w).astype(np.float32))
        rew.append(rng.normal(1 + 0.1 * e, 0.3, n).astype(np.float32))
        t = np.zeros(n, np.uint8)
        u = np.zeros(n, np.uint8)
        (t if e % 2 else u)[-1] = 1
        term.append(t)
        tout.append(u)
    cat = np.concatenate
    save_dataset(
        path,
        cat(obs),
        cat(act),
        cat(rew),
        cat(term),
        cat(tout),
        metadata={"dataset": json.dumps({"env": "hopper", "level": "test", "generator": "test-gen 1"})},
    )
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return dataset(tmp_path_factory.mktemp("d") / "d.safetensors")


def weights(run):
    return torch.load(run / "checkpoint.pt", weights_only=False)["model"]


@pytest.mark.parametrize("arch", ["dt", "cedc", "dmamba"])
def test_resumed_run_ends_with_the_same_weights(tmp_path, data, arch):
    whole = train(arch, data, "hopper", tmp_path / "whole", steps=30, **TINY)
    train(arch, data, "hopper", tmp_path / "cut", steps=20, **TINY)
    cut = train(arch, data, "hopper", tmp_path / "cut", steps=30, resume=True, **TINY)
    a, b = weights(tmp_path / "whole"), weights(tmp_path / "cut")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert whole["final_loss"] == cut["final_loss"]
    log = [json.loads(x) for x in (tmp_path / "cut" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [10, 20, 30]
    assert set(log[0]) >= {"step", "loss", "lr", "seconds_per_step"}


def test_a_resume_with_another_recipe_is_refused(tmp_path, data):
    train("dt", data, "hopper", tmp_path / "r", steps=10, **TINY)
    with pytest.raises(TrainError, match="another run"):
        train("dt", data, "hopper", tmp_path / "r", steps=20, resume=True, **{**TINY, "hidden": 32})
    with pytest.raises(TrainError, match="--resume"):
        train("dt", data, "hopper", tmp_path / "r", steps=20, **TINY)


def test_a_resume_on_another_dataset_of_the_same_size_is_refused(tmp_path, data):
    train("dt", data, "hopper", tmp_path / "r", steps=10, **TINY)
    other = dataset(tmp_path / "other.safetensors", seed=1)  # same episodes, other numbers
    with pytest.raises(TrainError, match="dataset differ"):
        train("dt", other, "hopper", tmp_path / "r", steps=20, resume=True, **TINY)


@pytest.mark.parametrize(
    "flag, value",
    [("lr", float("nan")), ("lr", float("inf")), ("clip", 0.0), ("warmup", -1), ("dropout", 2.0)],
)
def test_a_bad_recipe_flag_is_named(tmp_path, data, flag, value):
    with pytest.raises(TrainError, match=re.escape(f"--{flag} {value}: give")):
        train("dt", data, "hopper", tmp_path / "r", steps=10, **{**TINY, flag: value})


def test_the_heldout_file_names_its_source_generator(tmp_path, data):
    train("dt", data, "hopper", tmp_path / "r", steps=10, **TINY)
    with safe_open(str(tmp_path / "r" / "heldout.safetensors"), "np") as f:
        meta = json.loads(f.metadata()["dataset"])
    assert meta["generator"] == "test-gen 1" and meta["level"] == "heldout"


def test_a_refused_run_leaves_no_empty_folder(tmp_path):
    bad = tmp_path / "bad.safetensors"
    dataset(bad)
    d = load_file(str(bad))
    d["rewards"][3] = np.nan
    save_dataset(bad, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    with pytest.raises(CedmError, match="'rewards' holds NaN"):
        train("dt", bad, "hopper", tmp_path / "run", steps=10, **TINY)
    assert not (tmp_path / "run").exists()


def test_training_lowers_the_loss(tmp_path, data):
    s = train("cedt", data, "hopper", tmp_path / "r", steps=300, lr=1e-3, **{**TINY, "log_every": 50})
    log = [json.loads(x)["loss"] for x in (tmp_path / "r" / "log.jsonl").read_text().splitlines()]
    assert log[-1] < 0.5 * log[0], log
    assert s["steps"] == 300 and s["final_loss"] == log[-1]


def test_cdt_targets_are_held_out(tmp_path, data):
    d = load_file(str(data))
    ends = np.nonzero(d["terminals"] | d["timeouts"])[0]
    starts = np.concatenate([[0], ends[:-1] + 1])
    returns = np.array([d["rewards"][s : e + 1].sum() for s, e in zip(starts, ends, strict=True)])
    best, mid = targets(returns)
    order = list(np.argsort(returns))
    assert best == order[::-1][:5] and best[0] == int(np.argmax(returns))
    n = len(order)
    assert mid == order[n // 2 - 2 : n // 2 + 3]
    s = train("dt", data, "hopper", tmp_path / "r", steps=10, export_out=tmp_path / "p.safetensors", **TINY)
    assert s["heldout_best"] == best and s["heldout_median"] == mid
    held = load_file(str(tmp_path / "r" / "heldout.safetensors"))
    want = np.concatenate([d["observations"][starts[i] : ends[i] + 1] for i in best + mid])
    np.testing.assert_array_equal(held["observations"], want)
    assert int((held["terminals"] | held["timeouts"]).sum()) == 10
    with safe_open(str(tmp_path / "p.safetensors"), "np") as f:
        cfg = json.loads(f.metadata()["config"])
        hf = f.get_tensor("cedm.heldout_features")
    assert [h["episode"] for h in cfg["heldout"]] == best + mid
    assert cfg["target_return"] == pytest.approx(returns[best[0]], rel=1e-6)  # DT: conditioned on the target
    # `--target best` and `--target heldout:0` are one target: the same return, to the last bit
    assert cfg["heldout"][0]["ret"] == cfg["target_return"] == s["target_return"]
    assert cfg["provenance"]["training"]["steps"] == 10
    e0 = best[0]
    np.testing.assert_array_equal(hf[0, : ends[e0] + 1 - starts[e0]], d["observations"][starts[e0] : ends[e0] + 1, 5])


def test_batches_pad_as_the_references(data):
    d = load_file(str(data))
    from cedm_export.data import episodes

    eps = episodes(d)
    cfg = {**recipe("cedt"), "hist_mode": "cdt", "context_len": 20}
    f = np.concatenate([d["observations"][s:e, 5] for s, e in eps])
    edges = edges_from_range(f.min(), f.max(), 30)
    b = Batches(d, eps, list(range(len(eps))), "cedt", cfg, 1000.0, 5, edges)
    states, actions, cond, ts, mask = b.sample(np.random.default_rng(1), 256)
    pad = mask == 0
    assert pad.any() and (~pad).any()
    mean, std = b.mean, b.std
    np.testing.assert_allclose(states[pad].numpy(), np.broadcast_to((0 - mean) / std, (int(pad.sum()), 11)), rtol=1e-6)
    assert (actions[pad] == -10).all() and (cond[pad] == 0).all() and (ts[pad] == 0).all()
    # padding is on the left only: once real, a row stays real
    m = mask.numpy()
    assert (np.diff(m, axis=1) >= 0).all()


def test_fast_rows_equal_the_reference_loop():
    rng = np.random.default_rng(3)
    x = rng.normal(0, 1, 200).astype(np.float32)
    edges = edges_from_range(x.min(), x.max(), 30)
    for mode in ("cdt", "normalized"):
        np.testing.assert_allclose(cdt_rows_fast(x, edges, mode), dist_to_go_rows(x, edges, mode), rtol=1e-12)


@pytest.mark.parametrize("mode", ["training", "fused"])
def test_training_scans_equal_the_sequential_one_with_their_gradients(mode):
    from cedm_export import fastscan

    if mode == "fused" and not fastscan.available():
        pytest.skip("no C compiler for the fused scan")
    g = torch.Generator().manual_seed(0)
    b, L, e, n = 3, 37, 24, 16
    x = torch.randn(b, L, e, generator=g)
    delta = torch.nn.functional.softplus(torch.randn(b, L, e, generator=g))
    A = -torch.exp(torch.randn(e, n, generator=g))
    B, C = torch.randn(b, L, n, generator=g), torch.randn(b, L, n, generator=g)
    D = torch.randn(e, generator=g)
    w = torch.randn(b, L, e, generator=g)
    out = {}
    for m in ("sequential", mode):
        vs = [v.clone().requires_grad_() for v in (x, delta, A, B, C, D)]
        y = selective_scan(*vs, m)
        (y * w).sum().backward()
        out[m] = [y] + [v.grad for v in vs]
    for name, ref, got in zip(["y", "x", "delta", "A", "B", "C", "D"], out["sequential"], out[mode], strict=True):
        err = ((ref - got).abs().max() / ref.abs().max()).item()
        assert err <= 1e-5, (name, err)


def gated_inputs(g, b=3, L=37, e=24, n=16):
    """The gated scan's inputs, delta_raw with values above softplus' threshold (20) and far
    below 0, z the second half of one (b, L, 2e) tensor as Mamba's chunk of in_proj is."""
    x = torch.randn(b, L, e, generator=g)
    r = torch.randn(b, L, e, generator=g) * 4
    flat = r.view(-1)
    flat[::7] = 20 + 5 * torch.rand(flat[::7].shape, generator=g)
    flat[1::11] = -30 * torch.rand(flat[1::11].shape, generator=g)
    A = -torch.exp(torch.randn(e, n, generator=g))
    B, C = torch.randn(b, L, n, generator=g), torch.randn(b, L, n, generator=g)
    D = torch.randn(e, generator=g)
    xz = 3 * torch.randn(b, L, 2 * e, generator=g)
    return [x, r, A, B, C, D, xz]


def test_the_gated_scan_equals_softplus_scan_and_gate_with_their_gradients():
    from cedm_export import fastscan

    if not fastscan.available():
        pytest.skip("no C compiler for the fused scan")
    F = torch.nn.functional
    g = torch.Generator().manual_seed(0)
    ins = gated_inputs(g)
    assert (ins[1] > 20).any() and (ins[1] < -20).any()
    w = torch.randn(ins[0].shape, generator=g)

    def ref(x, r, A, B, C, D, z):
        return selective_scan(x, F.softplus(r), A, B, C, D, "sequential") * F.silu(z)

    out = {}
    for name, f in (("ref", ref), ("gated", fastscan.scan_gated)):
        vs = [v.clone().requires_grad_() for v in ins]
        z = vs[-1].chunk(2, dim=-1)[1]  # strided rows, as in Mamba
        y = f(*vs[:-1], z)
        (y * w).sum().backward()
        out[name] = [y] + [v.grad for v in vs]
    names = ["out", "x", "delta_raw", "A", "B", "C", "D", "z"]
    # measured 4.2e-7 at most (D)
    for name, ref_v, got in zip(names, out["ref"], out["gated"], strict=True):
        if name == "z":  # xz's gradient: its first half (x's part) is zero in both
            ref_v, got = ref_v.chunk(2, dim=-1)[1], got.chunk(2, dim=-1)[1]
        err = ((ref_v - got).abs().max() / ref_v.abs().max()).item()
        assert err <= 2e-6, (name, err)


def test_the_fast_mamba_block_equals_the_reference_one():
    from cedm_export import dmamba, fastops, fastscan

    if not fastscan.available() or not fastops.available():
        pytest.skip("no C compiler for the fast kernels")
    torch.manual_seed(0)
    ref = dmamba.Mamba(32)
    with torch.no_grad():
        ref.dt_proj.bias.uniform_(-25, 25)  # softplus on both sides of its threshold
    fast = dmamba.Mamba(32, scan="fused")
    fast.load_state_dict(ref.state_dict())
    assert fastops.speed_up(fast, fastops.DropoutRng(0))
    assert fastops._gated_scan_ok(fast, torch.zeros(1))
    u = torch.randn(4, 30, 32)
    grads = []
    for m in (ref, fast):
        ui = u.clone().requires_grad_()
        y = m(ui)
        (y * torch.linspace(-1, 1, y.numel()).reshape(y.shape)).sum().backward()
        grads.append([y, ui.grad] + [p.grad for p in m.parameters()])
    for a, b in zip(*grads, strict=True):
        assert ((a - b).abs().max() / a.abs().max()).item() <= 2e-6


def test_bad_training_inputs_are_refused(tmp_path, data):
    with pytest.raises(TrainError, match="walker2d"):
        train("dt", data, "walker2d", tmp_path / "a", steps=1, **TINY)
    with pytest.raises(TrainError, match="--context-len"):
        train("dt", data, "hopper", tmp_path / "b", steps=1, **{**TINY, "context_len": 0})
    small = dataset(tmp_path / "small.safetensors", n_episodes=6)
    with pytest.raises(TrainError, match="at least 15"):
        train("dt", small, "hopper", tmp_path / "c", steps=1, **TINY)


@pytest.mark.parametrize("n", [11, 14, 15, 16])
def test_the_held_out_targets_are_ten_distinct_episodes_or_refused(n):
    """Below 15 episodes the 5 best and the 5 around the median overlap (at 11, heldout:3 was
    heldout:9): refused, not ten targets of which fewer are distinct."""
    returns = np.arange(n, dtype=float)[::-1].copy()
    if n < 15:
        with pytest.raises(TrainError, match=f"has {n} complete episodes.*at least 15"):
            targets(returns)
        return
    best, mid = targets(returns)
    assert len(set(best + mid)) == 10


def test_resume_refuses_a_missing_checkpoint_and_fewer_steps(tmp_path, data):
    with pytest.raises(TrainError, match="holds no checkpoint.pt"):
        train("dt", data, "hopper", tmp_path / "empty", steps=10, resume=True, **TINY)
    assert not (tmp_path / "empty").exists()  # refused before it made the folder
    train("dt", data, "hopper", tmp_path / "r", steps=20, **TINY)
    with pytest.raises(TrainError, match="step 20, past --steps 10"):
        train("dt", data, "hopper", tmp_path / "r", steps=10, resume=True, **TINY)


def test_export_reads_trains_own_checkpoint(tmp_path, data):
    from cedm_export.export import export

    train("dt", data, "hopper", tmp_path / "r", steps=10, **TINY)
    cfg = export("dt", tmp_path / "r" / "checkpoint.pt", data, "hopper", tmp_path / "p.safetensors")
    assert cfg["n_layer"] == 1 and cfg["hidden_size"] == 16


@pytest.mark.parametrize("key, at", [("observations", (100, 3)), ("actions", (200, 1)), ("rewards", (50,))])
def test_a_dataset_with_nan_or_inf_is_refused_before_training(tmp_path, data, key, at):
    """A NaN observation used to fail at step 1 naming a checkpoint that did not exist; a NaN
    action trained to the end with exit 0; an Inf reward wrote `Infinity` into summary.json."""
    d = load_file(str(data))
    d[key][at] = np.inf if key == "rewards" else np.nan
    bad = tmp_path / "bad.safetensors"
    save_dataset(bad, *(d[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts")))
    what = "Inf" if key == "rewards" else "NaN"
    with pytest.raises(CedmError, match=rf"'{key}' holds {what} at row {at[0]}\b.*fix or drop that episode"):
        train("dt", bad, "hopper", tmp_path / "r", steps=5, export_out=tmp_path / "p.safetensors", **TINY)
    assert not (tmp_path / "r" / "checkpoint.pt").exists() and not (tmp_path / "p.safetensors").exists()


def nan_loss_at(monkeypatch, at):
    """Make the training loss NaN from step `at` on."""
    calls = []

    def mse_loss(pred, target):
        calls.append(1)
        loss = torch.nn.functional.mse_loss(pred, target)
        return loss * float("nan") if len(calls) >= at else loss

    monkeypatch.setattr(train_module, "F", type("F", (), {"mse_loss": staticmethod(mse_loss)}))


def test_a_nan_loss_names_a_checkpoint_only_if_one_was_written(tmp_path, data, monkeypatch):
    nan_loss_at(monkeypatch, 1)
    with pytest.raises(TrainError) as e:
        train("dt", data, "hopper", tmp_path / "a", steps=30, **TINY)
    msg = str(e.value)
    assert "the loss became nan at step 1" in msg and "no checkpoint was written yet" in msg, msg
    assert "checkpoint.pt" not in msg and not (tmp_path / "a" / "checkpoint.pt").exists()
    nan_loss_at(monkeypatch, 15)  # TINY checkpoints every 10 steps
    with pytest.raises(TrainError) as e:
        train("dt", data, "hopper", tmp_path / "b", steps=30, **TINY)
    ckpt = tmp_path / "b" / "checkpoint.pt"
    assert f"at step 15; lower --lr or check the dataset (the last good checkpoint is {ckpt}, from step 10)" in str(
        e.value
    )
    assert torch.load(ckpt, weights_only=False)["step"] == 10


def test_cli_trains_and_the_runtime_loads_the_export(tmp_path, data):
    out = tmp_path / "p.safetensors"
    train = ["train", "--arch", "cedmamba", "--dataset", data, "--env", "hopper", "--out-dir", tmp_path / "r"]
    code, err = exporter(*train, "--steps", 10, "--hidden", 16, "--layers", 1, "--export", out, "--log-every", 5)
    assert code == 0, err
    assert out.exists()
    code, err = exporter(*train, "--steps", 10)
    assert code == 2 and "--resume" in err and "Traceback" not in err
    cedm = os.environ.get("CEDM_BIN")
    if cedm:
        ins = subprocess.run([cedm, "inspect", str(out), "--json"], capture_output=True, text=True)
        assert ins.returncode == 0, ins.stderr
        cfg = json.loads(ins.stdout)["config"]
        assert cfg["arch"] == "cedmamba" and cfg["provenance"]["training"]["steps"] == 10


def test_the_warm_up_starts_at_lr_over_warmup(tmp_path, data, monkeypatch):
    """Step s (from 0) of the linear warm-up trains at lr * (s + 1) / warmup: the first at
    lr / warmup, not at 0 (a step at lr 0 would be wasted)."""
    used = []
    real = train_module.gradient_step

    def record(model, opt, *args, **kwargs):
        used.append(opt.param_groups[0]["lr"])
        return real(model, opt, *args, **kwargs)

    monkeypatch.setattr(train_module, "gradient_step", record)
    train("dt", data, "hopper", tmp_path / "r", steps=3, lr=1e-3, **TINY)
    assert used == pytest.approx([1e-3 / 20, 2e-3 / 20, 3e-3 / 20], rel=1e-12)


def test_keep_targets_trains_on_every_episode_and_evaluates_the_same_targets(tmp_path, data):
    d = load_file(str(data))
    n = len(d["rewards"])
    held_out = train_module.prepare("dt", str(data), "hopper", {**recipe("dt"), "hidden": 16})
    kept = train_module.prepare("dt", str(data), "hopper", {**recipe("dt"), "hidden": 16, "keep_targets": True})
    # CDT's protocol trains on all but the 10 targets; keep_targets on every transition
    target_steps = sum(e - s for i, (s, e) in enumerate(held_out.eps) if i in held_out.best + held_out.mid)
    assert int(held_out.data.lens.sum()) == n - target_steps > 0
    assert int(kept.data.lens.sum()) == n
    assert (kept.best, kept.mid) == (held_out.best, held_out.mid)
    s = train("dt", data, "hopper", tmp_path / "r", steps=10, keep_targets=True, **TINY)
    assert s["recipe"]["keep_targets"] is True and s["heldout_best"] == held_out.best
    held = load_file(str(tmp_path / "r" / "heldout.safetensors"))
    assert int((held["terminals"] | held["timeouts"]).sum()) == 10


def test_a_checkpoint_from_before_keep_targets_resumes(tmp_path, data):
    train("dt", data, "hopper", tmp_path / "r", steps=10, **TINY)
    ck_path = tmp_path / "r" / "checkpoint.pt"
    ck = torch.load(ck_path, weights_only=False)
    del ck["cfg"]["keep_targets"]  # the recipe as checkpoints before the option wrote it
    torch.save(ck, ck_path)
    s = train("dt", data, "hopper", tmp_path / "r", steps=20, resume=True, **TINY)
    assert s["steps"] == 20
    # and one that kept the targets is another run
    with pytest.raises(TrainError, match="another run"):
        train("dt", data, "hopper", tmp_path / "r", steps=30, resume=True, keep_targets=True, **TINY)


def test_ctrl_c_during_train_names_the_step_and_the_checkpoint_to_resume(tmp_path, data):
    """SIGINT mid-run: one line (no traceback) with the step reached and the checkpoint's step,
    exit 130, and `--resume` goes on from that checkpoint."""
    import signal
    import sys
    import time

    run = tmp_path / "r"
    args = [sys.executable, "-m", "cedm_export", "train", "--arch", "dt", "--dataset", str(data), "--env", "hopper",
            "--out-dir", str(run), "--steps", "1000000", "--hidden", "16", "--layers", "1", "--warmup", "10",
            "--checkpoint-every", "5", "--log-every", "5"]  # fmt: skip
    # SIGINT at its default in the child whatever the caller's is (a shell's background job
    # starts with it ignored, and Python then installs no KeyboardInterrupt), and faulthandler on,
    # so that a child that does not stop can be made to print where it is
    p = subprocess.Popen(
        args,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONFAULTHANDLER": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 300
    while not (run / "checkpoint.pt").exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.2)
    assert p.poll() is None and (run / "checkpoint.pt").exists(), "train wrote no checkpoint in 300 s"
    time.sleep(0.5)
    with open(f"/proc/{p.pid}/status") as f:
        status = f.read()
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGABRT)  # faulthandler prints every thread's stack
        _, err = p.communicate(timeout=60)
        masks = [ln for ln in status.splitlines() if ln.startswith(("SigBlk", "SigIgn", "SigCgt"))]
        pytest.fail(f"train did not stop within 180 s of SIGINT ({masks}); its stderr:\n{err}")
    assert p.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    m = re.fullmatch(
        r"interrupted: training interrupted at step (\d+); (\S+) holds step (\d+): resume with --resume", err.strip()
    )
    assert m, err
    assert int(m[3]) <= int(m[1]) and int(m[3]) % 5 == 0 and m[2] == str(run / "checkpoint.pt")
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == int(m[3])
    s = train("dt", data, "hopper", run, steps=int(m[3]) + 5, resume=True, **{**TINY, "warmup": 10})
    assert s["steps"] == int(m[3]) + 5


def test_a_warm_up_longer_than_the_run_is_warned_of(tmp_path, data):
    code, err = exporter("train", "--arch", "dt", "--dataset", data, "--env", "hopper", "--out-dir", tmp_path / "r",
                         "--steps", "4", "--hidden", "16", "--layers", "1")  # fmt: skip
    assert code == 0, err
    assert "warning: --warmup 10000 is longer than --steps 4: the learning rate ends at 4e-08" in err
    code, err = exporter("train", "--arch", "dt", "--dataset", data, "--env", "hopper", "--out-dir", tmp_path / "q",
                         "--steps", "4", "--hidden", "16", "--layers", "1", "--warmup", "4")  # fmt: skip
    assert code == 0 and "warning" not in err, err


def test_a_train_config_is_the_runs_one_record_and_keywords_replace_its_fields(tmp_path, data):
    from dataclasses import asdict

    from cedm_export.train import TrainConfig

    conf = TrainConfig.of(steps=10, hidden=16, layers=1, warmup=20, log_every=10, checkpoint_every=10, progress=False)
    s = train("dt", data, "hopper", tmp_path / "a", conf)
    ck = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    assert ck["config"] == asdict(conf) and ck["cfg"] == conf.recipe() == s["recipe"]
    assert list(conf.recipe()) == [*recipe("dt"), "hist_mode"]  # the result lines' recipe, as before
    # keywords alone, or replacing a config's fields, make the same run
    t = train("dt", data, "hopper", tmp_path / "b", steps=10, **TINY)
    u = train("dt", data, "hopper", tmp_path / "c", TrainConfig.of(steps=99, **TINY), steps=10)
    assert s["final_loss"] == t["final_loss"] == u["final_loss"]
    with pytest.raises(TrainError, match="unknown training options: hiden"):
        TrainConfig.of(hiden=16)


def test_auto_precision_is_bf16_only_where_the_cpu_has_bf16_products(monkeypatch):
    """`--amp auto` trains in bf16 on a CPU whose oneDNN has bf16 products and in float32 on one
    without (an AVX2-only EPYC ran a DT step in 4.6 s under bf16 autocast); asked for, bf16 is
    used anyway, and `off` never."""
    from cedm_export import fastops
    from cedm_export.train import use_bf16

    for native in (True, False):
        monkeypatch.setattr(fastops, "ONEDNN_BF16", native)
        assert use_bf16("auto", "cpu") is native
        assert use_bf16("bf16", "cpu") is True
        assert use_bf16("off", "cpu") is False
        assert use_bf16("auto", "cuda") is False
