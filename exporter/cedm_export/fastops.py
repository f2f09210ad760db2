"""Fast CPU kernels for training, swapped into a reference model in place (`speed_up`): the
state dict, and so export and the golden references, do not change.

- Dropout in one pass, its mask drawn from a counter-based generator (below).
- DT's products (HF Conv1D) under autocast by oneDNN's linear, the MLP's ReLU fused into it as a
  post-op: aten's bf16 addmm with its bias and the ReLU after it made three passes over each
  output where this makes one; ReLU's backward is one C loop.
- DC's token mixer: three depthwise causal convolutions over the whole sequence of which each
  token keeps one (`Convolution.forward`), as one float32 C loop that computes only the kept
  outputs, forward and backward; `convolution_backward` was 30% of a DC step. Mamba's causal
  conv1d runs the same loop (one convolution).

Dropout:

PyTorch's CPU dropout draws a Bernoulli mask from its generator at about 10 ns an element, then
multiplies in a second pass: in a DT training step that is 18% of the time. Here element i of
dropout call c keeps its value iff `hash(key_c, i) >= p * 2^32`, where `hash` is SplitMix64's
finaliser over `key_c + i * golden` (32 high bits) and `key_c` is the hash of (run seed, c); the
kept values are scaled by 1 / (1 - p) in float32. One C loop draws and applies the mask, and the
backward pass draws the same mask again from (key, i) instead of storing it.

The generator's whole state is the run seed and the call counter (`DropoutRng`), which the
training checkpoint keeps, so a resumed run draws the same masks as an uninterrupted one. The
drop probability is `round(p * 2^32) / 2^32`, within 2.4e-10 of p. Float32 and bfloat16
tensors (autocast's products) are handled; bfloat16 results are rounded to nearest even, as
PyTorch rounds. `torch_dropout_equivalent` in the tests checks the statistics against
`nn.Dropout`.
"""

import ctypes
import types

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import cbuild

SOURCE = r"""
#include <stddef.h>
#include <stdint.h>
static inline uint64_t mix(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}
static inline uint32_t fmix32(uint32_t h) {  /* MurmurHash3's finaliser */
    h ^= h >> 16; h *= 0x85ebca6bu; h ^= h >> 13; h *= 0xc2b2ae35u; return h ^ (h >> 16);
}
/* 32 random bits of element i: two rounds of fmix32 keyed by both halves of the 64-bit key
   (32-bit products vectorise 16 to a register; n < 2^32 elements per call) */
static inline uint32_t bits(uint64_t key, int64_t i) {
    return fmix32(fmix32((uint32_t)i ^ (uint32_t)key) + (uint32_t)(key >> 32));
}
void drop_f32(int64_t n, uint64_t key, uint32_t thr, float scale, const float* restrict x,
              float* restrict y) {
    for (int64_t i = 0; i < n; i++) y[i] = bits(key, i) >= thr ? x[i] * scale : 0.0f;
}
static inline float bf16_to_f32(uint16_t h) {
    union { uint32_t u; float f; } v = { (uint32_t)h << 16 };
    return v.f;
}
static inline uint16_t f32_to_bf16(float f) {  /* round to nearest even; NaN stays NaN */
    union { float f; uint32_t u; } v = { f };
    if (f != f) return 0x7fc0;
    return (uint16_t)((v.u + 0x7fffu + ((v.u >> 16) & 1u)) >> 16);
}
void drop_bf16(int64_t n, uint64_t key, uint32_t thr, float scale, const uint16_t* restrict x,
               uint16_t* restrict y) {
    for (int64_t i = 0; i < n; i++)
        y[i] = bits(key, i) >= thr ? f32_to_bf16(bf16_to_f32(x[i]) * scale) : 0;
}
/* ReLU's backward on bfloat16: g where y > 0 (as threshold_backward) */
void relu_bwd_bf16(int64_t n, const uint16_t* restrict y, const uint16_t* restrict g,
                   uint16_t* restrict gx) {
    for (int64_t i = 0; i < n; i++) gx[i] = bf16_to_f32(y[i]) > 0.0f ? g[i] : 0;
}
/* Causal depthwise convolutions over u (b, L, H), token p taking conv m = p mod T: out[p] =
   bias[m] + sum_j w[m, j] * u[p - (W - 1) + j], rows before 0 zero (the references prepend or pad
   W - 1 zero rows). w is (T, W, H), bias (T, H), H contiguous everywhere. DC's mixer is T = 3
   (one convolution per token type), Mamba's conv1d T = 1. */
void dwconv_fwd(int T, int b, int L, int H, int W, const float* restrict u, const float* restrict w,
                 const float* restrict bias, float* restrict out) {
    for (int i = 0; i < b; i++)
    for (int p = 0; p < L; p++) {
        int m = p % T;
        float* restrict o = out + ((size_t)i * L + p) * H;
        const float* restrict bm = bias + (size_t)m * H;
        for (int h = 0; h < H; h++) o[h] = bm[h];
        for (int j = 0; j < W; j++) {
            int q = p - (W - 1) + j;
            if (q < 0) continue;
            const float* restrict uq = u + ((size_t)i * L + q) * H;
            const float* restrict wj = w + ((size_t)m * W + j) * H;
            for (int h = 0; h < H; h++) o[h] += wj[h] * uq[h];
        }
    }
}
/* its adjoint; gu, gw, gb zeroed by the caller */
void dwconv_bwd(int T, int b, int L, int H, int W, const float* restrict u, const float* restrict w,
                 const float* restrict g, float* restrict gu, float* restrict gw,
                 float* restrict gb) {
    for (int i = 0; i < b; i++)
    for (int p = 0; p < L; p++) {
        int m = p % T;
        const float* restrict gp = g + ((size_t)i * L + p) * H;
        float* restrict gbm = gb + (size_t)m * H;
        for (int h = 0; h < H; h++) gbm[h] += gp[h];
        for (int j = 0; j < W; j++) {
            int q = p - (W - 1) + j;
            if (q < 0) continue;
            const float* restrict uq = u + ((size_t)i * L + q) * H;
            const float* restrict wj = w + ((size_t)m * W + j) * H;
            float* restrict guq = gu + ((size_t)i * L + q) * H;
            float* restrict gwj = gw + ((size_t)m * W + j) * H;
            for (int h = 0; h < H; h++) {
                guq[h] += wj[h] * gp[h];
                gwj[h] += gp[h] * uq[h];
            }
        }
    }
}
/* the mask alone, for tests: 1 kept, 0 dropped */
void mask_u8(int64_t n, uint64_t key, uint32_t thr, uint8_t* restrict m) {
    for (int64_t i = 0; i < n; i++) m[i] = bits(key, i) >= thr;
}
"""

_lib = None
_tried = False
MASK64 = (1 << 64) - 1


def _load():
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    lib = cbuild.load("fastops", SOURCE)
    if lib is None:
        return None
    i64, u64, u32, f32, vp = ctypes.c_int64, ctypes.c_uint64, ctypes.c_uint32, ctypes.c_float, ctypes.c_void_p
    lib.drop_f32.argtypes = [i64, u64, u32, f32, vp, vp]
    lib.drop_bf16.argtypes = [i64, u64, u32, f32, vp, vp]
    lib.mask_u8.argtypes = [i64, u64, u32, vp]
    lib.relu_bwd_bf16.argtypes = [i64, vp, vp, vp]
    i = ctypes.c_int
    lib.dwconv_fwd.argtypes = [i, i, i, i, i, vp, vp, vp, vp]
    lib.dwconv_bwd.argtypes = [i, i, i, i, i, vp, vp, vp, vp, vp, vp]
    _lib = lib
    return lib


def available():
    return _load() is not None


def _mix(z):
    z &= MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def threshold(p):
    return min(round(p * 2**32), 2**32 - 1)


class DropoutRng:
    """The dropout generator of one training run: a seed and the number of dropout calls so far.
    `state()` / `set_state()` go into and out of the checkpoint."""

    def __init__(self, seed):
        self.seed = int(seed) & MASK64
        self.calls = 0

    def next_key(self):
        key = _mix(_mix(self.seed ^ 0xD1B54A32D192ED03) + self.calls) >> 1  # an int64 (what autograd records)
        self.calls += 1
        return key

    def state(self):
        return {"seed": self.seed, "calls": self.calls}

    def set_state(self, s):
        self.seed, self.calls = int(s["seed"]), int(s["calls"])


def _apply(x, key, p):
    x = x.contiguous()
    y = torch.empty_like(x)
    thr, scale = threshold(p), 1.0 / (1.0 - p)
    if x.dtype == torch.float32:
        _lib.drop_f32(x.numel(), key, thr, scale, x.data_ptr(), y.data_ptr())
    elif x.dtype == torch.bfloat16:
        _lib.drop_bf16(x.numel(), key, thr, scale, x.data_ptr(), y.data_ptr())
    else:
        raise TypeError(f"fastdrop handles float32 and bfloat16, not {x.dtype}")
    return y


class _Drop(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, key, p):
        ctx.key, ctx.p = key, p
        return _apply(x, key, p)

    @staticmethod
    def backward(ctx, g):
        return _apply(g, ctx.key, ctx.p), None, None


def mask(shape, key, p):
    """The keep mask (bool) that a dropout call with `key` applies to a tensor of `shape`."""
    m = torch.empty(shape, dtype=torch.uint8)
    _load().mask_u8(m.numel(), key, threshold(p), m.data_ptr())
    return m.bool()


class FastDropout(nn.Module):
    """`nn.Dropout(p)` with its mask from a `DropoutRng` (shared by every dropout of a model)."""

    def __init__(self, p, rng):
        super().__init__()
        self.p, self.rng = p, rng

    def forward(self, x):
        if not self.training or self.p == 0:
            return x
        if x.device.type != "cpu":  # CUDA's own generator is fast; its state is torch's
            return nn.functional.dropout(x, self.p, True)
        return _Drop.apply(x, self.rng.next_key(), self.p)

    def extra_repr(self):
        return f"p={self.p}, counter-based"


class _Linear(torch.autograd.Function):
    """y = act(x @ W + b) with W stored (in, out) as HF's Conv1D stores it, its products in
    bfloat16 as autocast's addmm makes them (float32 sums, a bfloat16 result), run by oneDNN's
    linear with the ReLU as its post-op: aten's bf16 addmm and the ReLU after it made three passes
    over the output where this makes one. The backward pass is autocast's: bfloat16 products, the
    input's gradient returned in the input's dtype and the parameters' in float32."""

    @staticmethod
    def forward(ctx, x, w, b, act):
        bf = torch.bfloat16
        n_in, n_out = w.shape
        x16, w16 = x.reshape(-1, n_in).to(bf), w.to(bf)
        y = torch.ops.mkldnn._linear_pointwise(x16, w16.t().contiguous(), b.to(bf), act, [], "")
        ctx.save_for_backward(x16, w16, y if act == "relu" else None)
        ctx.in_dtype, ctx.shape, ctx.act = x.dtype, x.shape, act
        return y.view(*x.shape[:-1], n_out)

    @staticmethod
    def backward(ctx, g):
        x16, w16, y = ctx.saved_tensors
        g = g.reshape(-1, w16.shape[1]).to(torch.bfloat16).contiguous()
        if ctx.act == "relu":
            gr = torch.empty_like(g)
            _lib.relu_bwd_bf16(g.numel(), y.data_ptr(), g.data_ptr(), gr.data_ptr())
            g = gr
        gx = (g @ w16.t()).to(ctx.in_dtype).view(ctx.shape)
        gw = (x16.t() @ g).float()
        gb = g.sum(0).float()
        return gx, gw, gb, None


def conv1d_linear(conv, x):
    """dt.Conv1D's forward through `_Linear` (bfloat16 products when autocast is on)."""
    if not torch.is_autocast_enabled("cpu") or x.device.type != "cpu":
        return torch.addmm(conv.bias, x.reshape(-1, x.size(-1)), conv.weight).view(*x.shape[:-1], conv.nf)
    return _Linear.apply(x, conv.weight, conv.bias, "none")


def dt_mlp(mlp, x):
    """dt.MLP's forward with c_fc's ReLU fused into its product (ReLU models under autocast)."""
    if not torch.is_autocast_enabled("cpu") or x.device.type != "cpu":
        return mlp.dropout(mlp.c_proj(F.relu(mlp.c_fc(x))))
    h = _Linear.apply(x, mlp.c_fc.weight, mlp.c_fc.bias, "relu")
    return mlp.dropout(_Linear.apply(h, mlp.c_proj.weight, mlp.c_proj.bias, "none"))


class _DwConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, w, bias):  # u (b, L, H), w (T, W, H), bias (T, H); float32
        u, w, bias = (v.detach().float().contiguous() for v in (u, w, bias))
        b, L, H = u.shape
        out = torch.empty(b, L, H)
        _lib.dwconv_fwd(w.shape[0], b, L, H, w.shape[1], u.data_ptr(), w.data_ptr(), bias.data_ptr(), out.data_ptr())
        ctx.save_for_backward(u, w)
        return out

    @staticmethod
    def backward(ctx, g):
        u, w = ctx.saved_tensors
        g = g.float().contiguous()
        b, L, H = u.shape
        gu, gw, gb = torch.zeros_like(u), torch.zeros_like(w), torch.zeros(w.shape[0], H)
        _lib.dwconv_bwd(
            w.shape[0],
            b,
            L,
            H,
            w.shape[1],
            u.data_ptr(),
            w.data_ptr(),
            g.data_ptr(),
            gu.data_ptr(),
            gw.data_ptr(),
            gb.data_ptr(),
        )
        return gu, gw, gb


def dc_mixer(conv, u):
    """dc.Convolution's forward in one float32 C loop (each token computes only the output of
    its own convolution): the same function of the same parameters."""
    convs = (conv.rtg_conv1d, conv.obs_conv1d, conv.act_conv1d)
    w = torch.stack([c.weight[:, 0, :].t() for c in convs])  # (3, W, H)
    bias = torch.stack([c.bias for c in convs])
    with torch.autocast("cpu", enabled=False):
        return _DwConv.apply(u.float(), w.float(), bias.float())


def mamba_forward(mamba, u):
    """dmamba.Mamba's forward with its causal depthwise conv1d as the C loop on (b, L, E), without
    the two transposes and the padded tail the reference's nn.Conv1d makes."""
    from .dmamba import selective_scan

    b, L, _ = u.shape
    x, z = mamba.in_proj(u).chunk(2, dim=-1)
    w = mamba.conv1d.weight[:, 0, :].t()[None]  # (1, W, E)
    with torch.autocast("cpu", enabled=False):
        x = _DwConv.apply(x.float(), w.float(), mamba.conv1d.bias[None].float())
    x = F.silu(x)
    dt, B, C = torch.split(mamba.x_proj(x), [mamba.dt_rank, mamba.d_state, mamba.d_state], dim=-1)
    delta = F.softplus(mamba.dt_proj(dt))
    A = -torch.exp(mamba.A_log.float())
    y = selective_scan(x, delta, A, B, C, mamba.D, mamba.scan)
    return mamba.out_proj(y * F.silu(z))


def speed_up(model, rng):
    """Swap the fast kernels into `model` in place: every nn.Dropout becomes a FastDropout drawing
    from `rng`, DT's products and MLP `_Linear` (ReLU models), DC's mixer its C loop. Parameters,
    buffers and the state dict are untouched. Returns the names of what was swapped (empty when
    the kernels cannot be built: the model then trains on PyTorch's own ops)."""
    from . import dc, dmamba, dt

    if not available():
        return []
    done = []
    for parent_name, parent in list(model.named_modules()):
        for name, child in list(parent.named_children()):
            if type(child) is nn.Dropout:
                setattr(parent, name, FastDropout(child.p, rng))
                done.append(f"{parent_name}.{name}".lstrip("."))
        if isinstance(parent, dt.MLP) and parent.act is F.relu:
            parent.forward = types.MethodType(dt_mlp, parent)
            done.append(f"{parent_name}.act")
        if isinstance(parent, dt.Conv1D) and not parent_name.rsplit(".", 1)[0].endswith("mlp"):  # dt_mlp's
            parent.forward = types.MethodType(conv1d_linear, parent)
            done.append(parent_name)
        if isinstance(parent, dc.Convolution):
            parent.forward = types.MethodType(dc_mixer, parent)
            done.append(parent_name)
        if isinstance(parent, dmamba.Mamba):
            parent.forward = types.MethodType(mamba_forward, parent)
            done.append(parent_name)
    return done
