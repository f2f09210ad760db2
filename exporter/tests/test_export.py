"""Export round trips and refusals."""

import json

import numpy as np
import pytest
import torch
from cedm_export.binning import dist_to_go_rows, edges_from_range
from cedm_export.data import save_dataset, synthetic_dataset
from cedm_export.dt import DecisionTransformer
from cedm_export.errors import CedmError
from cedm_export.export import export
from safetensors import safe_open
from safetensors.numpy import load_file


def expected_keys(n_layer):
    """Parameter names of a DT/CEDT state_dict (buffers excluded), in registration order: written
    out by hand from the reference (kzl trajectory_gpt2), independent of the module the exporter
    now takes its expected names from."""
    keys = ["transformer.wte.weight"]
    for i in range(n_layer):
        p = f"transformer.h.{i}."
        keys += [
            p + n
            for n in (
                "ln_1.weight",
                "ln_1.bias",
                "attn.c_attn.weight",
                "attn.c_attn.bias",
                "attn.c_proj.weight",
                "attn.c_proj.bias",
                "ln_2.weight",
                "ln_2.bias",
                "mlp.c_fc.weight",
                "mlp.c_fc.bias",
                "mlp.c_proj.weight",
                "mlp.c_proj.bias",
            )
        ]
    keys += [
        "transformer.ln_f.weight",
        "transformer.ln_f.bias",
        "embed_timestep.weight",
        "embed_return.weight",
        "embed_return.bias",
        "embed_state.weight",
        "embed_state.bias",
        "embed_action.weight",
        "embed_action.bias",
        "embed_ln.weight",
        "embed_ln.bias",
        "predict_state.weight",
        "predict_state.bias",
        "predict_action.0.weight",
        "predict_action.0.bias",
        "predict_return.weight",
        "predict_return.bias",
    ]
    return keys


@pytest.fixture
def dataset(tmp_path):
    d = synthetic_dataset("hopper", seed=1, n_episodes=4, ep_len=50)
    p = tmp_path / "data.safetensors"
    save_dataset(p, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    return p, d


def checkpoint(tmp_path, cond_dim=1, wrap=None, hidden=32, edit=None):
    m = DecisionTransformer(11, 3, hidden, 2, 1, 4 * hidden, "relu", 20, 1000, cond_dim)
    sd = m.state_dict()
    if edit:
        edit(sd)
    obj = {wrap: sd, "epoch": 3} if wrap else sd
    p = tmp_path / "ckpt.pt"
    torch.save(obj, p)
    return p, m


def meta(path):
    with safe_open(str(path), "np") as f:
        return f.metadata()


@pytest.mark.parametrize("wrap", [None, "state_dict", "model_state"])
def test_dt_round_trip_keeps_reference_names_and_values(tmp_path, dataset, wrap):
    ds, d = dataset
    ckpt, m = checkpoint(tmp_path, wrap=wrap)
    out = tmp_path / "p.safetensors"
    export("dt", ckpt, ds, "hopper", out)
    t = load_file(str(out))
    weights = {k for k in t if not k.startswith("cedm.")}
    assert weights == set(expected_keys(2))  # buffers attn.bias / masked_bias skipped
    for k in weights:
        np.testing.assert_array_equal(t[k], m.state_dict()[k].numpy())
    obs = d["observations"]
    np.testing.assert_array_equal(t["cedm.state_mean"], obs.mean(axis=0))
    np.testing.assert_array_equal(t["cedm.state_std"], obs.std(axis=0) + 1e-6)
    md = meta(out)
    assert md["format_version"] == "1"
    cfg = json.loads(md["config"])
    assert cfg["arch"] == "dt" and cfg["conditioning"] == "return_to_go"
    assert (cfg["hidden_size"], cfg["n_layer"], cfg["n_inner"], cfg["context_len"]) == (32, 2, 128, 20)
    assert cfg["target_return"] == 3600.0 and cfg["return_scale"] == 1000.0


def test_cedt_stores_bins_and_cdt_target_rows(tmp_path, dataset):
    ds, d = dataset
    ckpt, _ = checkpoint(tmp_path, cond_dim=30)
    out = tmp_path / "p.safetensors"
    export("cedt", ckpt, ds, "hopper", out, dtype="f16")
    t = load_file(str(out))
    assert t["embed_state.weight"].dtype == np.float16
    assert t["cedm.bin_edges"].dtype == np.float64 and t["cedm.bin_edges"].shape == (31,)
    x = d["observations"][:, 5]
    assert t["cedm.bin_edges"][0] == float(x.min()) and t["cedm.bin_edges"][-1] == float(x.max())
    cfg = json.loads(meta(out)["config"])
    returns = [d["rewards"][i * 50 : (i + 1) * 50].sum() for i in range(4)]
    assert cfg["target_episode"] == int(np.argmax(returns))
    rows = t["cedm.target_rows"]
    assert rows.shape == (50, 30)
    sums = rows.sum(axis=1)
    np.testing.assert_allclose(sums, [1.0] + list(range(49, 0, -1)), rtol=1e-6)


def test_reference_dist_to_go_quirk_and_edges():
    x = np.array([0.1, 0.5, 0.9, 0.5, 0.2, 0.7], np.float32)
    edges = edges_from_range(x.min(), x.max(), 4)
    assert edges.dtype == np.float64 and edges[-1] == float(np.float32(0.9))
    step = (float(np.float32(0.9)) - float(np.float32(0.1))) / 4
    assert edges[2] == 2 * step + float(np.float32(0.1))
    np.testing.assert_array_equal(dist_to_go_rows(x, edges).sum(axis=1), [1, 5, 4, 3, 2, 1])
    np.testing.assert_allclose(dist_to_go_rows(x, edges, "normalized").sum(axis=1), 1.0)


def refuse(capsys, fn, *needles):
    with pytest.raises(CedmError) as e:
        fn()
    msg = str(e.value)
    for n in needles:
        assert n in msg, msg
    return msg


def test_refuses_missing_and_misshapen_tensors(tmp_path, dataset):
    ds, _ = dataset
    out = tmp_path / "p.safetensors"
    ckpt, _ = checkpoint(tmp_path, edit=lambda sd: sd.pop("transformer.h.1.mlp.c_fc.bias"))
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out), "transformer.h.1.mlp.c_fc.bias")
    ckpt, _ = checkpoint(tmp_path, edit=lambda sd: sd.__setitem__("embed_ln.bias", torch.zeros(7)))
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out), "embed_ln.bias", "[7]", "[32]")
    ckpt, _ = checkpoint(tmp_path, edit=lambda sd: sd.__setitem__("encoder.wpe.weight", torch.zeros(4, 32)))
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out), "encoder.wpe.weight")
    assert not out.exists()


def test_refuses_nan_wrong_arch_wrong_env_and_overwrite(tmp_path, dataset):
    ds, _ = dataset
    out = tmp_path / "p.safetensors"

    def nan(sd):
        sd["embed_state.weight"][0, 0] = float("nan")

    ckpt, _ = checkpoint(tmp_path, edit=nan)
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out), "embed_state.weight", "NaN")
    ckpt, _ = checkpoint(tmp_path)
    refuse(None, lambda: export("cedt", ckpt, ds, "hopper", out), "embed_return", "--n-bins")
    refuse(None, lambda: export("dt", ckpt, ds, "walker2d", out), "--env")
    export("dt", ckpt, ds, "hopper", out)
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out), "--force")
    export("dt", ckpt, ds, "hopper", out, overwrite=True)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    refuse(None, lambda: export("dt", tmp_path / "junk.pt", ds, "hopper", out, overwrite=True), "cannot load")


@pytest.mark.parametrize(
    "key, at, value, says",
    [
        ("observations", (100, 3), float("nan"), "'observations' holds NaN at row 100 (column 3), in episode 2"),
        ("rewards", (7,), float("inf"), "'rewards' holds Inf at row 7, in episode 0"),
        ("actions", (60, 1), float("nan"), "'actions' holds NaN at row 60 (column 1), in episode 1"),
        ("next_observations", (199, 0), -float("inf"), "'next_observations' holds -Inf at row 199 (column 0)"),
    ],
)
def test_refuses_a_dataset_with_nan_or_inf(tmp_path, dataset, key, at, value, says):
    """A NaN or Inf in the data is named with its key and row, not written into the policy (where
    the runtime blamed the checkpoint for a NaN mean, or the config held `Infinity`)."""
    _, d = dataset
    d = {k: v.copy() for k, v in d.items()}
    d["next_observations"] = np.roll(d["observations"], -1, axis=0)
    d[key][at] = value
    ds = tmp_path / "bad.safetensors"
    cols = [d[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts")]
    save_dataset(ds, *cols, extra={"next_observations": d["next_observations"]})
    ckpt, _ = checkpoint(tmp_path, cond_dim=30)
    out = tmp_path / "p.safetensors"
    refuse(None, lambda: export("cedt", ckpt, ds, "hopper", out), f"dataset {ds}: {says}", "fix or drop that episode")
    assert not out.exists()


def test_refuses_a_number_json_cannot_hold(tmp_path, dataset):
    ds, _ = dataset
    ckpt, _ = checkpoint(tmp_path)
    out = tmp_path / "p.safetensors"
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out, target_return=float("inf")), "--target-return inf")
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out, return_scale=float("inf")), "--return-scale inf")
    nan_loss = dict(steps=1, final_loss=float("nan"))  # any non-finite number: refused, not written as NaN
    refuse(None, lambda: export("dt", ckpt, ds, "hopper", out, training=nan_loss), "'provenance.training.final_loss'")
    assert not out.exists()
