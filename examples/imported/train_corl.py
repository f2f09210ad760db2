"""The CORL half of docs/imported.md's worked example: CORL's DT (corl_dt.py) trained with CORL's
`algorithms/offline/dt.py` recipe (its SequenceDataset: trajectories drawn by length, a window
from a random start padded at the end and masked, states normalised with std + 1e-6, rewards
times `reward_scale` 0.001; AdamW at 1e-4, weight decay 1e-4, linear warm-up, clip 0.25, batch
64, the masked action MSE) for a few hundred steps, saved as CORL saves it: `dt_checkpoint.pt`
(`model_state`, `state_mean`, `state_std`) beside the run's `config.yaml`.

CORL warms up over 10,000 steps; a run of a few hundred warms up over its first tenth.

    python examples/imported/train_corl.py --dataset D.safetensors --out RUN [--steps 300]
"""

import argparse
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml
from cedm_export.data import episodes, load_dataset
from corl_dt import DecisionTransformer


@dataclass
class TrainConfig:  # CORL's TrainConfig, hopper's values
    embedding_dim: int = 128
    num_layers: int = 3
    num_heads: int = 1
    seq_len: int = 20
    episode_len: int = 1000
    attention_dropout: float = 0.1
    residual_dropout: float = 0.1
    embedding_dropout: float = 0.1
    max_action: float = 1.0
    env_name: str = "hopper-medium-v2"
    learning_rate: float = 1e-4
    betas: tuple = (0.9, 0.999)
    weight_decay: float = 1e-4
    clip_grad: float = 0.25
    batch_size: int = 64
    update_steps: int = 300
    warmup_steps: int = 50
    reward_scale: float = 0.001
    target_returns: tuple = field(default=(3600.0, 1800.0))
    train_seed: int = 10


class SequenceDataset:
    def __init__(self, d, cfg, rng):
        self.cfg, self.rng = cfg, rng
        self.trajs = [{k: d[k][s:e] for k in ("observations", "actions", "rewards")} for s, e in episodes(d)]
        obs = np.concatenate([t["observations"] for t in self.trajs])
        self.state_mean = obs.mean(0, keepdims=True)
        self.state_std = obs.std(0, keepdims=True) + 1e-6
        for t in self.trajs:
            t["returns"] = np.cumsum(t["rewards"][::-1])[::-1].copy()  # discounted_cumsum, gamma 1
        lens = np.array([len(t["rewards"]) for t in self.trajs])
        self.p = lens / lens.sum()

    def sample(self):
        c, k = self.cfg, self.cfg.seq_len
        out = {n: [] for n in ("s", "a", "r", "t", "m")}
        for i in self.rng.choice(len(self.trajs), size=c.batch_size, p=self.p):
            tr = self.trajs[i]
            si = self.rng.integers(0, len(tr["rewards"]))
            s = (tr["observations"][si : si + k] - self.state_mean) / self.state_std
            a = tr["actions"][si : si + k]
            r = tr["returns"][si : si + k] * c.reward_scale
            n, pad = len(s), k - len(s)
            out["s"].append(np.pad(s, ((0, pad), (0, 0))))
            out["a"].append(np.pad(a, ((0, pad), (0, 0))))
            out["r"].append(np.pad(r, (0, pad)))
            out["t"].append(np.arange(si, si + k))
            out["m"].append(np.hstack([np.ones(n), np.zeros(pad)]))
        f = lambda xs: torch.from_numpy(np.stack(xs)).float()  # noqa: E731
        return f(out["s"]), f(out["a"]), f(out["r"]), torch.from_numpy(np.stack(out["t"])).long(), f(out["m"])


def train(dataset, out, cfg):
    torch.manual_seed(cfg.train_seed)
    d = load_dataset(dataset)
    data = SequenceDataset(d, cfg, np.random.default_rng(cfg.train_seed))
    model = DecisionTransformer(
        d["observations"].shape[1],
        d["actions"].shape[1],
        cfg.seq_len,
        cfg.episode_len,
        cfg.embedding_dim,
        cfg.num_layers,
        cfg.num_heads,
        cfg.attention_dropout,
        cfg.residual_dropout,
        cfg.embedding_dropout,
        cfg.max_action,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay, betas=cfg.betas)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda steps: min((steps + 1) / cfg.warmup_steps, 1))
    model.train()
    t0 = time.time()
    for step in range(cfg.update_steps):
        states, actions, returns, time_steps, mask = data.sample()
        padding_mask = ~mask.to(torch.bool)
        pred = model(states, actions, returns, time_steps, padding_mask=padding_mask)
        loss = torch.nn.functional.mse_loss(pred, actions.detach(), reduction="none")
        loss = (loss * mask.unsqueeze(-1)).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_grad)
        opt.step()
        sched.step()
        if step % 100 == 0 or step == cfg.update_steps - 1:
            print(f"step {step:5d}  loss {loss.item():.4f}  {time.time() - t0:.0f} s", flush=True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"model_state": model.state_dict(), "state_mean": data.state_mean, "state_std": data.state_std},
        out / "dt_checkpoint.pt",
    )
    c = asdict(cfg)
    c.update(betas=list(cfg.betas), target_returns=list(cfg.target_returns))
    (out / "config.yaml").write_text(yaml.safe_dump(c))
    print(f"saved {out}/dt_checkpoint.pt and config.yaml after {cfg.update_steps} steps, {time.time() - t0:.0f} s")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=TrainConfig.update_steps)
    a = p.parse_args()
    train(a.dataset, a.out, TrainConfig(update_steps=a.steps, warmup_steps=max(1, a.steps // 10)))
