"""The worked example of docs/imported.md: a Hugging Face `DecisionTransformerModel` trained with
the HF blog's recipe ("Train your first Decision Transformer": its collator, its masked action
loss, AdamW at 1e-4 with weight decay 1e-4, 10% warm-up, gradient clip 0.25, batch 64, K = 20,
returns / 1000) for a few hundred steps on a cedm-generated dataset, then `save_pretrained`.

The blog trains with `transformers.Trainer`, which needs `accelerate`; the loop here is the same
step written out (forward, the masked MSE on the actions, clip, AdamW, the linear schedule).

    python examples/imported/train_hf.py --dataset D.safetensors --out DIR [--steps 300]
"""

import argparse
import time
from dataclasses import dataclass

import numpy as np
import torch
from cedm_export.data import episodes, load_dataset
from transformers import DecisionTransformerConfig, DecisionTransformerModel


@dataclass
class Config:
    steps: int = 300
    batch_size: int = 64
    max_len: int = 20  # K
    scale: float = 1000.0  # returns-to-go / scale
    max_ep_len: int = 1000
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_ratio: float = 0.1
    max_grad_norm: float = 0.25
    seed: int = 0


class Collator:
    """The blog's DecisionTransformerGymDataCollator: trajectories drawn by length, a random
    window of `max_len` steps left-padded with zeros (actions with -10), states normalised,
    returns-to-go of the whole remaining episode / scale, an attention mask over the real steps."""

    def __init__(self, d, cfg, rng):
        self.cfg, self.rng = cfg, rng
        self.trajs = [{k: d[k][s:e] for k in ("observations", "actions", "rewards")} for s, e in episodes(d)]
        states = np.concatenate([t["observations"] for t in self.trajs])
        self.state_mean, self.state_std = states.mean(axis=0), states.std(axis=0) + 1e-6
        lens = np.array([len(t["rewards"]) for t in self.trajs])
        self.p = lens / lens.sum()

    def __call__(self):
        c = self.cfg
        s_, a_, r_, t_, m_ = [], [], [], [], []
        for i in self.rng.choice(len(self.trajs), size=c.batch_size, p=self.p):
            tr = self.trajs[i]
            si = self.rng.integers(0, len(tr["rewards"]))
            s = tr["observations"][si : si + c.max_len]
            a = tr["actions"][si : si + c.max_len]
            rtg = np.cumsum(tr["rewards"][si:][::-1])[::-1][: len(s)]  # discount_cumsum, gamma 1
            ts = np.minimum(np.arange(si, si + len(s)), c.max_ep_len - 1)
            pad = c.max_len - len(s)
            s_.append(np.concatenate([np.zeros((pad, s.shape[1])), (s - self.state_mean) / self.state_std]))
            a_.append(np.concatenate([np.ones((pad, a.shape[1])) * -10.0, a]))
            r_.append(np.concatenate([np.zeros(pad), rtg / c.scale])[:, None])
            t_.append(np.concatenate([np.zeros(pad), ts]))
            m_.append(np.concatenate([np.zeros(pad), np.ones(len(s))]))
        f = lambda xs: torch.from_numpy(np.stack(xs)).float()  # noqa: E731
        return f(s_), f(a_), f(r_), torch.from_numpy(np.stack(t_)).long(), f(m_)


def train(dataset, out, cfg):
    torch.manual_seed(cfg.seed)
    d = load_dataset(dataset)
    collate = Collator(d, cfg, np.random.default_rng(cfg.seed))
    s_dim, a_dim = d["observations"].shape[1], d["actions"].shape[1]
    # the blog's config: the defaults (hidden 128, 3 layers, 1 head, relu) at the env's dims
    model = DecisionTransformerModel(
        DecisionTransformerConfig(state_dim=s_dim, act_dim=a_dim, max_ep_len=cfg.max_ep_len)
    )
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warm = max(1, int(cfg.warmup_ratio * cfg.steps))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: (i + 1) / warm if i < warm else max(0.0, (cfg.steps - i) / (cfg.steps - warm))
    )
    model.train()
    t0 = time.time()
    for step in range(cfg.steps):
        states, actions, rtg, ts, mask = collate()
        _, action_preds, _ = model(
            states=states,
            actions=actions,
            rewards=None,
            returns_to_go=rtg,
            timesteps=ts,
            attention_mask=mask,
            return_dict=False,
        )
        real = mask.reshape(-1) > 0  # the blog's TrainableDT loss: MSE on the real steps' actions
        loss = torch.mean((action_preds.reshape(-1, a_dim)[real] - actions.reshape(-1, a_dim)[real]) ** 2)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
        opt.step()
        sched.step()
        if step % 100 == 0 or step == cfg.steps - 1:
            print(f"step {step:5d}  loss {loss.item():.4f}  {time.time() - t0:.0f} s", flush=True)
    model.save_pretrained(out)
    print(f"saved {out} (config.json, model.safetensors) after {cfg.steps} steps, {time.time() - t0:.0f} s")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=Config.steps)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    train(a.dataset, a.out, Config(steps=a.steps, seed=a.seed))
