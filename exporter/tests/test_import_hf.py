"""`import-hf`: Hugging Face transformers' own `DecisionTransformerModel`, randomly initialised at
several sizes, saved with `save_pretrained`, imported with the CLI, and replayed by the Rust
`cedm replay` over a recorded episode against the model's own forward, evaluated as the HF
blog's loop does (the window left-padded with zeros, the padding masked by `attention_mask`)."""

import contextlib
import io
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
import transformers  # pinned in exporter/requirements.txt: a missing package fails here, never skips
from cedm_export.data import save_dataset, synthetic_dataset
from commands import cedm_bin, replay_actions
from safetensors import safe_open
from safetensors.numpy import save_file
from transformers import DecisionTransformerConfig, DecisionTransformerModel
from transformers.pytorch_utils import Conv1D


def exporter(*args):
    """`python -m cedm_export ARGS` in this process (one interpreter and torch start for the
    whole file, not one per call): (exit status, stderr)."""
    from cedm_export.__main__ import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([str(a) for a in args])
    return code, err.getvalue()


# what the measured differences were (see test_hf_model_replayed_by_rust), 6e-7 to 1.1e-6 relative to
# max(1, max |a|): a few times that
TOL = 3e-6


def hf_model(seed, hidden, layers, heads, activation, action_tanh, max_ep_len=500, **extra):
    """The real transformers module, with weights drawn at unit scale (the hub's init, std 0.02,
    makes every action nearly the same and would hide a wrong layer)."""
    torch.manual_seed(seed)
    cfg = DecisionTransformerConfig(
        state_dim=11,
        act_dim=3,
        hidden_size=hidden,
        n_layer=layers,
        n_head=heads,
        activation_function=activation,
        action_tanh=action_tanh,
        max_ep_len=max_ep_len,
        bos_token_id=None,
        eos_token_id=None,
        **extra,
    )
    m = DecisionTransformerModel(cfg)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, nn.Linear):
                mod.weight.normal_(0, 1 / math.sqrt(mod.in_features))
                mod.bias.normal_(0, 0.1)
            elif isinstance(mod, Conv1D):  # weight [in, out]
                mod.weight.normal_(0, 1 / math.sqrt(mod.weight.shape[0]))
                mod.bias.normal_(0, 0.1)
            elif isinstance(mod, nn.LayerNorm):
                mod.weight.normal_(1, 0.1)
                mod.bias.normal_(0, 0.1)
            elif isinstance(mod, nn.Embedding):
                mod.weight.normal_(0, 0.3)
    return m.eval()


@torch.no_grad()
def blog_loop(model, obs, act, rew, mean, std, target, scale, K):
    """The HF blog's evaluation loop (`get_action`), teacher-forced with the recorded actions."""
    S, A = model.config.state_dim, model.config.act_dim
    states = (torch.from_numpy(obs) - torch.from_numpy(mean)) / torch.from_numpy(std)
    returns = torch.tensor([[target / scale]], dtype=torch.float32)
    out = []
    for t in range(len(obs)):
        if t > 0:
            returns = torch.cat([returns, (returns[0, -1] - rew[t - 1] / scale).reshape(1, 1)], dim=1)
        s = states[: t + 1][-K:]
        a = torch.cat([torch.from_numpy(act[:t]), torch.zeros(1, A)])[-K:]
        r = returns[0, : t + 1][-K:, None]
        ts = torch.arange(t + 1)[-K:]
        pad = K - s.shape[0]
        mask = torch.cat([torch.zeros(pad), torch.ones(s.shape[0])]).long()[None]
        _, action_preds, _ = model(
            states=torch.cat([torch.zeros(pad, S), s])[None],
            actions=torch.cat([torch.zeros(pad, A), a])[None],
            rewards=None,
            returns_to_go=torch.cat([torch.zeros(pad, 1), r])[None],
            timesteps=torch.cat([torch.zeros(pad, dtype=torch.long), ts])[None],
            attention_mask=mask,
            return_dict=False,
        )
        out.append(action_preds[0, -1].numpy())
    return np.stack(out)


def episode(tmp_path, seed=5, steps=64):
    d = synthetic_dataset("hopper", seed=seed, n_episodes=3, ep_len=steps)
    ds = tmp_path / "data.safetensors"
    save_dataset(ds, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    obs, act, rew = d["observations"][:steps], d["actions"][:steps], d["rewards"][:steps]
    traj = tmp_path / "traj.safetensors"
    save_file(dict(observations=obs, actions=act, rewards=rew), str(traj))
    return d, ds, traj, (obs, act, rew)


CASES = [
    # hidden, layers, heads, activation, action_tanh, K, normalisation
    (64, 1, 1, "relu", True, 20, "files"),
    (128, 2, 4, "gelu_new", False, 20, "files"),
    (64, 4, 2, "gelu", True, 10, "dataset"),
    (128, 3, 2, "gelu_pytorch_tanh", True, 20, "files"),
]


@pytest.mark.parametrize("hidden,layers,heads,activation,tanh,K,norm", CASES)
def test_hf_model_replayed_by_rust(tmp_path, hidden, layers, heads, activation, tanh, K, norm):
    cedm_bin()
    model = hf_model(3 + layers, hidden, layers, heads, activation, tanh)
    folder = tmp_path / "hf"
    model.save_pretrained(folder)
    d, ds, traj, (obs, act, rew) = episode(tmp_path)
    # the blog's collator: mean and std + 1e-6 over the dataset's observations
    mean = d["observations"].mean(axis=0)
    std = d["observations"].std(axis=0) + 1e-6
    if norm == "files":
        np.save(tmp_path / "mean.npy", mean)
        (tmp_path / "std.json").write_text(json.dumps([float(v) for v in std]))
        flags = ["--state-mean", tmp_path / "mean.npy", "--state-std", tmp_path / "std.json"]
    else:
        flags = ["--dataset", ds]
    pol = tmp_path / "policy.safetensors"
    code, err = exporter(
        "import-hf", folder, "--env", "hopper", "--out", pol, "--context-len", K, "--target-return", 1800, *flags
    )
    assert code == 0, err
    rust = replay_actions(pol, traj)
    ref = blog_loop(model, obs, act, rew, mean, std, 1800.0, 1000.0, K)
    assert rust.shape == ref.shape == (len(obs), 3)
    worst = float(np.abs(rust - ref).max())
    big = float(np.abs(ref).max())
    print(
        f"HF DT h{hidden} L{layers} heads{heads} {activation} tanh={tanh} K={K}: "
        f"max |rust - HF| = {worst:.3e}, max |a| {big:.2f}"
    )
    assert worst <= TOL * max(1.0, big), (worst, big)
    assert ref.std() > 0.05  # the actions are not degenerate
    if not tanh:
        assert np.abs(ref).max() > 1.0  # and the head without tanh is seen leaving [-1, 1]


def test_inspect_shows_where_an_hf_policy_came_from(tmp_path):
    cedm = cedm_bin()
    hf_model(0, 64, 1, 2, "relu", True).save_pretrained(tmp_path / "hf")
    _, ds, _, _ = episode(tmp_path, steps=30)
    pol = tmp_path / "p.safetensors"
    code, err = exporter("import-hf", tmp_path / "hf", "--env", "hopper", "--out", pol, "--dataset", ds)
    assert code == 0, err
    with safe_open(str(pol), "np") as f:
        cfg = json.loads(f.metadata()["config"])
    metadata = (Path(__file__).resolve().parents[2] / "docs" / "format.md").read_text()
    metadata = metadata.split("## `__metadata__`", 1)[1].split("\n## ", 1)[0]
    fields = set(cfg) | set(cfg["provenance"])
    assert not [k for k in fields if f"`{k}`" not in metadata], "docs/format.md lacks a field an import writes"
    r = subprocess.run([cedm, "inspect", str(pol)], capture_output=True, text=True, check=True)
    assert f"imported from: Hugging Face transformers {transformers.__version__} DecisionTransformerModel" in r.stdout
    assert "wpe[0] folded into embed_ln.bias" in r.stdout
    assert f"normalisation: dataset {ds}: mean and std + 1e-6" in r.stdout
    assert "conditioning: return-to-go, target 3600, scale 1000" in r.stdout  # the blog's hopper defaults
    assert "heads=2" in r.stdout and "activation=relu" in r.stdout


def refused(*args):
    code, err = exporter(*args)
    assert code == 2, err
    assert "Traceback" not in err
    return err


def test_import_hf_refuses_bad_input(tmp_path):
    folder = tmp_path / "hf"
    hf_model(1, 64, 2, 2, "relu", True).save_pretrained(folder)
    _, ds, _, _ = episode(tmp_path, steps=30)
    out = tmp_path / "p.safetensors"
    base = ["--out", out]
    assert "not a folder" in refused("import-hf", tmp_path / "none", "--env", "hopper", *base, "--dataset", ds)
    # normalisation missing
    err = refused("import-hf", folder, "--env", "hopper", *base)
    assert "--dataset" in err and "--state-mean" in err
    # an env whose dims disagree
    assert "check --env" in refused("import-hf", folder, "--env", "halfcheetah", *base, "--dataset", ds)
    cfg_path = folder / "config.json"
    cfg = json.loads(cfg_path.read_text())
    # config and shapes that contradict each other name the field
    for key, value in (("n_layer", 3), ("hidden_size", 128), ("max_ep_len", 999)):
        cfg_path.write_text(json.dumps({**cfg, key: value}))
        err = refused("import-hf", folder, "--env", "hopper", *base, "--dataset", ds)
        assert f"config.json says {key} = {value}" in err, err
    for key, value, words in (
        ("activation_function", "silu", "activation_function 'silu'"),
        ("scale_attn_by_inverse_layer_idx", True, "scale_attn_by_inverse_layer_idx"),
        ("layer_norm_epsilon", 1e-6, "layer_norm_epsilon"),
        ("n_head", 3, "n_head 3 does not divide"),
    ):
        cfg_path.write_text(json.dumps({**cfg, key: value}))
        assert words in refused("import-hf", folder, "--env", "hopper", *base, "--dataset", ds)
    # a folder that is not a DT
    cfg_path.write_text(json.dumps({**cfg, "model_type": "gpt2"}))
    assert "not a Hugging Face DecisionTransformerModel" in refused(
        "import-hf", folder, "--env", "hopper", *base, "--dataset", ds
    )
    assert not out.exists()
