"""A checkpoint written by code independent of cedm_export, in the kzl/decision-transformer
layout, exported with the CLI and replayed by the Rust `cedm replay` (CEDM_BIN)."""

import math
import subprocess

import numpy as np
import torch
import torch.nn as nn
from cedm_export.data import save_dataset, synthetic_dataset
from commands import cedm_bin, export_args, exporter, replay_actions
from safetensors.numpy import save_file


class KzlStyleDT(nn.Module):
    """Written from the paper's description and the kzl layout, not from cedm_export.dt: one
    module tree whose state_dict has the kzl names, with its own forward (scaled dot product
    attention with a boolean causal-and-padding mask)."""

    def __init__(self, s, a, h, layers, cond_dim):
        super().__init__()
        self.h, self.layers = h, layers
        t = nn.Module()
        t.wte = nn.Embedding(1, h)
        t.h = nn.ModuleList()
        for _ in range(layers):
            b = nn.Module()
            b.ln_1, b.ln_2 = nn.LayerNorm(h), nn.LayerNorm(h)
            b.attn, b.mlp = nn.Module(), nn.Module()
            b.attn.c_attn = nn.Module()
            b.attn.c_attn.weight = nn.Parameter(torch.randn(h, 3 * h) / math.sqrt(h))
            b.attn.c_attn.bias = nn.Parameter(torch.randn(3 * h) * 0.1)
            b.attn.c_proj = nn.Module()
            b.attn.c_proj.weight = nn.Parameter(torch.randn(h, h) / math.sqrt(h))
            b.attn.c_proj.bias = nn.Parameter(torch.randn(h) * 0.1)
            b.attn.register_buffer("bias", torch.tril(torch.ones(1024, 1024, dtype=torch.uint8)).view(1, 1, 1024, 1024))
            b.attn.register_buffer("masked_bias", torch.tensor(-1e4))
            b.mlp.c_fc = nn.Module()
            b.mlp.c_fc.weight = nn.Parameter(torch.randn(h, 4 * h) / math.sqrt(h))
            b.mlp.c_fc.bias = nn.Parameter(torch.randn(4 * h) * 0.1)
            b.mlp.c_proj = nn.Module()
            b.mlp.c_proj.weight = nn.Parameter(torch.randn(4 * h, h) / math.sqrt(4 * h))
            b.mlp.c_proj.bias = nn.Parameter(torch.randn(h) * 0.1)
            t.h.append(b)
        t.ln_f = nn.LayerNorm(h)
        self.transformer = t
        self.embed_timestep = nn.Embedding(1000, h)
        self.embed_return = nn.Linear(cond_dim, h)
        self.embed_state = nn.Linear(s, h)
        self.embed_action = nn.Linear(a, h)
        self.embed_ln = nn.LayerNorm(h)
        self.predict_state = nn.Linear(h, s)
        self.predict_action = nn.Sequential(nn.Linear(h, a), nn.Tanh())
        self.predict_return = nn.Linear(h, 1)

    @torch.no_grad()
    def act(self, cond, states, actions, timesteps, n_real):
        """One window (K steps, left-padded), the newest state token's action."""
        te = self.embed_timestep(timesteps)
        tokens = torch.stack(
            [self.embed_return(cond) + te, self.embed_state(states) + te, self.embed_action(actions) + te], dim=1
        ).reshape(-1, self.h)
        x = self.embed_ln(tokens)
        T = x.shape[0]
        real = torch.zeros(T, dtype=torch.bool)
        real[T - 3 * n_real :] = True
        allowed = torch.tril(torch.ones(T, T, dtype=torch.bool)) & real[None, :]
        for b in self.transformer.h:
            y = b.ln_1(x)
            q, k, v = (y @ b.attn.c_attn.weight + b.attn.c_attn.bias).chunk(3, dim=-1)
            o = nn.functional.scaled_dot_product_attention(q[None], k[None], v[None], attn_mask=allowed[None])[0]
            x = x + o @ b.attn.c_proj.weight + b.attn.c_proj.bias
            y = b.ln_2(x)
            x = x + torch.relu(y @ b.mlp.c_fc.weight + b.mlp.c_fc.bias) @ b.mlp.c_proj.weight + b.mlp.c_proj.bias
        x = self.transformer.ln_f(x)
        return self.predict_action(x[-2])


def own_loop(model, obs, act, rew, mean, std, target, scale, K=20):
    """The evaluation loop, teacher-forced with the recorded actions."""
    T, S = obs.shape
    A = act.shape[1]
    states = (torch.from_numpy(obs) - torch.from_numpy(mean)) / torch.from_numpy(std)
    rtg = [np.float32(target / scale)]
    for t in range(T - 1):
        rtg.append(np.float32(rtg[-1] - np.float32(rew[t] / scale)))
    out = []
    for t in range(T):
        lo = max(0, t + 1 - K)
        n = t + 1 - lo
        pad = K - n
        s = torch.cat([torch.zeros(pad, S), states[lo : t + 1]])
        a = torch.cat([torch.zeros(pad, A), torch.from_numpy(act[lo:t]), torch.zeros(1, A)])
        c = torch.cat([torch.zeros(pad, 1), torch.tensor(np.array(rtg[lo : t + 1]))[:, None]])
        ts = torch.cat([torch.zeros(pad, dtype=torch.long), torch.arange(lo, t + 1)])
        out.append(model.act(c, s, a, ts, n).numpy())
    return np.stack(out)


def test_independent_checkpoint_exported_and_replayed_by_rust(tmp_path):
    cedm_bin()  # fails at once without CEDM_BIN
    torch.manual_seed(11)
    model = KzlStyleDT(11, 3, 64, 2, 1).eval()
    ckpt = tmp_path / "kzl_dt.pt"
    torch.save(model.state_dict(), ckpt)
    d = synthetic_dataset("hopper", seed=5, n_episodes=3, ep_len=240)
    ds = tmp_path / "data.safetensors"
    save_dataset(ds, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    pol = tmp_path / "policy.safetensors"
    code, err = exporter(*export_args("dt", str(ckpt), str(ds), str(pol)), "--target-return", "1800")
    assert code == 0, err
    obs, act, rew = d["observations"][:230], d["actions"][:230], d["rewards"][:230]
    traj = tmp_path / "traj.safetensors"
    save_file(dict(observations=obs, actions=act, rewards=rew), str(traj))
    rust = replay_actions(pol, traj)
    mean = obs_all_mean = d["observations"].mean(axis=0)
    std = d["observations"].std(axis=0) + 1e-6
    assert obs_all_mean.dtype == np.float32
    ref = own_loop(model, obs, act, rew, mean, std, 1800.0, 1000.0)
    assert rust.shape == ref.shape == (230, 3)
    worst = np.abs(rust - ref).max()
    print(f"independent kzl-style DT: max |rust - torch| = {worst:.3e}")
    assert worst <= 1e-5, worst
    assert np.abs(ref).std() > 0.05  # the actions are not degenerate


def test_replay_refuses_a_trajectory_of_the_wrong_env(tmp_path):
    cedm = cedm_bin()
    torch.manual_seed(0)
    ckpt = tmp_path / "c.pt"
    torch.save(KzlStyleDT(11, 3, 32, 1, 1).state_dict(), ckpt)
    d = synthetic_dataset("hopper", seed=5, n_episodes=2, ep_len=30)
    ds = tmp_path / "data.safetensors"
    save_dataset(ds, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    pol = tmp_path / "p.safetensors"
    code, err = exporter(*export_args("dt", str(ckpt), str(ds), str(pol)))
    assert code == 0, err
    traj = tmp_path / "t.safetensors"
    save_file(
        dict(
            observations=np.zeros((5, 17), np.float32),
            actions=np.zeros((5, 6), np.float32),
            rewards=np.zeros(5, np.float32),
        ),
        str(traj),
    )
    r = subprocess.run(
        [cedm, "replay", "--policy", str(pol), "--trajectory", str(traj)], capture_output=True, text=True
    )
    assert r.returncode != 0
    # the one wording of the dataset reader (deploy's files::Dataset): the file's width, then the policy's
    assert "holds 17-dim observations, but the policy has 11" in r.stderr and "panicked" not in r.stderr
