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
"""

import ctypes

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
        for (int l = L - 1; l >= 0; l--) {
            size_t t = (size_t)i * L + l;
            const float* restrict xl = x + t * E; const float* restrict dl = d + t * E;
            const float* restrict gl = gy + t * E;
            float* restrict gxl = gx + t * E; float* restrict gdl = gd + t * E;
            for (int e = 0; e < E; e++) { gxl[e] = gl[e] * D[e]; gD[e] += gl[e] * xl[e]; gdl[e] = 0.f; }
            for (int n = 0; n < N; n++) {
                const float* restrict a = At + (size_t)n * E;
                float* restrict ga = gAt + (size_t)n * E;
                const float* restrict Hl = H + ((size_t)l * N + n) * E;
                const float* restrict Hp = l > 0 ? H + ((size_t)(l - 1) * N + n) * E : 0;
                float* restrict dhn = dh + (size_t)n * E;
                float bn = B[t * N + n], cn = C[t * N + n], gc = 0.f, gb = 0.f;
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
                gC[t * N + n] += gc;
                gB[t * N + n] += gb;
            }
        }
    }
}
"""
)

_lib = None
_tried = False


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
