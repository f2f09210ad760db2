"""Decision Mamba (Ota 2024, Toshihiro-Ota/decision-mamba gym/, model_type 'dmamba') and
CEDMamba, its histogram-conditioned variant (embed_return = Linear(B, H)).

Blocks: x + Mamba(LayerNorm(x)), then x + MLP(LN_2(x)) with exact GELU. Mamba is mamba-ssm
1.2's block with its defaults (d_state 16, d_conv 4, expand 2, dt_rank ceil(H/16), no bias on
in/out projections), computed with the sequential selective scan from a zero state (the CPU
reference math; the CUDA kernel agrees to ~1e-6 relative). Like DC there is no mask: the padded
window is recomputed from scratch at every step."""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .dc import Backbone, SequenceBase, channel_mlp
from .limits import MAX_EP_LEN


def selective_scan(x, delta, A, B, C, D, mode="sequential"):
    """y[l] = C[l] . h_l + D x[l] with h_l = exp(delta[l] A) h_{l-1} + delta[l] B[l] x[l], h_{-1} = 0.

    'sequential' is the reference loop (selective_scan_ref / mamba-minimal). 'training' is the
    same loop on per-token float32 slices; 'fused' is fastscan's C loop (CPU training; falls back
    to 'training' without a C compiler). Both equal the reference (tested to 1e-5)."""
    b, L, e = x.shape
    if mode == "sequential":
        h = torch.zeros(b, e, A.shape[1], device=x.device)
        ys = []
        for t in range(L):
            dA = torch.exp(delta[:, t, :, None] * A)
            dBx = delta[:, t, :, None] * B[:, t, None, :] * x[:, t, :, None]
            h = dA * h + dBx
            ys.append((h * C[:, t, None, :]).sum(-1) + D * x[:, t])
        return torch.stack(ys, dim=1)
    if mode == "fused":
        from . import fastscan

        if fastscan.available() and x.device.type == "cpu":
            return fastscan.scan(x, delta, A, B, C, D)
        mode = "training"
    if mode != "training":
        raise ValueError(f"unknown scan {mode!r}")
    # the same products in the same order as the reference, on float32 per-token slices made by
    # unbind, whose backward is one stack (indexing delta[:, t] instead makes L full-size zero
    # gradients per input in backward, which is what made CPU training slow)
    f = [v.float().contiguous() for v in (x, delta, B, C)]
    xs, ds, Bs, Cs = (v.unbind(1) for v in f)
    h = torch.zeros(b, e, A.shape[1], device=x.device)
    ys = []
    for x_t, d_t, B_t, C_t in zip(xs, ds, Bs, Cs, strict=True):
        dA = torch.exp(d_t[:, :, None] * A)
        dBx = d_t[:, :, None] * B_t[:, None, :] * x_t[:, :, None]
        h = dA * h + dBx
        ys.append((h * C_t[:, None, :]).sum(-1) + D * x_t)
    return torch.stack(ys, dim=1)


class Mamba(nn.Module):
    def __init__(self, d_model, d_state=16, d_conv=4, expand=2, scan="sequential"):
        super().__init__()
        self.scan = scan
        self.d_inner = expand * d_model
        self.d_state, self.d_conv = d_state, d_conv
        self.dt_rank = math.ceil(d_model / 16)
        e = self.d_inner
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(e, 1))
        self.D = nn.Parameter(torch.ones(e))
        self.in_proj = nn.Linear(d_model, 2 * e, bias=False)
        self.conv1d = nn.Conv1d(e, e, d_conv, groups=e, padding=d_conv - 1, bias=True)
        self.x_proj = nn.Linear(e, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, e, bias=True)
        self.out_proj = nn.Linear(e, d_model, bias=False)

    def forward(self, u):  # (B, L, H)
        b, L, _ = u.shape
        xz = self.in_proj(u)
        x, z = xz.chunk(2, dim=-1)
        x = self.conv1d(x.transpose(1, 2))[..., :L].transpose(1, 2)
        x = F.silu(x)
        x_dbl = self.x_proj(x)
        dt, B, C = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = F.softplus(self.dt_proj(dt))  # (B, L, E)
        A = -torch.exp(self.A_log.float())  # (E, N)
        y = selective_scan(x, delta, A, B, C, self.D, self.scan)
        return self.out_proj(y * F.silu(z))


class Block(nn.Module):
    def __init__(self, hidden, dropout=0.0):
        super().__init__()
        self.norm_mamba = nn.LayerNorm(hidden)
        self.mamba = Mamba(hidden)
        self.ln_2 = nn.LayerNorm(hidden)
        self.mlp_channels = channel_mlp(hidden, dropout)

    def forward(self, x):
        x = x + self.mamba(self.norm_mamba(x))
        return x + self.mlp_channels(self.ln_2(x))


class DecisionMamba(SequenceBase):
    def __init__(
        self,
        state_dim,
        act_dim,
        hidden_size=128,
        n_layer=3,
        max_length=20,
        max_ep_len=MAX_EP_LEN,
        cond_dim=1,
        dropout=0.0,
    ):
        super().__init__()
        self.state_dim, self.act_dim, self.hidden_size = state_dim, act_dim, hidden_size
        self.max_length, self.cond_dim = max_length, cond_dim
        self._embed(hidden_size, state_dim, act_dim, max_ep_len, cond_dim)
        self.transformer = Backbone(hidden_size, [Block(hidden_size, dropout) for _ in range(n_layer)], dropout)
        self.predict_action = nn.Sequential(nn.Linear(hidden_size, act_dim), nn.Tanh())
