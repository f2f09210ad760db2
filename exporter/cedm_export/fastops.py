"""Fast CPU kernels for training, swapped into a reference model in place (`speed_up`): the
state dict, and so export and the golden references, do not change.

- Dropout in one pass, its mask drawn from a counter-based generator (below).
- DT's products (HF Conv1D) under autocast by oneDNN's linear, the MLP's ReLU fused into it as a
  post-op: aten's bf16 addmm with its bias and the ReLU after it made three passes over each
  output where this makes one; ReLU's backward is one C loop.
- DT's block (`dt_block`, under bf16 autocast): every pass between the products fused
  into one C loop each way. LayerNorm writes bfloat16 straight for the product after it
  (`_LnBf16`); attention's scale, causal and padding masks, softmax, dropout and casts run in one
  loop between two torch products on contiguous heads (`_Attn`); each residual add is fused with
  the dropout before it (`_ResidDrop`). The reference rounds through bfloat16 at the same points,
  so these are its function to bfloat16 rounding (the softmax's exp and float32 sums are not
  aten's), with the same dropout masks drawn in the same order.
- DT's block in float32 (`dt_block` without autocast, as `train --amp auto` trains on a CPU
  without bf16 products): the reference's LayerNorms, attention and products, the MLP's first
  product with its ReLU in place and ReLU's backward one C loop (`_LinearReluF32`), each residual
  add fused with the dropout before it (`_ResidDropF32`): the reference's arithmetic in its order,
  so its values bit for bit, with the same masks.
- DC's token mixer: three depthwise causal convolutions over the whole sequence of which each
  token keeps one (`Convolution.forward`), as one float32 C loop that computes only the kept
  outputs, forward and backward; `convolution_backward` was 30% of a DC step. Mamba's causal
  conv1d runs the same loop (one convolution).

The loops are built for this CPU with `#pragma omp simd` reductions and 512-bit vectors where it
has them (`cbuild`).

Dropout:

PyTorch's CPU dropout draws a Bernoulli mask from its generator at about 10 ns an element, then
multiplies in a second pass: in a DT training step that is 18% of the time. Here element i of
dropout call c keeps its value iff `hash(key_c, i) >= p * 2^32`, where `hash` is SplitMix64's
finaliser over `key_c + i * golden` (32 high bits) and `key_c` is the hash of (run seed, c); the
kept values are scaled by 1 / (1 - p) in float32. One C loop draws and applies the mask, and the
backward pass draws the same mask again from (key, i) instead of storing it. The float32 loop is
vectorised (the select written in integer ops: as a float ?: gcc left it a branch per element, 14x
slower on an AVX2 EPYC, and dropout was 10% of a float32 DT step).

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
#include <math.h>
#include <stddef.h>
#include <stdint.h>
"""
SOURCE += (
    cbuild.EXP_SOURCE
    + r"""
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
/* v where k, else +0.0f: a select in integer ops, which gcc vectorises where it leaves a float
   ?: (a conditional load or value) as a branch per element */
static inline float keep_f32(int k, float v) {
    union { float f; uint32_t u; } t = { v };
    t.u &= 0u - (uint32_t)(k != 0);
    return t.f;
}
void drop_f32(int64_t n, uint64_t key, uint32_t thr, float scale, const float* restrict x,
              float* restrict y) {
    #pragma omp simd
    for (int64_t i = 0; i < n; i++) y[i] = keep_f32(bits(key, i) >= thr, x[i] * scale);
}
/* ReLU's backward on float32, as threshold_backward(g, y, 0): g where !(y <= 0); gx may be g */
void relu_bwd_f32(int64_t n, const float* y, const float* g, float* gx) {
    #pragma omp simd
    for (int64_t i = 0; i < n; i++) gx[i] = keep_f32(!(y[i] <= 0.0f), g[i]);
}
/* the residual add after a float32 dropout, out = x + drop(y), in one pass (the backward is
   drop_f32 of the gradient) */
void resid_drop_fwd_f32(int64_t n, uint64_t key, uint32_t thr, float scale, const float* restrict x,
                        const float* restrict y, float* restrict out) {
    #pragma omp simd
    for (int64_t i = 0; i < n; i++) out[i] = x[i] + keep_f32(bits(key, i) >= thr, y[i] * scale);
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
/* GPT-2's attention weights (trajectory_gpt2.py under bf16 autocast) for R = batch x heads rows of
   T x T bfloat16 scores S, in one pass: w = bf16(S / div) where key j <= query i, else bf16(-1e4)
   (the masked_bias); + pad[b, j] (float32, (1 - mask) * -1e4); softmax over j in float32 (saved,
   A); dropout from (key, flat index) as FastDropout's on the (b, heads, T, T) float32 weights;
   rounded to bfloat16 for the product with v (P). */
void attn_fwd(int B, int NH, int T, float div, const uint16_t* restrict S, const float* restrict pad,
              uint64_t key, uint32_t thr, float scale, float* restrict A, uint16_t* restrict P) {
    const float neg = bf16_to_f32(f32_to_bf16(-1e4f));
    for (int b = 0; b < B; b++)
    for (int h = 0; h < NH; h++)
    for (int i = 0; i < T; i++) {
        size_t row = (((size_t)b * NH + h) * T + i) * T;
        const float* restrict pb = pad + (size_t)b * T;
        const uint16_t* restrict s = S + row;
        float* restrict a = A + row;
        float mx = -INFINITY;
        #pragma omp simd reduction(max:mx)
        for (int j = 0; j < T; j++) {
            float w = j <= i ? bf16_to_f32(f32_to_bf16(bf16_to_f32(s[j]) / div)) : neg;
            a[j] = w + pb[j];
            mx = a[j] > mx ? a[j] : mx;
        }
        float sum = 0.0f;
        #pragma omp simd reduction(+:sum)
        for (int j = 0; j < T; j++) { a[j] = exp_fast(a[j] - mx); sum += a[j]; }
        float inv = 1.0f / sum;
        #pragma omp simd
        for (int j = 0; j < T; j++) {
            a[j] *= inv;
            P[row + j] = bits(key, (int64_t)(row + j)) >= thr ? f32_to_bf16(a[j] * scale) : 0;
        }
    }
}
/* its backward from the bfloat16 gradient of P: dropout's (the same mask), softmax's in float32,
   rounded to bfloat16 at the add, zero where masked, / div in bfloat16: the gradient of S */
void attn_bwd(int B, int NH, int T, float div, const uint16_t* restrict gP, const float* restrict A,
              uint64_t key, uint32_t thr, float scale, uint16_t* restrict gS) {
    for (int b = 0; b < B; b++)
    for (int h = 0; h < NH; h++)
    for (int i = 0; i < T; i++) {
        size_t row = (((size_t)b * NH + h) * T + i) * T;
        const float* restrict a = A + row;
        const uint16_t* restrict gp = gP + row;
        float dot = 0.0f;
        #pragma omp simd reduction(+:dot)
        for (int j = 0; j < T; j++) {
            float g = bits(key, (int64_t)(row + j)) >= thr ? bf16_to_f32(gp[j]) * scale : 0.0f;
            dot += g * a[j];
        }
        #pragma omp simd
        for (int j = 0; j < T; j++) {
            float g = bits(key, (int64_t)(row + j)) >= thr ? bf16_to_f32(gp[j]) * scale : 0.0f;
            float gw = bf16_to_f32(f32_to_bf16(a[j] * (g - dot)));
            gS[row + j] = j <= i ? f32_to_bf16(gw / div) : 0;
        }
    }
}
/* LayerNorm over rows of H float32 values, written in bfloat16 (what the next product reads under
   autocast): y = bf16((x - mean) * rstd * gamma + beta); mean and rstd saved for the backward */
void ln_fwd_bf16(int64_t N, int H, float eps, const float* restrict x, const float* restrict gamma,
                 const float* restrict beta, uint16_t* restrict y, float* restrict mean,
                 float* restrict rstd) {
    for (int64_t r = 0; r < N; r++) {
        const float* restrict xr = x + r * H;
        float s = 0.0f;
        #pragma omp simd reduction(+:s)
        for (int h = 0; h < H; h++) s += xr[h];
        float mu = s / H, v = 0.0f;
        #pragma omp simd reduction(+:v)
        for (int h = 0; h < H; h++) v += (xr[h] - mu) * (xr[h] - mu);
        float rs = 1.0f / sqrtf(v / H + eps);
        mean[r] = mu;
        rstd[r] = rs;
        uint16_t* restrict yr = y + r * H;
        #pragma omp simd
        for (int h = 0; h < H; h++) yr[h] = f32_to_bf16((xr[h] - mu) * rs * gamma[h] + beta[h]);
    }
}
/* its backward from the bfloat16 gradient g: dx (float32), and dgamma, dbeta accumulated (zeroed by
   the caller) */
void ln_bwd_bf16(int64_t N, int H, const float* restrict x, const float* restrict gamma,
                 const float* restrict mean, const float* restrict rstd, const uint16_t* restrict g,
                 float* restrict dx, float* restrict dgamma, float* restrict dbeta) {
    for (int64_t r = 0; r < N; r++) {
        const float* restrict xr = x + r * H;
        const uint16_t* restrict gr = g + r * H;
        float mu = mean[r], rs = rstd[r], a = 0.0f, c = 0.0f;
        #pragma omp simd reduction(+:a, c)
        for (int h = 0; h < H; h++) {
            float gh = bf16_to_f32(gr[h]), xh = (xr[h] - mu) * rs, d = gh * gamma[h];
            a += d;
            c += d * xh;
            dgamma[h] += gh * xh;
            dbeta[h] += gh;
        }
        a /= H;
        c /= H;
        float* restrict dr = dx + r * H;
        #pragma omp simd
        for (int h = 0; h < H; h++) {
            float xh = (xr[h] - mu) * rs;
            dr[h] = rs * (bf16_to_f32(gr[h]) * gamma[h] - a - xh * c);
        }
    }
}
/* the residual add after a bfloat16 dropout: out = x + bf16(y * scale) where kept (float32), and
   its backward for y: bf16(bf16(g) * scale) where kept, as autograd casts g to y's dtype first */
void resid_drop_fwd(int64_t n, uint64_t key, uint32_t thr, float scale, const float* restrict x,
                    const uint16_t* restrict y, float* restrict out) {
    #pragma omp simd
    for (int64_t i = 0; i < n; i++)
        out[i] = x[i] + (bits(key, i) >= thr ? bf16_to_f32(f32_to_bf16(bf16_to_f32(y[i]) * scale)) : 0.0f);
}
void resid_drop_bwd(int64_t n, uint64_t key, uint32_t thr, float scale, const float* restrict g,
                    uint16_t* restrict gy) {
    #pragma omp simd
    for (int64_t i = 0; i < n; i++)
        gy[i] = bits(key, i) >= thr ? f32_to_bf16(bf16_to_f32(f32_to_bf16(g[i])) * scale) : 0;
}
/* the mask alone, for tests: 1 kept, 0 dropped */
void mask_u8(int64_t n, uint64_t key, uint32_t thr, uint8_t* restrict m) {
    for (int64_t i = 0; i < n; i++) m[i] = bits(key, i) >= thr;
}
"""
)

_lib = None
_tried = False
MASK64 = (1 << 64) - 1


def _load():
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    lib = cbuild.load("fastops", SOURCE, ["-fopenmp-simd", "-mprefer-vector-width=512"])
    if lib is None:
        return None
    i64, u64, u32, f32, vp = ctypes.c_int64, ctypes.c_uint64, ctypes.c_uint32, ctypes.c_float, ctypes.c_void_p
    lib.drop_f32.argtypes = [i64, u64, u32, f32, vp, vp]
    lib.drop_bf16.argtypes = [i64, u64, u32, f32, vp, vp]
    lib.mask_u8.argtypes = [i64, u64, u32, vp]
    lib.relu_bwd_bf16.argtypes = [i64, vp, vp, vp]
    lib.relu_bwd_f32.argtypes = [i64, vp, vp, vp]
    lib.resid_drop_fwd_f32.argtypes = [i64, u64, u32, f32, vp, vp, vp]
    i = ctypes.c_int
    lib.dwconv_fwd.argtypes = [i, i, i, i, i, vp, vp, vp, vp]
    lib.dwconv_bwd.argtypes = [i, i, i, i, i, vp, vp, vp, vp, vp, vp]
    lib.attn_fwd.argtypes = [i, i, i, f32, vp, vp, u64, u32, f32, vp, vp]
    lib.attn_bwd.argtypes = [i, i, i, f32, vp, vp, u64, u32, f32, vp]
    lib.ln_fwd_bf16.argtypes = [i64, i, f32, vp, vp, vp, vp, vp, vp]
    lib.ln_bwd_bf16.argtypes = [i64, i, vp, vp, vp, vp, vp, vp, vp, vp]
    lib.resid_drop_fwd.argtypes = [i64, u64, u32, f32, vp, vp, vp]
    lib.resid_drop_bwd.argtypes = [i64, u64, u32, f32, vp, vp]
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


# oneDNN's bfloat16 linear needs AVX-512 (an AVX2-only EPYC refuses it: "could not create a
# primitive descriptor"); there the product is aten's bf16 addmm, the one autocast itself runs,
# then the ReLU: the same function in two passes more
ONEDNN_BF16 = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


class _Linear(torch.autograd.Function):
    """y = act(x @ W + b) with W stored (in, out) as HF's Conv1D stores it, its products in
    bfloat16 as autocast's addmm makes them (float32 sums, a bfloat16 result), run by oneDNN's
    linear with the ReLU as its post-op (where oneDNN has bf16: `ONEDNN_BF16`): aten's bf16 addmm
    and the ReLU after it made three passes over the output where this makes one. The backward
    pass is autocast's: bfloat16 products, the input's gradient returned in the input's dtype and
    the parameters' in float32."""

    @staticmethod
    def forward(ctx, x, w, b, act):
        bf = torch.bfloat16
        n_in, n_out = w.shape
        x16, w16 = x.reshape(-1, n_in).to(bf), w.to(bf)
        if ONEDNN_BF16:
            y = torch.ops.mkldnn._linear_pointwise(x16, w16.t().contiguous(), b.to(bf), act, [], "")
        else:
            y = torch.addmm(b.to(bf), x16, w16)
            if act == "relu":
                y = y.relu_()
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


def _gated_scan_ok(mamba, u):
    """Whether Mamba's softplus, scan and gate can run as fastscan's one C loop (`scan_gated`):
    the fused scan asked for, built, and on CPU."""
    from . import fastscan

    return mamba.scan == "fused" and u.device.type == "cpu" and fastscan.available()


def mamba_forward(mamba, u):
    """dmamba.Mamba's forward with its causal depthwise conv1d as the C loop on (b, L, E), without
    the two transposes and the padded tail the reference's nn.Conv1d makes. With the fused scan,
    the softplus of dt_proj's output, the scan and the gate y * silu(z) are one C loop each way
    (`fastscan.scan_gated`, float32), which saves no y and no delta for backward."""
    from . import fastscan
    from .dmamba import selective_scan

    b, L, _ = u.shape
    x, z = mamba.in_proj(u).chunk(2, dim=-1)
    w = mamba.conv1d.weight[:, 0, :].t()[None]  # (1, W, E)
    with torch.autocast("cpu", enabled=False):
        x = _DwConv.apply(x.float(), w.float(), mamba.conv1d.bias[None].float())
    x = F.silu(x)
    dt, B, C = torch.split(mamba.x_proj(x), [mamba.dt_rank, mamba.d_state, mamba.d_state], dim=-1)
    A = -torch.exp(mamba.A_log.float())
    if _gated_scan_ok(mamba, u):
        delta_raw = mamba.dt_proj(dt)
        with torch.autocast("cpu", enabled=False):
            y = fastscan.scan_gated(x, delta_raw, A, B, C, mamba.D, z)
        return mamba.out_proj(y)
    delta = F.softplus(mamba.dt_proj(dt))
    y = selective_scan(x, delta, A, B, C, mamba.D, mamba.scan)
    return mamba.out_proj(y * F.silu(z))


def speed_up(model, rng):
    """Swap the fast kernels into `model` in place: every nn.Dropout becomes a FastDropout drawing
    from `rng` (in the model's mode), DT's blocks `dt_block`, DC's mixer and Mamba's conv1d their
    C loop. Parameters,
    buffers and the state dict are untouched. Returns the names of what was swapped (empty when
    the kernels cannot be built: the model then trains on PyTorch's own ops)."""
    from . import dc, dmamba, dt

    if not available():
        return []
    done = []
    for parent_name, parent in list(model.named_modules()):
        for name, child in list(parent.named_children()):
            if type(child) is nn.Dropout:
                setattr(parent, name, FastDropout(child.p, rng).train(child.training))
                done.append(f"{parent_name}.{name}".lstrip("."))
        if isinstance(parent, dc.Convolution):
            parent.forward = types.MethodType(dc_mixer, parent)
            done.append(parent_name)
        if isinstance(parent, dmamba.Mamba):
            parent.forward = types.MethodType(mamba_forward, parent)
            done.append(parent_name)
    for name, block in model.named_modules():  # after the loop above has swapped its dropouts
        if isinstance(block, dt.Block):
            block.forward = types.MethodType(dt_block, block)
            done.append(f"{name}.fused")
    return done


class _Attn(torch.autograd.Function):
    """GPT-2's attention core under bf16 autocast, from the fused qkv (b, T, 3H) bfloat16 and the
    padding mask's additive term (b, T) to the merged heads (b, T, H): the two products by torch
    in bfloat16, everything between them (scale, causal mask, padding, softmax, dropout, the casts)
    one C pass each way (`attn_fwd`, `attn_bwd`)."""

    @staticmethod
    def forward(ctx, qkv, pad, n_head, key, p):
        b, T, H3 = qkv.shape
        H = H3 // 3
        hd = H // n_head
        # contiguous heads: bf16 batched products on strided operands cost 2-3x a copy and a
        # contiguous product
        q, k, v = (t.reshape(b, T, n_head, hd).transpose(1, 2).contiguous() for t in qkv.split(H, dim=2))
        S = torch.matmul(q, k.transpose(-1, -2))
        A = torch.empty(S.shape, dtype=torch.float32)
        P = torch.empty_like(S)
        thr, scale = threshold(p), 1.0 / (1.0 - p)  # p = 0: every element kept, scale 1
        div = float(hd) ** 0.5
        _lib.attn_fwd(b, n_head, T, div, S.data_ptr(), pad.data_ptr(), key, thr, scale, A.data_ptr(), P.data_ptr())
        ctx.save_for_backward(q, k, v, A, P)
        ctx.args = (n_head, key, thr, scale, div)
        return torch.matmul(P, v).transpose(1, 2).reshape(b, T, H)

    @staticmethod
    def backward(ctx, gO):
        q, k, v, A, P = ctx.saved_tensors
        n_head, key, thr, scale, div = ctx.args
        b, _, T, hd = q.shape
        H = n_head * hd
        gO = gO.to(torch.bfloat16).reshape(b, T, n_head, hd).transpose(1, 2).contiguous()
        gP = torch.matmul(gO, v.transpose(-1, -2))
        gv = torch.matmul(P.transpose(-1, -2), gO)
        gS = torch.empty_like(gP)
        _lib.attn_bwd(b, n_head, T, div, gP.data_ptr(), A.data_ptr(), key, thr, scale, gS.data_ptr())
        gq = torch.matmul(gS, k)
        gk = torch.matmul(gS.transpose(-1, -2), q)
        g = torch.cat([t.transpose(1, 2).reshape(b, T, H) for t in (gq, gk, gv)], dim=2)
        return g, None, None, None, None


class _LnBf16(torch.autograd.Function):
    """LayerNorm of a float32 (..., H) tensor written in bfloat16, autocast's input to the product
    after it: one pass where the reference's LayerNorm and the product's cast made two. The
    backward takes the product's bfloat16 input gradient as it comes (the reference casts it to
    float32 first: the same values)."""

    @staticmethod
    def forward(ctx, x, gamma, beta, eps):
        x = x.float().contiguous()
        H = x.shape[-1]
        n = x.numel() // H
        y = torch.empty(x.shape, dtype=torch.bfloat16)
        mean, rstd = torch.empty(n), torch.empty(n)
        g32, b32 = gamma.float().contiguous(), beta.float().contiguous()
        _lib.ln_fwd_bf16(
            n, H, eps, x.data_ptr(), g32.data_ptr(), b32.data_ptr(), y.data_ptr(), mean.data_ptr(), rstd.data_ptr()
        )
        ctx.save_for_backward(x, g32, mean, rstd)
        return y

    @staticmethod
    def backward(ctx, g):
        x, g32, mean, rstd = ctx.saved_tensors
        g = g.to(torch.bfloat16).contiguous()
        H = x.shape[-1]
        dx, dgamma, dbeta = torch.empty_like(x), torch.zeros(H), torch.zeros(H)
        _lib.ln_bwd_bf16(
            x.numel() // H,
            H,
            x.data_ptr(),
            g32.data_ptr(),
            mean.data_ptr(),
            rstd.data_ptr(),
            g.data_ptr(),
            dx.data_ptr(),
            dgamma.data_ptr(),
            dbeta.data_ptr(),
        )
        return dx, dgamma, dbeta, None


class _ResidDrop(torch.autograd.Function):
    """x + dropout(y) for the float32 residual x and a bfloat16 product y, as autocast computes it
    (the dropout in bfloat16, the add in float32), in one pass; the mask from (key, index) as
    FastDropout's on y."""

    @staticmethod
    def forward(ctx, x, y, key, p):
        x, y = x.float().contiguous(), y.to(torch.bfloat16).contiguous()
        thr, scale = threshold(p), 1.0 / (1.0 - p)  # p = 0: every element kept, scale 1
        out = torch.empty_like(x)
        _lib.resid_drop_fwd(x.numel(), key, thr, scale, x.data_ptr(), y.data_ptr(), out.data_ptr())
        ctx.args = (key, thr, scale)
        return out

    @staticmethod
    def backward(ctx, g):
        key, thr, scale = ctx.args
        g = g.float().contiguous()
        gy = torch.empty(g.shape, dtype=torch.bfloat16)
        _lib.resid_drop_bwd(g.numel(), key, thr, scale, g.data_ptr(), gy.data_ptr())
        return g, gy, None, None


class _LinearReluF32(torch.autograd.Function):
    """relu(x @ W + b) in float32, W stored (in, out) as HF's Conv1D stores it: the reference's
    arithmetic (addmm, then ReLU) with the ReLU in place on the product, a (3840, 512) buffer less
    a call (a fresh buffer of that size costs more in page faults than its pass: 2048 of them at
    ~5 us each on a VM). oneDNN's f32 linear with the ReLU as its post-op gives the same values but
    measured 3-7% slower than this on an AVX2 EPYC (its weight transposed per call). The backward:
    ReLU's mask in one C pass (`relu_bwd_f32`, as threshold_backward), the products aten's mm as
    addmm's backward runs them and the bias gradient their sum: the reference's gradients."""

    @staticmethod
    def forward(ctx, x, w, b):
        n_in, n_out = w.shape
        x2 = x.reshape(-1, n_in)
        y = torch.addmm(b, x2, w).relu_()
        ctx.save_for_backward(x2, w, y)
        ctx.shape = x.shape
        return y.view(*x.shape[:-1], n_out)

    @staticmethod
    def backward(ctx, g):
        x2, w, y = ctx.saved_tensors
        g = g.reshape(y.shape).contiguous()
        gr = torch.empty_like(g)
        _lib.relu_bwd_f32(g.numel(), y.data_ptr(), g.data_ptr(), gr.data_ptr())
        return (gr @ w.t()).view(ctx.shape), x2.t() @ gr, gr.sum(0)


class _ResidDropF32(torch.autograd.Function):
    """x + dropout(y) in float32 in one pass (`resid_drop_fwd_f32`), the mask from (key, index)
    as FastDropout's on y; the backward is FastDropout's."""

    @staticmethod
    def forward(ctx, x, y, key, p):
        x, y = x.contiguous(), y.contiguous()
        thr, scale = threshold(p), 1.0 / (1.0 - p)  # p = 0: every element kept, scale 1
        out = torch.empty_like(x)
        _lib.resid_drop_fwd_f32(x.numel(), key, thr, scale, x.data_ptr(), y.data_ptr(), out.data_ptr())
        ctx.key, ctx.p = key, p
        return out

    @staticmethod
    def backward(ctx, g):
        return g, _apply(g, ctx.key, ctx.p), None, None


def _draw(drop):
    """(key, p) for a FastDropout's next call, (0, 0) when it is off (eval, or p = 0)."""
    return (drop.rng.next_key(), drop.p) if drop.training and drop.p > 0 else (0, 0.0)


def dt_block(block, x, attention_mask):
    """dt.Block's forward under CPU bf16 autocast: LayerNorms written in bfloat16 for the products
    (`_LnBf16`), the products `_Linear` (a ReLU fused into the first of the MLP's), attention's
    core `_Attn`, and each residual add fused with its dropout (`_ResidDrop`). Dropout masks come
    from the block's FastDropouts in the reference's order (attention, residual, MLP), each over
    the same tensor and elements. Without autocast, `_dt_block_f32`; under another autocast dtype
    or off the CPU, the reference's forward."""
    if x.device.type != "cpu":
        return type(block).forward(block, x, attention_mask)
    if not torch.is_autocast_enabled("cpu"):
        return _dt_block_f32(block, x, attention_mask)
    if torch.get_autocast_dtype("cpu") != torch.bfloat16:
        return type(block).forward(block, x, attention_mask)
    attn, mlp = block.attn, block.mlp
    b, T = x.shape[0], x.shape[1]
    pad = torch.zeros(b, T) if attention_mask is None else attention_mask.float().reshape(b, T).contiguous()
    h = _LnBf16.apply(x, block.ln_1.weight, block.ln_1.bias, block.ln_1.eps)
    qkv = _Linear.apply(h, attn.c_attn.weight, attn.c_attn.bias, "none")
    a = _Attn.apply(qkv, pad, attn.n_head, *_draw(attn.attn_dropout))
    y = _Linear.apply(a, attn.c_proj.weight, attn.c_proj.bias, "none")
    x = _ResidDrop.apply(x, y, *_draw(attn.resid_dropout))
    h = _LnBf16.apply(x, block.ln_2.weight, block.ln_2.bias, block.ln_2.eps)
    if mlp.act is F.relu:
        h = _Linear.apply(h, mlp.c_fc.weight, mlp.c_fc.bias, "relu")
    else:
        h = mlp.act(_Linear.apply(h, mlp.c_fc.weight, mlp.c_fc.bias, "none"))
    y = _Linear.apply(h, mlp.c_proj.weight, mlp.c_proj.bias, "none")
    return _ResidDrop.apply(x, y, *_draw(mlp.dropout))


def _dt_block_f32(block, x, attention_mask):
    """dt.Block's forward in float32 (no autocast: a CPU without bf16 products): the reference's
    LayerNorms, attention and products, but the MLP's first product and its ReLU `_LinearReluF32`
    and each residual add fused with its dropout (`_ResidDropF32`). The same arithmetic in the same
    order, with the same dropout masks drawn in the same order."""
    if x.dtype != torch.float32:
        return type(block).forward(block, x, attention_mask)
    attn, mlp = block.attn, block.mlp
    q, k, v = attn.c_attn(block.ln_1(x)).split(attn.split_size, dim=2)
    a = attn._attn(attn.split_heads(q), attn.split_heads(k, k=True), attn.split_heads(v), attention_mask)
    x = _ResidDropF32.apply(x, attn.c_proj(attn.merge_heads(a)), *_draw(attn.resid_dropout))
    h = block.ln_2(x)
    if mlp.act is F.relu:
        h = _LinearReluF32.apply(h, mlp.c_fc.weight, mlp.c_fc.bias)
    else:
        h = mlp.act(mlp.c_fc(h))
    return _ResidDropF32.apply(x, mlp.c_proj(h), *_draw(mlp.dropout))
