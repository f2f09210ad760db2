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
