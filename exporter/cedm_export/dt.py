"""Decision Transformer (kzl/decision-transformer, gym/) and its histogram-conditioned variant
CEDT (frt03/generalized_dt's GeneralizedDecisionTransformer with embed_return = Linear(30, H)).

The GPT-2 here reproduces the reference's local copy of HF GPT-2 (transformers 4.5.1
trajectory_gpt2.py) in what inference touches: Conv1D weights stored [in, out] and applied with
addmm, the causal mask as a uint8 `attn.bias` buffer with `masked_bias` = -1e4, scores divided by
sqrt(head_dim), the padding mask added as (1 - mask) * -1e4, no position embeddings. State-dict
names and shapes are exactly the references' (docs/format.md).
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .limits import MAX_EP_LEN

ACT = {
    "relu": F.relu,
    "gelu": F.gelu,
    "gelu_new": lambda x: 0.5 * x * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * torch.pow(x, 3.0)))),
}


class Conv1D(nn.Module):
    """HF Conv1D: weight [nx(in), nf(out)], y = bias + x @ W."""

    def __init__(self, nf, nx):
        super().__init__()
        self.nf = nf
        self.weight = nn.Parameter(torch.empty(nx, nf).normal_(std=0.02))
        self.bias = nn.Parameter(torch.zeros(nf))

    def forward(self, x):
        size_out = x.size()[:-1] + (self.nf,)
        x = torch.addmm(self.bias, x.view(-1, x.size(-1)), self.weight)
        return x.view(*size_out)


class Attention(nn.Module):
    def __init__(self, nx, n_ctx, n_head, dropout=0.0):
        super().__init__()
        assert nx % n_head == 0
        self.register_buffer("bias", torch.tril(torch.ones((n_ctx, n_ctx), dtype=torch.uint8)).view(1, 1, n_ctx, n_ctx))
        self.register_buffer("masked_bias", torch.tensor(-1e4))
        self.n_head = n_head
        self.split_size = nx
        self.c_attn = Conv1D(3 * nx, nx)
        self.c_proj = Conv1D(nx, nx)
        self.attn_dropout = nn.Dropout(dropout)
        self.resid_dropout = nn.Dropout(dropout)

    def _attn(self, q, k, v, attention_mask):
        w = torch.matmul(q, k)
        w = w / (float(v.size(-1)) ** 0.5)
        nd, ns = w.size(-2), w.size(-1)
        mask = self.bias[:, :, ns - nd : ns, :ns]
        w = torch.where(mask.bool(), w, self.masked_bias.to(w.dtype))
        if attention_mask is not None:
            w = w + attention_mask
        w = self.attn_dropout(F.softmax(w, dim=-1))
        return torch.matmul(w, v)

    def split_heads(self, x, k=False):
        new_shape = x.size()[:-1] + (self.n_head, x.size(-1) // self.n_head)
        x = x.view(*new_shape)
        return x.permute(0, 2, 3, 1) if k else x.permute(0, 2, 1, 3)

    def merge_heads(self, x):
        x = x.permute(0, 2, 1, 3).contiguous()
        return x.view(*x.size()[:-2], x.size(-2) * x.size(-1))

    def forward(self, x, attention_mask):
        q, k, v = self.c_attn(x).split(self.split_size, dim=2)
        a = self._attn(self.split_heads(q), self.split_heads(k, k=True), self.split_heads(v), attention_mask)
        return self.resid_dropout(self.c_proj(self.merge_heads(a)))


class MLP(nn.Module):
    def __init__(self, n_state, nx, activation, dropout=0.0):
        super().__init__()
        self.c_fc = Conv1D(n_state, nx)
        self.c_proj = Conv1D(nx, n_state)
        self.act = ACT[activation]
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.dropout(self.c_proj(self.act(self.c_fc(x))))


class Block(nn.Module):
    def __init__(self, hidden, n_ctx, n_head, n_inner, activation, dropout=0.0):
        super().__init__()
        self.ln_1 = nn.LayerNorm(hidden, eps=1e-5)
        self.attn = Attention(hidden, n_ctx, n_head, dropout)
        self.ln_2 = nn.LayerNorm(hidden, eps=1e-5)
        self.mlp = MLP(n_inner, hidden, activation, dropout)

    def forward(self, x, attention_mask):
        x = x + self.attn(self.ln_1(x), attention_mask)
        return x + self.mlp(self.ln_2(x))


class GPT2Model(nn.Module):
    def __init__(self, hidden, n_layer, n_head, n_inner, activation, n_ctx=1024, dropout=0.0):
        super().__init__()
        self.wte = nn.Embedding(1, hidden)
        self.drop = nn.Dropout(dropout)
        self.h = nn.ModuleList([Block(hidden, n_ctx, n_head, n_inner, activation, dropout) for _ in range(n_layer)])
        self.ln_f = nn.LayerNorm(hidden, eps=1e-5)

    def forward(self, inputs_embeds, attention_mask):
        mask = attention_mask[:, None, None, :].to(dtype=inputs_embeds.dtype)
        mask = (1.0 - mask) * -10000.0
        h = self.drop(inputs_embeds)
        for block in self.h:
            h = block(h, mask)
        return self.ln_f(h)


class DecisionTransformer(nn.Module):
    """DT (cond_dim = 1, return-to-go) or CEDT (cond_dim = number of bins). `dropout` is GPT-2's
    embd/attn/resid pdrop (0.1 in training); it is a no-op in eval()."""

    def __init__(
        self,
        state_dim,
        act_dim,
        hidden_size=128,
        n_layer=3,
        n_head=1,
        n_inner=None,
        activation="relu",
        max_length=20,
        max_ep_len=MAX_EP_LEN,
        cond_dim=1,
        dropout=0.0,
    ):
        super().__init__()
        self.state_dim, self.act_dim, self.hidden_size = state_dim, act_dim, hidden_size
        self.max_length, self.cond_dim = max_length, cond_dim
        self.transformer = GPT2Model(
            hidden_size, n_layer, n_head, n_inner or 4 * hidden_size, activation, dropout=dropout
        )
        self.embed_timestep = nn.Embedding(max_ep_len, hidden_size)
        self.embed_return = nn.Linear(cond_dim, hidden_size)
        self.embed_state = nn.Linear(state_dim, hidden_size)
        self.embed_action = nn.Linear(act_dim, hidden_size)
        self.embed_ln = nn.LayerNorm(hidden_size)
        self.predict_state = nn.Linear(hidden_size, state_dim)
        self.predict_action = nn.Sequential(nn.Linear(hidden_size, act_dim), nn.Tanh())
        self.predict_return = nn.Linear(hidden_size, 1)

    def forward(self, states, actions, cond, timesteps, attention_mask):
        b, k = states.shape[0], states.shape[1]
        time = self.embed_timestep(timesteps)
        s = self.embed_state(states) + time
        a = self.embed_action(actions) + time
        r = self.embed_return(cond) + time
        x = torch.stack((r, s, a), dim=1).permute(0, 2, 1, 3).reshape(b, 3 * k, self.hidden_size)
        x = self.embed_ln(x)
        m = torch.stack((attention_mask,) * 3, dim=1).permute(0, 2, 1).reshape(b, 3 * k)
        x = self.transformer(x, m)
        x = x.reshape(b, k, 3, self.hidden_size).permute(0, 2, 1, 3)
        return self.predict_action(x[:, 1])

    @torch.no_grad()
    def get_action(self, states, actions, cond, timesteps):
        """The reference get_action: keep the last K steps, left-pad to K (zeros, timestep 0,
        masked), return the newest step's action. cond is (t+1, cond_dim)."""
        K = self.max_length
        states = states.reshape(1, -1, self.state_dim)[:, -K:]
        actions = actions.reshape(1, -1, self.act_dim)[:, -K:]
        cond = cond.reshape(1, -1, self.cond_dim)[:, -K:]
        timesteps = timesteps.reshape(1, -1)[:, -K:]
        n = states.shape[1]
        mask = torch.cat([torch.zeros(K - n), torch.ones(n)]).to(dtype=torch.long).reshape(1, -1)
        states = torch.cat([torch.zeros((1, K - n, self.state_dim)), states], dim=1).to(dtype=torch.float32)
        actions = torch.cat([torch.zeros((1, K - n, self.act_dim)), actions], dim=1).to(dtype=torch.float32)
        cond = torch.cat([torch.zeros((1, K - n, self.cond_dim)), cond], dim=1).to(dtype=torch.float32)
        timesteps = torch.cat([torch.zeros((1, K - n), dtype=torch.long), timesteps], dim=1).to(dtype=torch.long)
        return self.forward(states, actions, cond, timesteps, mask)[0, -1]


BUFFER_SUFFIXES = (".attn.bias", ".attn.masked_bias")
