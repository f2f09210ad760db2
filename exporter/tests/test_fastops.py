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
    x = torch.randn(n)
    # no exact zeros, so that y == 0 marks the dropped ones (a zero that was also dropped, about
    # one run in a hundred, made the backward check below fail)
    x[x == 0] = 1.0
    x = x.to(dtype).requires_grad_()
    y = d(x)
    dropped = y == 0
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


def test_every_bit_of_the_key_changes_the_mask():
    """Keys that differ in one bit, low half or high half, give independent masks: a hash that
    ignored the key's high 32 bits would give equal masks for the high-bit pairs."""
    base = fastops.DropoutRng(11).next_key()
    a = fastops.mask(100_000, base, 0.5)
    for bit in (0, 5, 31, 32, 40, 62):
        b = fastops.mask(100_000, base ^ (1 << bit), 0.5)
        agree = (a == b).double().mean().item()
        assert abs(agree - 0.5) < 5 * 0.5 / math.sqrt(100_000), (bit, agree)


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
    # embd, then per block: attn, resid and mlp dropout, and the fused block
    assert len(swapped) == 1 + 2 * 4, swapped
    assert sum(s.endswith(".fused") for s in swapped) == 2
    after = m.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    assert not any(type(x) is torch.nn.Dropout for x in m.modules())
    cfg = {**recipe("dc"), "hidden": 16, "layers": 2, "hist_mode": "cdt"}
    assert sum(".conv" in s and "drop" not in s for s in fastops.speed_up(build("dc", cfg, 11, 3), None)) == 2


def test_speed_up_keeps_the_models_mode():
    """A model put in eval() before the swap keeps its dropouts off (they were swapped in training
    mode, so an eval model dropped 10% of its activations)."""
    m = build("dt", {**recipe("dt"), "hidden": 16, "layers": 1, "hist_mode": "cdt"}, 11, 3).eval()
    fastops.speed_up(m, fastops.DropoutRng(0))
    assert not any(x.training for x in m.modules())
    assert all(x.training for x in m.train().modules())


def _dt_batch(b, k, cond, seed=1):
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, k, dtype=torch.int64)
    mask[: b // 8, : k // 4] = 0  # left padding, as a short window has
    return (
        torch.randn(b, k, 11, generator=g),
        torch.rand(b, k, 3, generator=g) * 2 - 1,
        torch.rand(b, k, cond, generator=g),
        torch.randint(0, 1000, (b, k), generator=g),
        mask,
    )


def _forward_backward(m, batch):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = m(*batch)
    y.float().pow(2).sum().backward()
    return y.detach().float(), {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("heads", [1, 2])
def test_attention_core_equals_the_references_with_its_mask(heads):
    """`_Attn` against the reference's `_attn` under autocast, with the same dropout mask and left
    padding (whose rows attend to the masked future: the reference's quirk): outputs and the
    gradient of qkv, padded rows included, to bfloat16 rounding."""
    torch.manual_seed(0)
    b, T, H = 6, 12, 32
    att = dt.Attention(H, 64, heads)
    att.attn_dropout = fastops.FastDropout(0.1, fastops.DropoutRng(3))
    qkv = torch.randn(b, T, 3 * H).bfloat16()
    mask = torch.ones(b, T)
    mask[:2, :4] = 0
    pad = (1 - mask) * -10000.0
    g = torch.randn(b, T, H).bfloat16()
    x, y = qkv.clone().requires_grad_(), qkv.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q, k, v = x.split(H, dim=2)
        a = att._attn(att.split_heads(q), att.split_heads(k, k=True), att.split_heads(v), pad[:, None, None, :])
        ref = att.merge_heads(a)
        out = fastops._Attn.apply(y, pad, heads, fastops.DropoutRng(3).next_key(), 0.1)
    ref.backward(g)
    out.backward(g)
    assert out.dtype == ref.dtype == torch.bfloat16
    # measured equal on a Sapphire Rapids; allowed: a rounding or two flipped by the softmax's
    # exp and float32 sums, which are not aten's
    assert (out.float() - ref.float()).abs().max() <= 2**-7 * ref.float().abs().max()
    d = (x.grad.float() - y.grad.float()).abs()
    assert d.max() <= 2**-6 * x.grad.float().abs().max(), d.max() / x.grad.float().abs().max()
    padded = x.grad[:2, :4].float()  # the padded queries' gradient: where the causal mask's zeros matter
    assert d[:2, :4].max() <= 2**-6 * padded.abs().max(), d[:2, :4].max() / padded.abs().max()


@pytest.mark.parametrize(
    ("heads", "training", "activation"),
    [(1, True, "relu"), (2, True, "relu"), (1, False, "relu"), (1, True, "gelu_new")],
)
def test_fused_dt_block_equals_the_reference_block_with_the_same_masks(heads, training, activation):
    """The fused block (`dt_block`: LayerNorm in bfloat16, `_Attn`, residual adds fused with their
    dropout) against the reference modules with the same FastDropouts (so the same masks, drawn
    in the same order): the same function to bfloat16 rounding, outputs and every gradient."""
    ref, fast = _dt_blocks(heads, training, activation)
    batch = _dt_batch(32, 20, 1)
    (y0, g0), (y1, g1) = _forward_backward(ref, batch), _forward_backward(fast, batch)
    assert ref.transformer.drop.rng.calls == fast.transformer.drop.rng.calls == (1 + 3 * 2 if training else 0)
    # measured on a Sapphire Rapids: outputs within one bfloat16 rounding of 1 (2^-8), the
    # gradients within 0.65% of each one's largest element (a few bfloat16 roundings flipped by a
    # float32 sum in another order)
    assert (y0 - y1).abs().max() <= 2 * 2**-8
    for n, g in g0.items():
        assert (g - g1[n]).abs().max() <= 0.02 * g.abs().max(), n


def test_the_fused_block_leaves_other_autocast_dtypes_to_the_reference():
    """Its kernels round through bfloat16: under float16 autocast the block runs the reference's
    forward (the same output bit for bit)."""
    import copy

    m = build("dt", {**recipe("dt"), "layers": 1, "hidden": 16, "hist_mode": "cdt"}, 11, 3).eval()
    ref = copy.deepcopy(m)
    fastops.speed_up(m, fastops.DropoutRng(0))
    batch = _dt_batch(4, 20, 1)
    with torch.autocast("cpu", dtype=torch.float16):
        a, b = m(*batch), ref(*batch)
    assert a.dtype == torch.float16 and torch.equal(a, b)


@pytest.mark.parametrize("n", [1, 7, 8, 1_000_003])
def test_float32_dropout_is_the_hash_mask_bit_for_bit(n):
    """drop_f32 (a vectorised loop) against fastops' hash written in torch integer ops
    (multirun.keep_mask): kept elements x * scale in float32, the rest +0, whatever they held
    (inf and NaN included), for lengths that are and are not a multiple of the vector width."""
    from cedm_export import multirun

    p, key = 0.1, fastops.DropoutRng(42).next_key()
    x = torch.randn(n, generator=torch.Generator().manual_seed(n))
    x[::5] = torch.tensor([math.inf, -math.inf, math.nan, -0.0, 0.0]).repeat(n)[: len(x[::5])]
    keep = multirun.keep_mask((n,), key, p, "cpu")
    want = torch.where(keep, x * torch.tensor(1 / (1 - p), dtype=torch.float32), torch.zeros(()))
    got = fastops._apply(x, key, p)
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))


def _dt_blocks(heads, training, activation, layers=2):
    """A DT, and its copy with the fast kernels, both with FastDropouts from the same seed (the same
    masks), the copy's blocks `dt_block`, the reference's its own forward."""
    import copy

    torch.manual_seed(0)
    cfg = {**recipe("dt"), "heads": heads, "layers": layers, "activation": activation, "hist_mode": "cdt"}
    ref = build("dt", cfg, 11, 3).train(training)
    fast = copy.deepcopy(ref)
    fastops.speed_up(ref, fastops.DropoutRng(5))
    fastops.speed_up(fast, fastops.DropoutRng(5))
    for mod in ref.modules():  # back to the reference's forward, keeping its FastDropouts
        mod.__dict__.pop("forward", None)
    return ref, fast


def _f32_forward_backward(m, batch):
    y = m(*batch)
    y.pow(2).sum().backward()
    return y.detach(), {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}


@pytest.mark.parametrize(
    ("heads", "training", "activation"),
    [(1, True, "relu"), (2, True, "relu"), (1, False, "relu"), (1, True, "gelu_new")],
)
def test_float32_dt_block_equals_the_reference_block_with_the_same_masks(heads, training, activation):
    """Without autocast (float32, a CPU without bf16 products) `dt_block` runs `_dt_block_f32`:
    the MLP's first product and ReLU as `_LinearReluF32`, the residual adds fused with their
    dropout. The reference's arithmetic in its order, so the reference block's function with the
    same masks: outputs and every gradient measured equal bit for bit on an AVX2 EPYC; allowed: a
    float32 rounding or two of each one's scale, for a BLAS whose result depends on its buffers'
    alignment."""
    ref, fast = _dt_blocks(heads, training, activation)
    batch = _dt_batch(32, 20, 1)
    (y0, g0), (y1, g1) = _f32_forward_backward(ref, batch), _f32_forward_backward(fast, batch)
    assert ref.transformer.drop.rng.calls == fast.transformer.drop.rng.calls == (1 + 3 * 2 if training else 0)
    assert y1.dtype == torch.float32
    assert (y0 - y1).abs().max() <= 2**-22 * y0.abs().max()
    for n, g in g0.items():
        assert (g - g1[n]).abs().max() <= 2**-21 * g.abs().max(), (n, ((g - g1[n]).abs().max() / g.abs().max()).item())


def test_float32_dt_block_runs_the_fused_kernels_on_cpu_only_in_float32():
    """The route: in float32 on CPU the block's graph holds the f32 kernels (ReLU's among them);
    a float64 model runs the reference's forward (the same output bit for bit)."""
    _, fast = _dt_blocks(1, True, "relu", layers=1)
    y = fast.transformer.h[0](torch.randn(2, 6, fast.hidden_size), None)
    seen, todo = set(), [y.grad_fn]
    while todo:
        node = todo.pop()
        if node is not None and node not in seen:
            seen.add(node)
            todo += [f for f, _ in node.next_functions]
    names = {type(node).__name__ for node in seen}
    assert {"_ResidDropF32Backward", "_LinearReluF32Backward"} <= names, names
    ref, fast = _dt_blocks(1, False, "relu", layers=1)
    batch = [t.double() if t.is_floating_point() else t for t in _dt_batch(4, 20, 1)]
    assert torch.equal(fast.double()(*batch), ref.double()(*batch))


def test_float32_linear_relu_and_residual_dropout_kernels():
    """`_LinearReluF32` against Conv1D + F.relu and `_ResidDropF32` against x + FastDropout(y):
    the same values and gradients (measured equal; elementwise, so exactly equal for the residual
    dropout), exact zeros of the product included (where ReLU's backward passes nothing)."""
    torch.manual_seed(0)
    conv = dt.Conv1D(96, 64)
    conv.bias.data.normal_()
    x = torch.randn(7, 30, 64)
    x[0, :3] = 0.0
    conv.bias.data[:5] = 0.0  # rows of x that are zero give products exactly 0 in these columns
    g = torch.randn(7, 30, 96)
    out, grads = [], []
    for fast in (False, True):
        xi = x.clone().requires_grad_()
        conv.zero_grad(set_to_none=True)
        y = fastops._LinearReluF32.apply(xi, conv.weight, conv.bias) if fast else F.relu(conv(xi))
        y.backward(g)
        out.append(y.detach())
        grads.append([xi.grad, conv.weight.grad, conv.bias.grad])
    assert (out[0][0, :3, :5] == 0).all()
    assert (out[0] - out[1]).abs().max() <= 2**-22 * out[0].abs().max()
    for a, b in zip(*grads, strict=True):
        assert (a - b).abs().max() <= 2**-21 * a.abs().max(), ((a - b).abs().max() / a.abs().max()).item()
    assert_resid_drop_exact(fastops._ResidDropF32, torch.float32)


def test_fused_kernels_are_as_accurate_as_autocast():
    """Against float32 without autocast: the fused path's error is autocast's own (the reference
    modules under bf16 autocast), not more; measured the same to 0.2% (1.08% mean relative
    gradient error both)."""
    import copy

    torch.manual_seed(0)
    exact = build("dt", {**recipe("dt"), "layers": 2, "hist_mode": "cdt"}, 11, 3).eval()
    plain, fast = copy.deepcopy(exact), copy.deepcopy(exact)
    fastops.speed_up(fast, fastops.DropoutRng(5))
    batch = _dt_batch(32, 20, 1)
    y = exact(*batch)
    y.pow(2).sum().backward()
    g = {n: p.grad for n, p in exact.named_parameters() if p.grad is not None}
    errs = {}
    for name, m in (("plain", plain), ("fast", fast)):
        yb, gb = _forward_backward(m, batch)
        rel = [((gb[n] - g[n]).norm() / g[n].norm()).item() for n in g if g[n].norm() > 0]
        errs[name] = ((yb - y.detach()).abs().max().item(), sum(rel) / len(rel))
    assert errs["fast"][0] <= 1.5 * errs["plain"][0], errs
    assert errs["fast"][1] <= 1.1 * errs["plain"][1], errs


def test_layer_norm_and_residual_dropout_kernels():
    torch.manual_seed(0)
    ln = torch.nn.LayerNorm(128)
    ln.weight.data.normal_()
    ln.bias.data.normal_()
    x = (torch.randn(4, 60, 128) * 3 + 1).requires_grad_()
    g = torch.randn(4, 60, 128).bfloat16()
    want = ln(x).to(torch.bfloat16)
    want.backward(g)
    w_grads = [x.grad.clone(), ln.weight.grad.clone(), ln.bias.grad.clone()]
    x.grad, ln.weight.grad, ln.bias.grad = None, None, None
    got = fastops._LnBf16.apply(x, ln.weight, ln.bias, ln.eps)
    got.backward(g)
    assert got.dtype == torch.bfloat16
    # one bfloat16 rounding apart at most (float32 sums in another order): measured on 0.007% of
    # the outputs, by at most 0.47% of the value (a bfloat16 step is 2^-8 to 2^-7 of it)
    d = (got.float() - want.float()).abs().detach()
    assert (d <= 2**-7 * want.float().abs().detach()).all()
    assert (d > 0).float().mean() < 1e-3
    for w, h in zip(w_grads, [x.grad, ln.weight.grad, ln.bias.grad], strict=True):
        assert (w - h).abs().max() <= 2e-6 * w.abs().max(), (w - h).abs().max() / w.abs().max()  # measured 4.1e-7
    # the residual add after a bfloat16 dropout: exactly the reference's arithmetic and mask
    assert_resid_drop_exact(fastops._ResidDrop, torch.bfloat16)


@pytest.mark.parametrize(("arch", "bound"), [("dt", 3e-4), ("cedc", 1e-3)])
def test_without_dropout_fast_training_follows_the_plain_loop(arch, bound):
    """Dropout 0: the fast and the plain step are the same function, so 10 steps give the same
    losses to bfloat16 rounding: for DT measured 6.5e-5 relative (its fused LayerNorm and softmax
    sum in another order, which flips a few bfloat16 roundings), for DC 3.2e-4 (its mixer runs in
    float32 where the reference's convolution rounds through bfloat16)."""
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


def assert_resid_drop_exact(fused, dtype):
    """`fused` (x + dropout(y) in one pass, y of `dtype`) equals the reference's add after a
    FastDropout with the same mask, its value and both gradients exactly."""
    r = torch.randn(4, 60, 128, requires_grad=True)
    y = torch.randn(4, 60, 128).to(dtype).requires_grad_()
    gr = torch.randn(4, 60, 128)
    rng = fastops.DropoutRng(9)
    ref = r + fastops.FastDropout(0.1, rng)(y)
    ref.backward(gr)
    want = [ref.detach(), r.grad.clone(), y.grad.clone()]
    r.grad = y.grad = None
    rng.set_state({"seed": 9, "calls": 0})
    out = fused.apply(r, y, rng.next_key(), 0.1)
    out.backward(gr)
    for w, h in zip(want, [out.detach(), r.grad, y.grad], strict=True):
        assert w.dtype == h.dtype and torch.equal(w, h)
