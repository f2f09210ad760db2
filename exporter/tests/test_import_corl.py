"""`import-corl`: a CORL-layout DT (examples/imported/corl_dt.py, written from CORL's
`algorithms/offline/dt.py`), randomly initialised at several sizes, saved as CORL saves it
(`dt_checkpoint.pt` beside `config.yaml`), imported with the CLI, and replayed by the Rust
`cedm replay` over a recorded episode against its own forward, evaluated as CORL's
`eval_rollout` does (a growing window, no padding; its wrapper's normalisation and reward scale)."""

import contextlib
import importlib.util
import io
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
import yaml
from cedm_export.data import save_dataset, synthetic_dataset
from commands import cedm_bin, replay_actions
from safetensors import safe_open
from safetensors.numpy import save_file

_spec = importlib.util.spec_from_file_location(
    "corl_dt", Path(__file__).resolve().parents[2] / "examples" / "imported" / "corl_dt.py"
)
corl_dt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(corl_dt)


def exporter(*args):
    """`python -m cedm_export ARGS` in this process (one interpreter and torch start for the
    whole file, not one per call): (exit status, stderr)."""
    from cedm_export.__main__ import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([str(a) for a in args])
    return code, err.getvalue()


# what the measured differences were (see test_corl_model_replayed_by_rust): a few times that
TOL = 3e-6


def corl_model(seed, hidden, layers, heads, seq_len, max_action, episode_len=300):
    """CORL's module with weights drawn at unit scale (its own init, std 0.02, makes the actions
    nearly constant and would hide a wrong layer)."""
    torch.manual_seed(seed)
    m = corl_dt.DecisionTransformer(11, 3, seq_len, episode_len, hidden, layers, heads, max_action=max_action)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, nn.Linear):  # out_proj too
                mod.weight.normal_(0, 1 / math.sqrt(mod.in_features))
                mod.bias.normal_(0, 0.1)
            elif isinstance(mod, nn.MultiheadAttention):
                mod.in_proj_weight.normal_(0, 1 / math.sqrt(hidden))
                mod.in_proj_bias.normal_(0, 0.1)
            elif isinstance(mod, nn.LayerNorm):
                mod.weight.normal_(1, 0.1)
                mod.bias.normal_(0, 0.1)
            elif isinstance(mod, nn.Embedding):
                mod.weight.normal_(0, 0.3)
    return m.eval()


def save_corl(model, folder, mean, std, cfg):
    """As CORL's train(): the checkpoint dict with numpy normalisation, and the pyrallis config."""
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"model_state": model.state_dict(), "state_mean": mean[None], "state_std": std[None]},
        folder / "dt_checkpoint.pt",
    )
    if cfg is not None:
        (folder / "config.yaml").write_text(yaml.safe_dump(cfg))
    return folder / "dt_checkpoint.pt"


def train_config(model, heads, env_name="hopper-medium-v2", target_returns=(3600.0, 1800.0)):
    return dict(
        project="CORL",
        group="DT-D4RL",
        name="DT",
        embedding_dim=model.embedding_dim,
        num_layers=len(model.blocks),
        num_heads=heads,
        seq_len=model.seq_len,
        episode_len=model.episode_len,
        attention_dropout=0.1,
        residual_dropout=0.1,
        embedding_dropout=0.1,
        max_action=float(model.max_action),
        env_name=env_name,
        learning_rate=1e-4,
        betas=[0.9, 0.999],
        weight_decay=1e-4,
        clip_grad=0.25,
        batch_size=64,
        update_steps=100000,
        warmup_steps=10000,
        reward_scale=0.001,
        target_returns=list(target_returns),
        eval_episodes=100,
        eval_every=10000,
        checkpoints_path=None,
        deterministic_torch=False,
        train_seed=10,
        eval_seed=42,
        device="cpu",
    )


@torch.no_grad()
def corl_loop(model, obs, act, rew, mean, std, target, reward_scale):
    """CORL's eval_rollout, teacher-forced with the recorded actions: its wrapper normalises in
    float64 and scales each reward, the model sees `[:step + 1][-seq_len:]`."""
    T = len(obs)
    states = torch.zeros(1, T + 1, model.state_dim)
    actions = torch.zeros(1, T, model.action_dim)
    returns = torch.zeros(1, T + 1)
    time_steps = torch.arange(T).view(1, -1)
    norm = (obs.astype(np.float64) - mean) / std
    returns[:, 0] = torch.as_tensor(target * reward_scale)
    out = []
    for step in range(T):
        states[:, step] = torch.as_tensor(norm[step])
        out.append(corl_dt.window_action(model, states, actions, returns, time_steps, step).numpy())
        actions[:, step] = torch.as_tensor(act[step])
        returns[:, step + 1] = torch.as_tensor(returns[:, step] - float(rew[step]) * reward_scale)
    return np.stack(out)


def episode(tmp_path, steps=64):
    d = synthetic_dataset("hopper", seed=7, n_episodes=3, ep_len=steps)
    ds = tmp_path / "data.safetensors"
    save_dataset(ds, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    obs, act, rew = d["observations"][:steps], d["actions"][:steps], d["rewards"][:steps]
    traj = tmp_path / "traj.safetensors"
    save_file(dict(observations=obs, actions=act, rewards=rew), str(traj))
    mean = d["observations"].mean(axis=0)
    std = d["observations"].std(axis=0) + 1e-6
    return d, ds, traj, (obs, act, rew), mean, std


CASES = [
    # hidden, layers, heads, seq_len, max_action, with config.yaml
    (64, 1, 1, 20, 1.0, True),
    (128, 2, 4, 10, 2.5, True),
    (64, 4, 2, 20, 0.5, True),
    (128, 3, 2, 20, 1.0, False),
]


@pytest.mark.parametrize("hidden,layers,heads,seq_len,max_action,with_config", CASES)
def test_corl_model_replayed_by_rust(tmp_path, hidden, layers, heads, seq_len, max_action, with_config):
    cedm_bin()
    model = corl_model(layers, hidden, layers, heads, seq_len, max_action)
    d, ds, traj, (obs, act, rew), mean, std = episode(tmp_path)
    cfg = train_config(model, heads) if with_config else None
    ckpt = save_corl(model, tmp_path / "run", mean, std, cfg)
    pol = tmp_path / "policy.safetensors"
    flags = [] if with_config else ["--num-heads", heads]
    code, err = exporter("import-corl", ckpt, "--env", "hopper", "--out", pol, *flags)
    assert code == 0, err
    rust = replay_actions(pol, traj)
    ref = corl_loop(model, obs, act, rew, mean, std, 3600.0, 0.001)
    assert rust.shape == ref.shape == (len(obs), 3)
    worst = float(np.abs(rust - ref).max())
    print(
        f"CORL DT h{hidden} L{layers} heads{heads} K={seq_len} max_action {max_action}: max |rust - CORL| = {worst:.3e}"
    )
    assert worst <= TOL * max_action, worst
    assert ref.std() > 0.05 * max_action  # the actions are not degenerate
    assert np.abs(ref).max() > 0.5 * max_action  # and use the scaled range


def test_inspect_shows_where_a_corl_policy_came_from(tmp_path):
    cedm = cedm_bin()
    model = corl_model(0, 64, 1, 2, 20, 2.0)
    _, ds, _, _, mean, std = episode(tmp_path, steps=30)
    ckpt = save_corl(model, tmp_path / "run", mean, std, train_config(model, 2))
    pol = tmp_path / "p.safetensors"
    code, err = exporter("import-corl", ckpt, "--env", "hopper", "--out", pol, "--dataset", ds)
    assert code == 0, err
    with safe_open(str(pol), "np") as f:
        cfg = json.loads(f.metadata()["config"])
    metadata = (Path(__file__).resolve().parents[2] / "docs" / "format.md").read_text()
    metadata = metadata.split("## `__metadata__`", 1)[1].split("\n## ", 1)[0]
    fields = set(cfg) | set(cfg["provenance"])
    assert not [k for k in fields if f"`{k}`" not in metadata], "docs/format.md lacks a field an import writes"
    r = subprocess.run([cedm, "inspect", str(pol)], capture_output=True, text=True, check=True)
    assert "imported from: CORL dt.py DecisionTransformer" in r.stdout
    assert "reward_scale 0.001, max_action 2" in r.stdout
    assert f"normalisation: checkpoint {ckpt}: its state_mean and state_std" in r.stdout
    assert "action head: tanh on, times max_action 2" in r.stdout
    assert "activation=gelu\n" in r.stdout and "heads=2" in r.stdout and "K=20" in r.stdout
    assert "conditioning: return-to-go, target 3600, scale 1000" in r.stdout


def refused(*args):
    code, err = exporter(*args)
    assert code == 2, err
    assert "Traceback" not in err
    return err


def test_import_corl_refuses_bad_input(tmp_path):
    model = corl_model(1, 64, 2, 2, 10, 1.0)
    _, ds, _, _, mean, std = episode(tmp_path, steps=30)
    cfg = train_config(model, 2)
    ckpt = save_corl(model, tmp_path / "run", mean, std, cfg)
    out = tmp_path / "p.safetensors"
    base = ["--env", "hopper", "--out", out]
    assert "check --env" in refused("import-corl", ckpt, "--env", "walker2d", "--out", out)
    # a plain state_dict is not CORL's checkpoint
    torch.save(model.state_dict(), tmp_path / "sd.pt")
    assert "no 'model_state'" in refused("import-corl", tmp_path / "sd.pt", *base)
    # the normalisation missing
    torch.save({"model_state": model.state_dict(), "state_mean": mean[None]}, tmp_path / "nostd.pt")
    assert "no 'state_std'" in refused(
        "import-corl", tmp_path / "nostd.pt", *base, "--config", ckpt.with_name("config.yaml")
    )
    # config and shapes that contradict each other name the field
    for key, value in (("seq_len", 20), ("embedding_dim", 128), ("num_layers", 3), ("episode_len", 1000)):
        ckpt.with_name("config.yaml").write_text(yaml.safe_dump({**cfg, key: value}))
        assert f"{key} = {value} but the checkpoint's shapes give" in refused("import-corl", ckpt, *base)
    ckpt.with_name("config.yaml").write_text(yaml.safe_dump({**cfg, "env_name": "halfcheetah-medium-v2"}))
    assert "env_name 'halfcheetah-medium-v2' is not hopper" in refused("import-corl", ckpt, *base)
    ckpt.with_name("config.yaml").write_text(yaml.safe_dump(cfg))
    assert "contradicts" in refused("import-corl", ckpt, *base, "--num-heads", 4)
    # without config.yaml, the heads must be given
    ckpt.with_name("config.yaml").unlink()
    assert "give --num-heads" in refused("import-corl", ckpt, *base)
    assert "does not divide" in refused("import-corl", ckpt, *base, "--num-heads", 3)
    assert not out.exists()
