"""multirun: N runs trained as one batched model end as the same N runs trained one by one (to
float32 rounding), their dropout masks are fastops' masks, and train_many's checkpoints are
train.py's: equal to train.train's runs and resumed by it."""

import json

import pytest
import torch
from cedm_export import fastops, multirun, train
from test_train import dataset

S, A, N_RUNS, STEPS, B, K = 11, 3, 3, 5, 4, 20
SEEDS = [3, 11, 12]


def small(arch):
    # lr and warm-up raised from the recipe's so that 5 steps move the weights, warm-up included
    return {
        **train.recipe(arch),
        "hidden": 16,
        "layers": 2,
        "batch_size": B,
        "lr": 1e-3,
        "warmup": 3,
        "hist_mode": "cdt",
    }


def batches(arch, seed):
    """STEPS single-run batches, some left-padded (mask 0) as get_batch pads short windows."""
    g = torch.Generator().manual_seed(seed)
    cd = train.recipe(arch)["n_bins"] if arch.startswith("ce") else 1
    out = []
    for _ in range(STEPS):
        mask = torch.ones(B, K, dtype=torch.int64)
        for i in range(B):
            mask[i, : int(torch.randint(0, K // 2, (), generator=g))] = 0
        out.append(
            [
                torch.randn(B, K, S, generator=g),
                torch.rand(B, K, A, generator=g) * 2 - 1,
                torch.rand(B, K, cd, generator=g),
                torch.randint(0, 1000, (B, K), generator=g),
                mask,
            ]
        )
    return out


@pytest.mark.skipif(not fastops.available(), reason="no C compiler: no fastops mask to compare with")
@pytest.mark.parametrize("p", [0.1, 0.5])
def test_the_torch_mask_is_fastops_mask(p):
    rng = fastops.DropoutRng(5)
    for shape in [(7,), (4, 60, 16), (4, 1, 60, 60)]:
        key = rng.next_key()
        assert torch.equal(multirun.keep_mask(shape, key, p, "cpu"), fastops.mask(shape, key, p))
        assert torch.equal(multirun.keep_mask(shape, torch.tensor(key), p, "cpu"), fastops.mask(shape, key, p))


# the largest weight differences measured on a Xeon (absolute; the weights reach 4.2), over this
# data and one other draw: dt 2.4e-7 / 4.2e-7, cedt 1.9e-6 / 3.9e-7, dc 1.1e-6 / 2.2e-6, dmamba
# 4.6e-6 / 4.0e-7; every loss within 1.2e-7. vmap's batched products and the masked-sum loss round
# otherwise than one run's products and F.mse_loss over the gathered steps, and AdamW's first
# steps (m / sqrt(v) near +-1) turn a near-zero gradient's rounding into part of an lr-sized move;
# so the spread between draws. A shared dropout key or a clip over all runs moves weights by 1e-3.
@pytest.mark.parametrize(("arch", "bound"), [("dt", 1.5e-6), ("cedt", 6e-6), ("dc", 6e-6), ("dmamba", 1.5e-5)])
def test_runs_trained_together_equal_the_runs_trained_alone(arch, bound):
    cfg = small(arch)
    data = [batches(arch, seed) for seed in SEEDS]
    alone = [multirun.train_alone(arch, cfg, S, A, seed, data[r]) for r, seed in enumerate(SEEDS)]
    runs = multirun.MultiRun(arch, cfg, S, A, SEEDS)
    together = torch.stack(
        [runs.step([torch.stack(xs) for xs in zip(*step, strict=True)]) for step in zip(*data, strict=True)]
    ).T
    assert runs.calls == (7 if arch.endswith("dt") else 3)  # dropout calls per forward: 1 + 3 or 1 per layer
    loss_diff, weight_diff, moved = 0.0, 0.0, 0.0
    for r, (model, losses) in enumerate(alone):
        loss_diff = max(loss_diff, max(abs(a - b) for a, b in zip(together[r].tolist(), losses, strict=True)))
        torch.manual_seed(SEEDS[r])
        init = dict(multirun.build_run(arch, cfg, S, A, "cpu").named_parameters())
        for k, w in runs.model(r).named_parameters():
            ref = dict(model.named_parameters())[k]
            weight_diff = max(weight_diff, (w - ref).abs().max().item())
            moved = max(moved, (ref - init[k]).abs().max().item())
    assert loss_diff <= 3e-7, loss_diff
    assert weight_diff <= bound, weight_diff
    assert moved > 100 * bound  # the steps moved the weights: the comparison is not of inits
    assert len({round(x, 4) for x in together[:, -1].tolist()}) == N_RUNS  # three distinct runs
    assert runs.drop_rngs[0].state()["calls"] == STEPS * runs.calls


def weights(run):
    return torch.load(run / "checkpoint.pt", weights_only=False)["model"]


def largest_diff(a, b):
    assert a.keys() == b.keys()
    return max((a[k].float() - b[k].float()).abs().max().item() for k in a)


TINY = dict(hidden=16, layers=1, batch_size=8, lr=1e-3, warmup=3, amp="off", log_every=2)


def test_train_many_writes_train_pys_runs_and_train_resumes_them(tmp_path):
    """dt in float32: train.train's CPU step is then the same function with fastops' dropout (the
    same masks), so its runs equal train_many's to rounding, and resume train_many's checkpoints
    as they resume their own."""
    data = dataset(tmp_path / "d.safetensors")
    seeds = [0, 1]
    many = [tmp_path / f"many{s}" for s in seeds]
    multirun.train_many("dt", data, "hopper", seeds, 4, many, "cpu", checkpoint_every=2, **TINY)
    for s, d in zip(seeds, many, strict=True):
        alone = tmp_path / f"alone{s}"
        kw = dict(seed=s, device="cpu", progress=False, checkpoint_every=4, **TINY)
        train.train("dt", data, "hopper", alone, steps=4, **kw)
        # measured 1.2e-7 (train.py's fused AdamW and F.mse_loss round otherwise)
        assert largest_diff(weights(d), weights(alone)) <= 5e-7
        assert (d / "heldout.safetensors").read_bytes() == (alone / "heldout.safetensors").read_bytes()
        train.train("dt", data, "hopper", d, steps=6, resume=True, **kw)
        train.train("dt", data, "hopper", alone, steps=6, resume=True, **kw)
        assert largest_diff(weights(d), weights(alone)) <= 5e-7  # measured 1.2e-7
        steps = [json.loads(line)["step"] for line in (d / "log.jsonl").read_text().splitlines()]
        assert steps == [2, 4, 6]  # steps 2 and 4 by train_many, 6 by the resumed train
