"""fastops, the fast CPU training kernels, against the PyTorch ops they replace: the same
function (exactly where the arithmetic is the same, to float32 rounding where the reference
rounds through bfloat16), the same gradients, dropout's statistics, and training that follows the
plain loop's."""

import math

import pytest
import torch
import torch.nn.functional as F
from cedm_export import dc, dmamba, dt, fastops
from cedm_export.train import build, gradient_step, recipe

pytestmark = pytest.mark.skipif(not fastops.available(), reason="no C compiler: fastops falls back to torch")


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_dropout_drops_p_and_scales_the_rest(dtype):
    n, p = 1_000_000, 0.1
    d = fastops.FastDropout(p, fastops.DropoutRng(0))
    x = torch.randn(n).to(dtype).requires_grad_()
    y = d(x)
    dropped = (y == 0) & (x != 0)
    frac = dropped.double().mean().item()
    assert abs(frac - p) < 5 * math.sqrt(p * (1 - p) / n), frac
    kept = ~dropped
    want = (x.detach().float() * (1 / (1 - p))).to(dtype)  # one rounding, as PyTorch's
    assert torch.equal(y[kept], want[kept])
    # the backward pass draws the same mask again and scales the same way
    g = torch.randn(n).to(dtype)
    y.backward(g)
    assert torch.equal(x.grad[dropped], torch.zeros_like(x.grad[dropped]))
    assert torch.equal(x.grad[kept], (g.float() * (1 / (1 - p))).to(dtype)[kept])


def test_masks_are_independent_between_calls_and_elements():
    rng = fastops.DropoutRng(7)
    a, b = fastops.mask(200_000, rng.next_key(), 0.5), fastops.mask(200_000, rng.next_key(), 0.5)
    # two calls agree on about half the elements, as independent masks do (5 sigma)
    agree = (a == b).double().mean().item()
    assert abs(agree - 0.5) < 5 * 0.5 / math.sqrt(200_000), agree
    # neighbouring elements are not correlated (lag-1 agreement)
    lag = (a[1:] == a[:-1]).double().mean().item()
    assert abs(lag - 0.5) < 5 * 0.5 / math.sqrt(200_000), lag


def test_the_generator_state_replays_the_same_masks():
    rng = fastops.DropoutRng(3)
    rng.next_key()
    saved = rng.state()
    first = [rng.next_key() for _ in range(5)]
    other = fastops.DropoutRng(0)
    other.set_state(saved)
    assert [other.next_key() for _ in range(5)] == first
    assert fastops.DropoutRng(4).next_key() != fastops.DropoutRng(3).next_key()
    assert all(0 <= k < 2**63 for k in first)  # what autograd and the profiler record as int64


def test_eval_mode_and_p0_are_the_identity():
    x = torch.randn(100)
    d = fastops.FastDropout(0.1, fastops.DropoutRng(0)).eval()
    assert d(x) is x
    assert fastops.FastDropout(0.0, fastops.DropoutRng(0))(x) is x


@pytest.mark.parametrize("act", ["relu", "none"])
def test_dt_products_equal_autocasts_addmm_with_their_gradients(act):
    """`_Linear` (oneDNN, ReLU fused) against the reference's addmm (+ ReLU) under autocast: the
    same bfloat16 products, so equal to bfloat16 rounding of the output and of every gradient."""
    torch.manual_seed(0)
    conv = dt.Conv1D(96, 64)
    conv.bias.data.normal_()
    x = torch.randn(7, 30, 64)
    g = torch.randn(7, 30, 96)
    out, grads = [], []
    for fast in (False, True):
        xi = x.clone().requires_grad_()
        conv.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            if fast:
                y = fastops._Linear.apply(xi, conv.weight, conv.bias, act)
            else:
                y = conv(xi)
                y = F.relu(y) if act == "relu" else y
        y.backward(g.to(y.dtype))
        out.append(y.float())
        grads.append([xi.grad, conv.weight.grad, conv.bias.grad])
    assert out[0].dtype == out[1].dtype
    # measured equal on a Sapphire Rapids (aten's bf16 addmm runs oneDNN too); allowed: one
    # bfloat16 rounding of the scale, for a CPU whose two paths pick different kernels
    assert (out[0] - out[1]).abs().max() <= 2**-8 * out[0].abs().max()
    for a, b in zip(*grads, strict=True):
        assert a.dtype == b.dtype
        assert (a - b).abs().max() <= 2**-7 * a.abs().max(), (a - b).abs().max() / a.abs().max()


def test_dc_mixer_equals_the_reference_convolution():
    torch.manual_seed(0)
    conv = dc.Convolution(32, 6)
    u = torch.randn(5, 3 * 20, 32, requires_grad=True)
    g = torch.randn(5, 60, 32)
    ref = conv(u)
    ref.backward(g)
    want = [u.grad.clone()] + [p.grad.clone() for p in conv.parameters()]
    u.grad = None
    conv.zero_grad(set_to_none=True)
    out = fastops.dc_mixer(conv, u)
    out.backward(g)
    got = [u.grad] + [p.grad for p in conv.parameters()]
    assert (out - ref).abs().max() <= 1e-5 * ref.abs().max()  # measured 0
    for w, h in zip(want, got, strict=True):
        assert (w - h).abs().max() <= 1e-6 * w.abs().max(), (w - h).abs().max()  # measured 3.8e-7 of scale


def test_mamba_conv_equals_the_reference_block():
    torch.manual_seed(0)
    m = dmamba.Mamba(32)
    m.scan = "fused"
    u = torch.randn(4, 60, 32, requires_grad=True)
    g = torch.randn(4, 60, 32)
    ref = m(u)
    ref.backward(g)
    want = [u.grad.clone()] + [p.grad.clone() for p in m.parameters()]
    u.grad = None
    m.zero_grad(set_to_none=True)
    out = fastops.mamba_forward(m, u)
    out.backward(g)
    got = [u.grad] + [p.grad for p in m.parameters()]
    assert (out - ref).abs().max() <= 3e-7 * ref.abs().max()  # measured 7.5e-8
    for w, h in zip(want, got, strict=True):
        assert (w - h).abs().max() <= 2e-6 * w.abs().max()  # measured 5.5e-7


def test_speed_up_swaps_without_touching_the_state_dict():
    cfg = {**recipe("dt"), "hidden": 16, "layers": 2, "hist_mode": "cdt"}
    m = build("dt", cfg, 11, 3)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    swapped = fastops.speed_up(m, fastops.DropoutRng(0))
    # embd, then per block: attn, resid and mlp dropout, c_attn, attn's c_proj, the MLP
    assert len(swapped) == 1 + 2 * 6, swapped
    after = m.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    assert not any(type(x) is torch.nn.Dropout for x in m.modules())
    cfg = {**recipe("dc"), "hidden": 16, "layers": 2, "hist_mode": "cdt"}
    assert sum(".conv" in s and "drop" not in s for s in fastops.speed_up(build("dc", cfg, 11, 3), None)) == 2


@pytest.mark.parametrize(("arch", "bound"), [("dt", 1e-6), ("cedc", 1e-3)])
def test_without_dropout_fast_training_follows_the_plain_loop(arch, bound):
    """Dropout 0: the fast and the plain step are the same function, so 10 steps give the same
    losses: for DT to float32 rounding (measured equal: the ReLU is exact and the fused AdamW
    rounds as the plain one here), for DC to bfloat16 rounding (measured 3.2e-4 relative: its mixer
    runs in float32 where the reference's convolution rounds through bfloat16)."""
    cfg = {**recipe(arch), "hidden": 32, "layers": 2, "dropout": 0.0, "hist_mode": "cdt"}
    g = torch.Generator().manual_seed(0)
    cd = cfg["n_bins"] if arch.startswith("ce") else 1
    batch = [
        torch.randn(8, 20, 11, generator=g),
        torch.rand(8, 20, 3, generator=g) * 2 - 1,
        torch.rand(8, 20, cd, generator=g),
        torch.randint(0, 1000, (8, 20), generator=g),
        torch.ones(8, 20, dtype=torch.int64),
    ]
    losses = {}
    for fast in (False, True):
        torch.manual_seed(0)
        m = build(arch, cfg, 11, 3)
        if fast:
            assert fastops.speed_up(m, fastops.DropoutRng(0))
        opt = torch.optim.AdamW(m.parameters(), lr=1e-3, weight_decay=1e-4, fused=fast or None)
        losses[fast] = [
            gradient_step(m, opt, batch, with_mask=arch == "dt", bf16=True, clip=0.25).item() for _ in range(10)
        ]
    rel = max(abs(a - b) / a for a, b in zip(losses[False], losses[True], strict=True))
    assert rel <= bound, (rel, losses)
    assert losses[True][-1] < losses[True][0]
