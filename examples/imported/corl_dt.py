"""CORL's Decision Transformer (tinkoff-ai/CORL `algorithms/offline/dt.py`), written here from its
layout (cedm cannot download it): the module whose `state_dict` CORL saves as
`dt_checkpoint.pt["model_state"]`, and its evaluation window.

Pre-LN blocks over `nn.MultiheadAttention` (`in_proj_weight [3H, H]`, `out_proj`), exact GELU,
`emb_norm` then the blocks then `out_norm`; `timestep_emb` has `episode_len + seq_len` rows;
the head is Linear + Tanh, times `max_action`; each block's causal mask buffer is `3 seq_len`
square. Training pads at the end and masks keys; evaluation feeds a growing window, no padding
(`[:step + 1][-seq_len:]`), which `window_action` does.

Used by exporter/tests/test_import_corl.py (the parity reference) and by
examples/imported/train_corl.py (the worked example in docs/imported.md).
"""

import torch
import torch.nn as nn


class TransformerBlock(nn.Module):
    def __init__(self, seq_len, embedding_dim, num_heads, attention_dropout=0.0, residual_dropout=0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(embedding_dim)
        self.norm2 = nn.LayerNorm(embedding_dim)
        self.drop = nn.Dropout(residual_dropout)
        self.attention = nn.MultiheadAttention(embedding_dim, num_heads, attention_dropout, batch_first=True)
        self.mlp = nn.Sequential(
            nn.Linear(embedding_dim, 4 * embedding_dim),
            nn.GELU(),
            nn.Linear(4 * embedding_dim, embedding_dim),
            nn.Dropout(residual_dropout),
        )
        # True: not allowed to attend
        self.register_buffer("causal_mask", ~torch.tril(torch.ones(seq_len, seq_len)).to(bool))
        self.seq_len = seq_len

    def forward(self, x, padding_mask=None):  # (B, T, H) -> (B, T, H)
        causal_mask = self.causal_mask[: x.shape[1], : x.shape[1]]
        norm_x = self.norm1(x)
        attention_out = self.attention(
            query=norm_x,
            key=norm_x,
            value=norm_x,
            attn_mask=causal_mask,
            key_padding_mask=padding_mask,
            need_weights=False,
        )[0]
        x = x + self.drop(attention_out)
        x = x + self.mlp(self.norm2(x))
        return x


class DecisionTransformer(nn.Module):
    def __init__(
        self,
        state_dim,
        action_dim,
        seq_len=10,
        episode_len=1000,
        embedding_dim=128,
        num_layers=4,
        num_heads=8,
        attention_dropout=0.0,
        residual_dropout=0.0,
        embedding_dropout=0.0,
        max_action=1.0,
    ):
        super().__init__()
        self.emb_drop = nn.Dropout(embedding_dropout)
        self.emb_norm = nn.LayerNorm(embedding_dim)
        self.out_norm = nn.LayerNorm(embedding_dim)
        # additional seq_len embeddings for padding timesteps
        self.timestep_emb = nn.Embedding(episode_len + seq_len, embedding_dim)
        self.state_emb = nn.Linear(state_dim, embedding_dim)
        self.action_emb = nn.Linear(action_dim, embedding_dim)
        self.return_emb = nn.Linear(1, embedding_dim)
        self.blocks = nn.ModuleList(
            [
                TransformerBlock(3 * seq_len, embedding_dim, num_heads, attention_dropout, residual_dropout)
                for _ in range(num_layers)
            ]
        )
        self.action_head = nn.Sequential(nn.Linear(embedding_dim, action_dim), nn.Tanh())
        self.seq_len, self.embedding_dim = seq_len, embedding_dim
        self.state_dim, self.action_dim = state_dim, action_dim
        self.episode_len, self.max_action = episode_len, max_action

    def forward(self, states, actions, returns_to_go, time_steps, padding_mask=None):
        # states (B, T, S), actions (B, T, A), returns_to_go (B, T), time_steps (B, T)
        batch_size, seq_len = states.shape[0], states.shape[1]
        time_emb = self.timestep_emb(time_steps)
        state_emb = self.state_emb(states) + time_emb
        act_emb = self.action_emb(actions) + time_emb
        returns_emb = self.return_emb(returns_to_go.unsqueeze(-1)) + time_emb
        # (B, 3T, H): r_0, s_0, a_0, r_1, ...
        sequence = (
            torch.stack([returns_emb, state_emb, act_emb], dim=1)
            .permute(0, 2, 1, 3)
            .reshape(batch_size, 3 * seq_len, self.embedding_dim)
        )
        if padding_mask is not None:
            padding_mask = (
                torch.stack([padding_mask, padding_mask, padding_mask], dim=1)
                .permute(0, 2, 1)
                .reshape(batch_size, 3 * seq_len)
            )
        out = self.emb_norm(sequence)
        out = self.emb_drop(out)
        for block in self.blocks:
            out = block(out, padding_mask=padding_mask)
        out = self.out_norm(out)
        # the actions, from the state tokens only: (B, T, A)
        return self.action_head(out[:, 1::3]) * self.max_action


@torch.no_grad()
def window_action(model, states, actions, returns, time_steps, step):
    """CORL's `eval_rollout` at `step`: the history up to it, its last `seq_len` steps, no padding;
    `states (1, >step, S)`, `actions` (the newest a dummy zero), `returns`, `time_steps (1, >step)`."""
    k = model.seq_len
    out = model(
        states[:, : step + 1][:, -k:],
        actions[:, : step + 1][:, -k:],
        returns[:, : step + 1][:, -k:],
        time_steps[:, : step + 1][:, -k:],
    )
    return out[0, -1]
