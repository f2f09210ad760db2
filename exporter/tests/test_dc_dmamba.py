"""DC and DMamba checkpoints written by independent code in the references' layout: a state_dict
built by name from random tensors, its actions computed by a functional forward written here
(not cedm_export's modules), exported with the CLI and replayed by the Rust `cedm replay`."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from cedm_export.data import save_dataset, synthetic_dataset
from commands import cedm_bin, export_args, exporter, replay_actions
from safetensors.numpy import save_file

S, A, H, L, K = 11, 3, 32, 2, 20


def rnd(g, *shape, scale=None):
    fan = shape[-1] if len(shape) > 1 else 1
    return torch.randn(*shape, generator=g) * (scale if scale is not None else fan**-0.5)


def common_sd(g, cond=1):
    sd = {
        "embed_timestep.weight": rnd(g, 1000, H, scale=1.0),
        "embed_return.weight": rnd(g, H, cond),
        "embed_return.bias": rnd(g, H, scale=0.1),
        "embed_state.weight": rnd(g, H, S),
        "embed_state.bias": rnd(g, H, scale=0.1),
        "embed_action.weight": rnd(g, H, A),
        "embed_action.bias": rnd(g, H, scale=0.1),
        "embed_ln.weight": 1 + rnd(g, H, scale=0.1),
        "embed_ln.bias": rnd(g, H, scale=0.1),
        "transformer.ln_f.weight": 1 + rnd(g, H, scale=0.1),
        "transformer.ln_f.bias": rnd(g, H, scale=0.1),
        "predict_action.0.weight": rnd(g, A, H),
        "predict_action.0.bias": rnd(g, A, scale=0.1),
    }
    return sd


def dc_sd(g):
    sd = common_sd(g)
    for i in range(L):
        p = f"transformer.h.{i}."
        for n in ("ln_1", "ln_2"):
            sd[p + n + ".weight"], sd[p + n + ".bias"] = 1 + rnd(g, H, scale=0.1), rnd(g, H, scale=0.1)
        for m in ("rtg", "obs", "act"):
            sd[p + f"conv.{m}_conv1d.weight"] = rnd(g, H, 1, 6)
            sd[p + f"conv.{m}_conv1d.bias"] = rnd(g, H, scale=0.1)
        sd[p + "mlp.0.weight"], sd[p + "mlp.0.bias"] = rnd(g, 4 * H, H), rnd(g, 4 * H, scale=0.1)
        sd[p + "mlp.2.weight"], sd[p + "mlp.2.bias"] = rnd(g, H, 4 * H), rnd(g, H, scale=0.1)
    return sd


def dmamba_sd(g):
    sd = common_sd(g)
    E, N, R = 2 * H, 16, 2
    for i in range(L):
        p = f"transformer.h.{i}."
        for n in ("norm_mamba", "ln_2"):
            sd[p + n + ".weight"], sd[p + n + ".bias"] = 1 + rnd(g, H, scale=0.1), rnd(g, H, scale=0.1)
        sd[p + "mamba.A_log"] = torch.log(torch.rand(E, N, generator=g) * 4 + 0.5)
        sd[p + "mamba.D"] = 1 + rnd(g, E, scale=0.2)
        sd[p + "mamba.in_proj.weight"] = rnd(g, 2 * E, H)
        sd[p + "mamba.conv1d.weight"], sd[p + "mamba.conv1d.bias"] = rnd(g, E, 1, 4), rnd(g, E, scale=0.1)
        sd[p + "mamba.x_proj.weight"] = rnd(g, R + 2 * N, E)
        sd[p + "mamba.dt_proj.weight"], sd[p + "mamba.dt_proj.bias"] = rnd(g, E, R), torch.full((E,), -3.0)
        sd[p + "mamba.out_proj.weight"] = rnd(g, H, E)
        sd[p + "mlp_channels.0.weight"], sd[p + "mlp_channels.0.bias"] = rnd(g, 4 * H, H), rnd(g, 4 * H, scale=0.1)
        sd[p + "mlp_channels.2.weight"], sd[p + "mlp_channels.2.bias"] = rnd(g, H, 4 * H), rnd(g, H, scale=0.1)
    return sd


def ln(sd, p, x):
    return F.layer_norm(x, (H,), sd[p + ".weight"], sd[p + ".bias"], 1e-5)


def tokens(sd, cond, states, actions, ts):
    te = sd["embed_timestep.weight"][ts]

    def lin(n, x):
        return F.linear(x, sd[n + ".weight"], sd[n + ".bias"])

    x = torch.stack(
        [lin("embed_return", cond) + te, lin("embed_state", states) + te, lin("embed_action", actions) + te], 1
    )
    return ln(sd, "embed_ln", x.reshape(-1, H))


def dc_forward(sd, x):
    for i in range(L):
        p = f"transformer.h.{i}."
        u = ln(sd, p + "ln_1", x).T[None]  # (1, H, T)
        mix = torch.zeros_like(x)
        for m, name in enumerate(("rtg", "obs", "act")):
            out = F.conv1d(
                F.pad(u, (5, 0)), sd[p + f"conv.{name}_conv1d.weight"], sd[p + f"conv.{name}_conv1d.bias"], groups=H
            )
            mix[m::3] = out[0].T[m::3]
        x = x + mix
        y = ln(sd, p + "ln_2", x)
        x = x + F.linear(
            F.gelu(F.linear(y, sd[p + "mlp.0.weight"], sd[p + "mlp.0.bias"])),
            sd[p + "mlp.2.weight"],
            sd[p + "mlp.2.bias"],
        )
    return x


def dmamba_forward(sd, x):
    T = x.shape[0]
    for i in range(L):
        p = f"transformer.h.{i}."
        u = ln(sd, p + "norm_mamba", x)
        xz = u @ sd[p + "mamba.in_proj.weight"].T
        E = xz.shape[1] // 2
        xs, z = xz[:, :E], xz[:, E:]
        xs = F.silu(
            F.conv1d(xs.T[None], sd[p + "mamba.conv1d.weight"], sd[p + "mamba.conv1d.bias"], padding=3, groups=E)[
                0, :, :T
            ].T
        )
        dbl = xs @ sd[p + "mamba.x_proj.weight"].T
        N = sd[p + "mamba.A_log"].shape[1]
        R = dbl.shape[1] - 2 * N
        delta = F.softplus(dbl[:, :R] @ sd[p + "mamba.dt_proj.weight"].T + sd[p + "mamba.dt_proj.bias"])
        Bm, Cm = dbl[:, R : R + N], dbl[:, R + N :]
        Am = -torch.exp(sd[p + "mamba.A_log"])
        h = torch.zeros(E, N)
        ys = []
        for t in range(T):
            h = torch.exp(delta[t][:, None] * Am) * h + delta[t][:, None] * Bm[t][None] * xs[t][:, None]
            ys.append(h @ Cm[t] + sd[p + "mamba.D"] * xs[t])
        y = torch.stack(ys) * F.silu(z)
        x = x + y @ sd[p + "mamba.out_proj.weight"].T
        v = ln(sd, p + "ln_2", x)
        x = x + F.linear(
            F.gelu(F.linear(v, sd[p + "mlp_channels.0.weight"], sd[p + "mlp_channels.0.bias"])),
            sd[p + "mlp_channels.2.weight"],
            sd[p + "mlp_channels.2.bias"],
        )
    return x


@torch.no_grad()
def own_actions(sd, backbone, obs, act, rew, mean, std, target=1800.0, scale=1000.0):
    states = (torch.from_numpy(obs) - torch.from_numpy(mean)) / torch.from_numpy(std)
    rtg = [np.float32(target / scale)]
    for t in range(len(rew) - 1):
        rtg.append(np.float32(rtg[-1] - np.float32(rew[t] / scale)))
    out = []
    for t in range(len(rew)):
        lo = max(0, t + 1 - K)
        pad = K - (t + 1 - lo)
        s = torch.cat([torch.zeros(pad, S), states[lo : t + 1]])
        a = torch.cat([torch.zeros(pad, A), torch.from_numpy(act[lo:t]), torch.zeros(1, A)])
        c = torch.cat([torch.zeros(pad, 1), torch.tensor(np.array(rtg[lo : t + 1]))[:, None]])
        ts = torch.cat([torch.zeros(pad, dtype=torch.long), torch.arange(lo, t + 1)])
        x = backbone(sd, tokens(sd, c, s, a, ts))
        x = ln(sd, "transformer.ln_f", x)
        out.append(torch.tanh(F.linear(x[-2], sd["predict_action.0.weight"], sd["predict_action.0.bias"])).numpy())
    return np.stack(out)


@pytest.mark.parametrize(
    "arch,make,backbone,wrap,tol",
    [
        ("dc", dc_sd, dc_forward, None, 1e-5),
        ("dmamba", dmamba_sd, dmamba_forward, "state_dict", 1e-4),
    ],
)
def test_independent_checkpoint_replayed_by_rust(tmp_path, arch, make, backbone, wrap, tol):
    cedm_bin()  # fails at once without CEDM_BIN
    g = torch.Generator().manual_seed(21)
    sd = make(g)
    ckpt = tmp_path / "ckpt.pt"
    torch.save({"epoch": 9, wrap: sd, "optimizer": {}} if wrap else sd, ckpt)
    d = synthetic_dataset("hopper", seed=4, n_episodes=2, ep_len=230)
    ds = tmp_path / "data.safetensors"
    save_dataset(ds, d["observations"], d["actions"], d["rewards"], d["terminals"], d["timeouts"])
    pol = tmp_path / "policy.safetensors"
    code, err = exporter(*export_args(arch, str(ckpt), str(ds), str(pol)), "--target-return", "1800")
    assert code == 0, err
    obs, act, rew = d["observations"][:225], d["actions"][:225], d["rewards"][:225]
    traj = tmp_path / "traj.safetensors"
    save_file(dict(observations=obs, actions=act, rewards=rew), str(traj))
    rust = replay_actions(pol, traj)
    mean, std = d["observations"].mean(axis=0), d["observations"].std(axis=0) + 1e-6
    ref = own_actions(sd, backbone, obs, act, rew, mean, std)
    worst = np.abs(rust - ref).max()
    print(f"independent {arch}: max |rust - torch| = {worst:.3e}")
    assert worst <= tol, worst
    assert ref.std() > 0.05
