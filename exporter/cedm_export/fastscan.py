"""The selective scan for CPU training as one fused C loop (forward and backward), called through
ctypes: the PyTorch loop over 3K tokens records ~20 autograd nodes per token and runs a DMamba
training step in about 1.5 s on one core; this runs it in a fraction of that.

The C source below is compiled with the system C compiler on first use into a cache folder
(`CEDM_CACHE`; default the repository's target/fastscan, or ~/.cache/cedm_export for an
installed package), keyed by the source, the flags and the CPU model. Without a compiler `available()` is False
and training falls back to the PyTorch loop. Only training uses it; inference and the golden
references use dmamba.selective_scan's 'sequential' loop. Equality with that loop (outputs and
every gradient) is tested in tests/test_train.py.

Shapes: x, delta (b, L, E); A (E, N); B, C (b, L, N); D (E); float32, contiguous.

`scan_gated(x, delta_raw, A, B, C, D, z)` is Mamba's softplus, scan and gate in the same loops:
`scan(x, softplus(delta_raw), A, B, C, D) * silu(z)` (fastops.mamba_forward trains with it), the
softplus and the gate per sequence in cache, and backward recomputing each sequence's y with its
states, so neither y nor delta is saved. z may be the strided half of in_proj's output.
"""

import ctypes
import threading

import torch

from . import cbuild

SOURCE = r"""
#include <math.h>
#include <string.h>
"""
SOURCE += (
    cbuild.EXP_SOURCE
    + r"""
/* Vectorised over the E channels (contiguous in x, delta, y). At = A transposed (N, E).
   h_l = exp(d_l A) h_{l-1} + d_l B_l x_l;  y_l = C_l . h_l + D x_l.
   One sequence (L steps), its states into H (L, N, E): 1 MB at the references' sizes, so it stays
   in cache. The states of a whole batch (63 MB a layer) are never stored: backward recomputes
   each sequence's before its reverse pass, which costs less than writing and faulting in the
   batch's (measured: a fresh 63 MB buffer a call was 60% of the forward pass). */
static void seq_fwd(int L, int E, int N, const float* restrict x, const float* restrict d,
                    const float* restrict At, const float* restrict B, const float* restrict C,
                    const float* restrict D, float* restrict y, float* restrict H) {
    for (int l = 0; l < L; l++) {
        const float* restrict xl = x + (size_t)l * E; const float* restrict dl = d + (size_t)l * E;
        float* restrict yl = y + (size_t)l * E;
        for (int e = 0; e < E; e++) yl[e] = D[e] * xl[e];
        for (int n = 0; n < N; n++) {
            const float* restrict a = At + (size_t)n * E;
            float* restrict Hl = H + ((size_t)l * N + n) * E;
            float bn = B[(size_t)l * N + n], cn = C[(size_t)l * N + n];
            if (l == 0) {
                for (int e = 0; e < E; e++) {
                    float h = dl[e] * bn * xl[e];
                    Hl[e] = h;
                    yl[e] += cn * h;
                }
            } else {
                const float* restrict Hp = H + ((size_t)(l - 1) * N + n) * E;
                for (int e = 0; e < E; e++) {
                    float h = exp_fast(dl[e] * a[e]) * Hp[e] + dl[e] * bn * xl[e];
                    Hl[e] = h;
                    yl[e] += cn * h;
                }
            }
        }
    }
}
/* H is scratch (L, N, E) */
void scan_fwd(int b, int L, int E, int N, const float* restrict x, const float* restrict d,
              const float* restrict At, const float* restrict B, const float* restrict C,
              const float* restrict D, float* restrict y, float* restrict H) {
    for (int i = 0; i < b; i++) {
        size_t o = (size_t)i * L * E, on = (size_t)i * L * N;
        seq_fwd(L, E, N, x + o, d + o, At, B + on, C + on, D, y + o, H);
    }
}
/* Reverse-time adjoint of one sequence's seq_fwd, its states H (L, N, E) already recomputed;
   dh (N, E) zeroed; gx, gd written, gAt, gB, gC, gD accumulated. */
static void seq_bwd(int L, int E, int N, const float* restrict x, const float* restrict d,
                    const float* restrict At, const float* restrict B, const float* restrict C,
                    const float* restrict D, const float* restrict gy, float* restrict gx,
                    float* restrict gd, float* restrict gAt, float* restrict gB, float* restrict gC,
                    float* restrict gD, float* restrict dh, const float* restrict H) {
    for (int l = L - 1; l >= 0; l--) {
        const float* restrict xl = x + (size_t)l * E; const float* restrict dl = d + (size_t)l * E;
        const float* restrict gl = gy + (size_t)l * E;
        float* restrict gxl = gx + (size_t)l * E; float* restrict gdl = gd + (size_t)l * E;
        for (int e = 0; e < E; e++) { gxl[e] = gl[e] * D[e]; gD[e] += gl[e] * xl[e]; gdl[e] = 0.f; }
        for (int n = 0; n < N; n++) {
            const float* restrict a = At + (size_t)n * E;
            float* restrict ga = gAt + (size_t)n * E;
            const float* restrict Hl = H + ((size_t)l * N + n) * E;
            const float* restrict Hp = l > 0 ? H + ((size_t)(l - 1) * N + n) * E : 0;
            float* restrict dhn = dh + (size_t)n * E;
            float bn = B[(size_t)l * N + n], cn = C[(size_t)l * N + n], gc = 0.f, gb = 0.f;
            for (int e = 0; e < E; e++) {
                gc += gl[e] * Hl[e];
                float s = dhn[e] + gl[e] * cn;            /* dL/dh_l */
                float dx = dl[e] * xl[e];
                gb += s * dx;                              /* through d B x */
                gxl[e] += s * dl[e] * bn;
                float hp = Hp ? Hp[e] : 0.f;
                float g = exp_fast(dl[e] * a[e]);
                float gdA = s * hp * g;                    /* through exp(d A) h_{l-1} */
                gdl[e] += s * bn * xl[e] + gdA * a[e];
                ga[e] += gdA * dl[e];
                dhn[e] = s * g;                            /* to h_{l-1} */
            }
            gC[(size_t)l * N + n] += gc;
            gB[(size_t)l * N + n] += gb;
        }
    }
}
/* Reverse-time adjoint of scan_fwd; scratch: dh (N, E), H (L, N, E), ys (L, E); gradients
   accumulate into zeroed outputs. */
void scan_bwd(int b, int L, int E, int N, const float* restrict x, const float* restrict d,
              const float* restrict At, const float* restrict B, const float* restrict C,
              const float* restrict D, const float* restrict gy, float* restrict gx,
              float* restrict gd, float* restrict gAt, float* restrict gB, float* restrict gC,
              float* restrict gD, float* restrict dh, float* restrict H, float* restrict ys) {
    for (int i = 0; i < b; i++) {
        size_t o = (size_t)i * L * E, on = (size_t)i * L * N;
        seq_fwd(L, E, N, x + o, d + o, At, B + on, C + on, D, ys, H);
        memset(dh, 0, sizeof(float) * (size_t)N * E);
        seq_bwd(L, E, N, x + o, d + o, At, B + on, C + on, D, gy + o, gx + o, gd + o, gAt, gB + on,
                gC + on, gD, dh, H);
    }
}

/* The gated scan: out = y * silu(z), y the scan of delta = softplus(r).
   log1p(t) for t in [0, 1], inline so that it vectorises: t above sqrt 2 - 1 is halved as 1 + t
   (exactly, from t), then Cephes' logf polynomial on [sqrt(1/2) - 1, sqrt 2 - 1]; never forms
   1 + t, so small t keeps its digits. */
static inline float log1p_fast(float t) {
    float big = t > 0.41421356f ? 1.0f : 0.0f;
    float f = big > 0.f ? 0.5f * t - 0.5f : t;
    float z = f * f;
    float p = 7.0376836292e-2f;
    p = p * f - 1.1514610310e-1f;
    p = p * f + 1.1676998740e-1f;
    p = p * f - 1.2420140846e-1f;
    p = p * f + 1.4249322787e-1f;
    p = p * f - 1.6668057665e-1f;
    p = p * f + 2.0000714765e-1f;
    p = p * f - 2.4999993993e-1f;
    p = p * f + 3.3333331174e-1f;
    float y = p * f * z - 2.12194440e-4f * big - 0.5f * z;
    return f + y + 0.693359375f * big;
}
/* torch's softplus (beta 1, threshold 20: r above 20 is r, else log1p(exp(r))), as
   max(r, 0) + log1p(exp(-|r|)), t = exp(-|r|) */
static inline float softplus_t(float v, float t) {
    return v > 20.f ? v : fmaxf(v, 0.f) + log1p_fast(t);
}
/* One sequence's n = L E elements: d = softplus(r) */
static void seq_softplus(int n, const float* restrict r, float* restrict d) {
    for (int k = 0; k < n; k++) d[k] = softplus_t(r[k], exp_fast(-fabsf(r[k])));
}
/* ... and its derivative sg = sigmoid(r) (1 above the threshold), from the same exp */
static void seq_softplus_sig(int n, const float* restrict r, float* restrict d, float* restrict sg) {
    for (int k = 0; k < n; k++) {
        float v = r[k], t = exp_fast(-fabsf(v)), inv = 1.0f / (1.0f + t);
        d[k] = softplus_t(v, t);
        sg[k] = v > 20.f ? 1.f : (v >= 0.f ? inv : t * inv);
    }
}
/* x, r (b, L, E), z rows of E at stride zs; out (b, L, E). Scratch: H (L, N, E), d (L, E). */
void gscan_fwd(int b, int L, int E, int N, int zs, const float* restrict x, const float* restrict r,
               const float* restrict At, const float* restrict B, const float* restrict C,
               const float* restrict D, const float* restrict z, float* restrict out,
               float* restrict H, float* restrict d) {
    for (int i = 0; i < b; i++) {
        size_t o = (size_t)i * L * E, on = (size_t)i * L * N;
        seq_softplus(L * E, r + o, d);
        seq_fwd(L, E, N, x + o, d, At, B + on, C + on, D, out + o, H);
        for (int l = 0; l < L; l++) {
            const float* restrict zl = z + ((size_t)i * L + l) * zs;
            float* restrict ol = out + o + (size_t)l * E;
            for (int e = 0; e < E; e++) ol[e] *= zl[e] / (1.0f + exp_fast(-zl[e]));
        }
    }
}
/* Adjoint of gscan_fwd: gout (b, L, E) in; gx, gr, gz (b, L, E) written, gAt, gB, gC, gD
   accumulate into zeroed outputs. Each sequence's y is recomputed (ys), so no y is saved; the
   scan's gradient gy = gout silu(z) and delta's gd go through scratch. Scratch: dh (N, E),
   H (L, N, E), ys, d, sg, gy (L, E). */
void gscan_bwd(int b, int L, int E, int N, int zs, const float* restrict x, const float* restrict r,
               const float* restrict At, const float* restrict B, const float* restrict C,
               const float* restrict D, const float* restrict z, const float* restrict gout,
               float* restrict gx, float* restrict gr, float* restrict gAt, float* restrict gB,
               float* restrict gC, float* restrict gD, float* restrict gz, float* restrict dh,
               float* restrict H, float* restrict ys, float* restrict d, float* restrict sg,
               float* restrict gy) {
    for (int i = 0; i < b; i++) {
        size_t o = (size_t)i * L * E, on = (size_t)i * L * N;
        seq_softplus_sig(L * E, r + o, d, sg);
        seq_fwd(L, E, N, x + o, d, At, B + on, C + on, D, ys, H);
        for (int l = 0; l < L; l++) {
            const float* restrict zl = z + ((size_t)i * L + l) * zs;
            const float* restrict go = gout + o + (size_t)l * E;
            const float* restrict yl = ys + (size_t)l * E;
            float* restrict gyl = gy + (size_t)l * E;
            float* restrict gzl = gz + o + (size_t)l * E;
            for (int e = 0; e < E; e++) {
                float v = zl[e], s = 1.0f / (1.0f + exp_fast(-v));
                gyl[e] = go[e] * v * s;                                /* gout silu(z) */
                gzl[e] = go[e] * yl[e] * s * (1.0f + v * (1.0f - s));  /* gout y silu'(z) */
            }
        }
        memset(dh, 0, sizeof(float) * (size_t)N * E);
        seq_bwd(L, E, N, x + o, d, At, B + on, C + on, D, gy, gx + o, gr + o, gAt, gB + on, gC + on,
                gD, dh, H);
        for (int k = 0; k < L * E; k++) gr[o + k] *= sg[k];             /* softplus' */
    }
}
"""
)

_lib = None
_tried = False
_local = threading.local()  # the gated scan's scratch, one set a thread


def _load():
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    # the source and flags are the cache key: -ffast-math stays this kernel's own
    lib = cbuild.load("fastscan", SOURCE, ["-ffast-math", "-mprefer-vector-width=512"])
    if lib is None:
        return None
    fp = ctypes.POINTER(ctypes.c_float)
    i = ctypes.c_int
    lib.scan_fwd.argtypes = [i, i, i, i] + [fp] * 8
    lib.scan_bwd.argtypes = [i, i, i, i] + [fp] * 16
    lib.gscan_fwd.argtypes = [i, i, i, i, i] + [fp] * 10
    lib.gscan_bwd.argtypes = [i, i, i, i, i] + [fp] * 21
    _lib = lib
    return lib


def available():
    return _load() is not None


def _p(t):
    return ctypes.cast(t.data_ptr(), ctypes.POINTER(ctypes.c_float))


class _Scan(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, delta, A, B, C, D):
        x, delta, B, C, D = (v.detach().float().contiguous() for v in (x, delta, B, C, D))
        At = A.detach().float().t().contiguous()  # (N, E)
        b, L, E = x.shape
        N = At.shape[0]
        y = torch.empty(b, L, E)
        H = torch.empty(L, N, E)  # one sequence's states (scratch)
        _lib.scan_fwd(b, L, E, N, _p(x), _p(delta), _p(At), _p(B), _p(C), _p(D), _p(y), _p(H))
        ctx.save_for_backward(x, delta, At, B, C, D)
        return y

    @staticmethod
    def backward(ctx, gy):
        x, delta, At, B, C, D = ctx.saved_tensors
        gy = gy.float().contiguous()
        b, L, E = x.shape
        N = At.shape[0]
        gx, gd = torch.empty_like(x), torch.empty_like(delta)
        gAt, gB, gC, gD = torch.zeros_like(At), torch.zeros_like(B), torch.zeros_like(C), torch.zeros_like(D)
        dh, H, ys = torch.empty(N, E), torch.empty(L, N, E), torch.empty(L, E)
        _lib.scan_bwd(
            b,
            L,
            E,
            N,
            _p(x),
            _p(delta),
            _p(At),
            _p(B),
            _p(C),
            _p(D),
            _p(gy),
            _p(gx),
            _p(gd),
            _p(gAt),
            _p(gB),
            _p(gC),
            _p(gD),
            _p(dh),
            _p(H),
            _p(ys),
        )
        return gx, gd, gAt.t(), gB, gC, gD


def scan(x, delta, A, B, C, D):
    """The fused selective scan (differentiable); the caller checks `available()` first."""
    if _load() is None:
        raise RuntimeError("the fused scan could not be compiled; use dmamba.selective_scan")
    return _Scan.apply(x, delta, A, B, C, D)


def _scratch(L, N, E):
    """One sequence's scratch for the gated scan, (L, N, E) states and (L, E) rows, kept from
    call to call (a thread's own; only a C call, which never nests, uses it)."""
    key = (L, N, E)
    s = getattr(_local, "scratch", None)
    if s is None or s[0] != key:
        s = (key, torch.empty(L, N, E), torch.empty(N, E), *(torch.empty(L, E) for _ in range(4)))
        _local.scratch = s
    return s[1:]  # H, dh, ys, d, sg, gy


def _rows(z):
    """z (b, L, E) float32 as a pointer's rows: (tensor, row stride), copied only when its rows
    are not evenly spaced runs of E (the chunk of in_proj's output that Mamba's z is, is)."""
    b, L, E = z.shape
    if z.stride(2) == 1 and z.stride(0) == L * z.stride(1) and z.stride(1) >= E:
        return z, z.stride(1)
    return z.contiguous(), E


class _GatedScan(torch.autograd.Function):
    """out = selective_scan(x, softplus(delta_raw), A, B, C, D) * silu(z) in one C loop each way:
    softplus (torch's, threshold 20) and the gate are computed in the scan's per-sequence loop,
    and backward recomputes each sequence's y with its states, so only the inputs are saved."""

    @staticmethod
    def forward(ctx, x, delta_raw, A, B, C, D, z):
        x, r, B, C, D = (v.detach().float().contiguous() for v in (x, delta_raw, B, C, D))
        z, zs = _rows(z.detach().float())
        At = A.detach().float().t().contiguous()  # (N, E)
        b, L, E = x.shape
        N = At.shape[0]
        out = torch.empty(b, L, E)
        H, _, _, d, _, _ = _scratch(L, N, E)
        _lib.gscan_fwd(b, L, E, N, zs, *map(_p, (x, r, At, B, C, D, z, out, H, d)))
        ctx.save_for_backward(x, r, At, B, C, D, z)
        ctx.zs = zs
        return out

    @staticmethod
    def backward(ctx, gout):
        x, r, At, B, C, D, z = ctx.saved_tensors
        gout = gout.float().contiguous()
        b, L, E = x.shape
        N = At.shape[0]
        gx, gr, gz = torch.empty_like(x), torch.empty_like(r), torch.empty_like(x)
        gAt, gB, gC, gD = torch.zeros_like(At), torch.zeros_like(B), torch.zeros_like(C), torch.zeros_like(D)
        H, dh, ys, d, sg, gy = _scratch(L, N, E)
        ptrs = (x, r, At, B, C, D, z, gout, gx, gr, gAt, gB, gC, gD, gz, dh, H, ys, d, sg, gy)
        _lib.gscan_bwd(b, L, E, N, ctx.zs, *map(_p, ptrs))
        return gx, gr, gAt.t(), gB, gC, gD, gz


def scan_gated(x, delta_raw, A, B, C, D, z):
    """`scan(x, softplus(delta_raw), A, B, C, D) * silu(z)` as one fused C loop (differentiable;
    float32 out), softplus as torch's F.softplus (beta 1, threshold 20); the caller checks
    `available()` first."""
    if _load() is None:
        raise RuntimeError("the fused scan could not be compiled; use dmamba.selective_scan")
    return _GatedScan.apply(x, delta_raw, A, B, C, D, z)
