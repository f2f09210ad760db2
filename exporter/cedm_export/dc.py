"""Decision ConvFormer (Kim et al. 2024, beanie00/Decision-ConvFormer gym/) and CEDC, its
histogram-conditioned variant (embed_return = Linear(B, H)).

MetaFormer blocks: h + ConvMixer(LN_1(h)), then h + MLP(LN_2(h)) with exact GELU and a 4H
hidden layer. The mixer runs three depthwise causal convolutions (window W, zero rows prepended)
over the whole interleaved sequence and keeps, at token p, the output of conv p mod 3 (return,
observation, action). No attention, no mask: the left padding of get_action enters as real
tokens (zeros, timestep 0). The reference's hard-coded .to('cuda') is not reproduced; this runs
on any device."""

import torch
import torch.nn as nn

from .limits import MAX_EP_LEN


class Convolution(nn.Module):
    def __init__(self, hidden, window):
        super().__init__()
        self.window = window
        self.rtg_conv1d = nn.Conv1d(hidden, hidden, window, groups=hidden)
        self.obs_conv1d = nn.Conv1d(hidden, hidden, window, groups=hidden)
        self.act_conv1d = nn.Conv1d(hidden, hidden, window, groups=hidden)

    def forward(self, u):  # (B, L, H)
        b, L, h = u.shape
        pad = torch.zeros(b, self.window - 1, h, dtype=u.dtype, device=u.device)
        x = torch.cat([pad, u], dim=1).transpose(1, 2)  # (B, H, L + W - 1)
        outs = [conv(x).transpose(1, 2) for conv in (self.rtg_conv1d, self.obs_conv1d, self.act_conv1d)]
        out = torch.empty_like(u)
        for m in range(3):
            out[:, m::3] = outs[m][:, m::3]
        return out


def channel_mlp(hidden, dropout=0.0):
    """The position-wise MLP of DC's and DMamba's blocks: Linear 4x, exact GELU, Linear, dropout (the
    `nn.Sequential` indices are the checkpoint names, `mlp.0.weight` ...)."""
    return nn.Sequential(nn.Linear(hidden, 4 * hidden), nn.GELU(), nn.Linear(4 * hidden, hidden), nn.Dropout(dropout))


class Block(nn.Module):
    def __init__(self, hidden, window, dropout=0.0):
        super().__init__()
        self.ln_1 = nn.LayerNorm(hidden)
        self.conv = Convolution(hidden, window)
        self.ln_2 = nn.LayerNorm(hidden)
        self.mlp = channel_mlp(hidden, dropout)

    def forward(self, x):
        x = x + self.conv(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class Backbone(nn.Module):
    """DC's and DMamba's stack (`transformer.*` in their checkpoints): embedding dropout, the
    blocks in order, the final LayerNorm."""

    def __init__(self, hidden, blocks, dropout=0.0):
        super().__init__()
        self.drop = nn.Dropout(dropout)
        self.h = nn.ModuleList(blocks)
        self.ln_f = nn.LayerNorm(hidden)

    def forward(self, x):
        x = self.drop(x)
        for b in self.h:
            x = b(x)
        return self.ln_f(x)


class SequenceBase(nn.Module):
    """Embeddings, token layout, head and the no-mask get_action shared by DC and DMamba."""

    def _embed(self, hidden, state_dim, act_dim, max_ep_len, cond_dim):
        self.embed_timestep = nn.Embedding(max_ep_len, hidden)
        self.embed_return = nn.Linear(cond_dim, hidden)
        self.embed_state = nn.Linear(state_dim, hidden)
        self.embed_action = nn.Linear(act_dim, hidden)
        self.embed_ln = nn.LayerNorm(hidden)

    def forward(self, states, actions, cond, timesteps):
        b, k = states.shape[0], states.shape[1]
        time = self.embed_timestep(timesteps)
        s = self.embed_state(states) + time
        a = self.embed_action(actions) + time
        r = self.embed_return(cond) + time
        x = torch.stack((r, s, a), dim=1).permute(0, 2, 1, 3).reshape(b, 3 * k, self.hidden_size)
        x = self.transformer(self.embed_ln(x))
        x = x.reshape(b, k, 3, self.hidden_size).permute(0, 2, 1, 3)
        return self.predict_action(x[:, 1])

    @torch.no_grad()
    def get_action(self, states, actions, cond, timesteps):
        K = self.max_length
        states = states.reshape(1, -1, self.state_dim)[:, -K:]
        actions = actions.reshape(1, -1, self.act_dim)[:, -K:]
        cond = cond.reshape(1, -1, self.cond_dim)[:, -K:]
        timesteps = timesteps.reshape(1, -1)[:, -K:]
        n = states.shape[1]
        states = torch.cat([torch.zeros((1, K - n, self.state_dim)), states], dim=1).to(dtype=torch.float32)
        actions = torch.cat([torch.zeros((1, K - n, self.act_dim)), actions], dim=1).to(dtype=torch.float32)
        cond = torch.cat([torch.zeros((1, K - n, self.cond_dim)), cond], dim=1).to(dtype=torch.float32)
        timesteps = torch.cat([torch.zeros((1, K - n), dtype=torch.long), timesteps], dim=1).to(dtype=torch.long)
        return self.forward(states, actions, cond, timesteps)[0, -1]


class DecisionConvFormer(SequenceBase):
    def __init__(
        self,
        state_dim,
        act_dim,
        hidden_size=128,
        n_layer=3,
        window=6,
        max_length=20,
        max_ep_len=MAX_EP_LEN,
        cond_dim=1,
        dropout=0.0,
    ):
        super().__init__()
        self.state_dim, self.act_dim, self.hidden_size = state_dim, act_dim, hidden_size
        self.max_length, self.cond_dim = max_length, cond_dim
        self._embed(hidden_size, state_dim, act_dim, max_ep_len, cond_dim)
        self.transformer = Backbone(hidden_size, [Block(hidden_size, window, dropout) for _ in range(n_layer)], dropout)
        self.predict_action = nn.Sequential(nn.Linear(hidden_size, act_dim), nn.Tanh())
