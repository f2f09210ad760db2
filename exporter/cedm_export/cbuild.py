"""C kernels for CPU training, compiled with the system C compiler on first use and loaded with
ctypes. Each library is cached in `CEDM_CACHE` (default: the repository's target/<name>, or
~/.cache/cedm_export for an installed package), keyed by its source, the flags and the CPU
model, since `-march=native` builds for this machine only. Without a compiler `load` returns
None and the caller falls back to PyTorch."""

import ctypes
import hashlib
import os
import platform
import subprocess
from pathlib import Path

FLAGS = ["-O3", "-march=native", "-fPIC", "-shared"]

# exp(x) for the kernels' x <= 0 (softmax shifted by its max, Mamba's d A), inline so that it
# vectorises 16 to a register where libm's expf is a call: Cody-Waite reduction by ln 2 and a
# degree-6 polynomial, within 2 ulp of expf; exactly 0 below -87.3 (where expf underflows); x above
# 88 is clamped. `rintf` rounds to nearest even and vectorises with or without -ffast-math.
EXP_SOURCE = r"""
static inline float exp_fast(float x) {
    float xc = x < -87.3f ? -87.3f : (x > 88.0f ? 88.0f : x);
    float n = __builtin_rintf(xc * 1.44269504088896341f);
    float r = xc - n * 0.693145751953125f;
    r = r - n * 1.428606765330187045e-06f;
    float p = 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    union { unsigned u; float f; } s = { (unsigned)((int)n + 127) << 23 };
    return x < -87.3f ? 0.0f : p * s.f;
}
"""


def cpu_model():
    """The CPU's model name (/proc/cpuinfo), as every figure and result line quotes it."""
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                return ln.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load(name, source, extra_flags=()):
    """The compiled `source` as a ctypes.CDLL, or None when it cannot be built."""
    repo = Path(__file__).resolve().parents[2]
    default = repo / "target" / name if (repo / "Cargo.toml").exists() else Path.home() / ".cache" / "cedm_export"
    cache = Path(os.environ.get("CEDM_CACHE", default))
    flags = [*FLAGS, *extra_flags]
    tag = hashlib.sha256((source + " ".join(flags) + cpu_model()).encode()).hexdigest()[:16]
    so = cache / f"{name}-{tag}.so"
    try:
        if not so.exists():
            cache.mkdir(parents=True, exist_ok=True)
            src = cache / f"{name}-{tag}.c"
            src.write_text(source)
            tmp = so.with_name(so.name + f".{os.getpid()}.tmp")
            cc = os.environ.get("CC", "cc")
            subprocess.run([cc, *flags, "-o", str(tmp), str(src), "-lm"], check=True, capture_output=True, timeout=120)
            os.replace(tmp, so)
        return ctypes.CDLL(str(so))
    except (OSError, subprocess.SubprocessError):
        return None
