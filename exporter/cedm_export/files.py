"""Writing files so that nothing is lost: each is written to a temporary file in its own folder
and renamed over its final name only once it is whole. An interrupted or failed write leaves the
old file (or none) under the final name, and no temporary file behind. JSON (configs, metadata,
logs) is made by `json_text`, which refuses NaN and Infinity rather than write invalid JSON."""

import errno
import json
import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from .errors import CedmError

# below this much free space a failed write is taken for a full disk, whatever the writer's words
# (torch.save says "inline_container.cc ... file write failed", safetensors a SafetensorError)
FULL_DISK_BYTES = 16 << 20


def full_disk(path, err):
    """A CedmError naming `path` and its file system's free space when `err` is a full disk (ENOSPC,
    or any failed write with under FULL_DISK_BYTES free there); None otherwise."""
    try:
        free = shutil.disk_usage(Path(path).parent).free
    except OSError:
        free = None
    nospace = isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)
    if not nospace and (free is None or free >= FULL_DISK_BYTES):
        return None
    left = "" if free is None else f" ({free / 2**20:.1f} MiB free there)"
    return CedmError(f"could not write {path}: its disk is full{left}; free some space or write elsewhere")


@contextmanager
def atomic(path):
    """Yield a temporary path beside `path`; when the block ends without an error it replaces
    `path` (one rename), and in every case the temporary file is gone afterwards. A write that
    fails on a full disk is raised as one CedmError naming the path and the free space."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        try:
            yield tmp
        except CedmError:
            raise
        except Exception as e:
            full = full_disk(path, e)
            if full is None:
                raise
            raise full from e
        # the writers (safetensors' among them) may create the file 0600: give it what a plain
        # open() would, 0666 less the umask
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text):
    """`Path.write_text`, atomically."""
    with atomic(path) as tmp:
        Path(tmp).write_text(text)


def json_text(obj, what="metadata", **kw):
    """`json.dumps(obj, allow_nan=False, **kw)`: JSON has no NaN or Infinity (Python would write
    them, and no strict reader takes them), so a non-finite number is refused by name here
    instead of being written into a file nothing can read."""
    try:
        return json.dumps(obj, allow_nan=False, **kw)
    except ValueError:
        where = _non_finite(obj)
        if where is None:
            raise
        path, v = where
        raise CedmError(
            f"{what} field '{path}' is {v}, which JSON cannot hold; nothing was written. Check the input it came "
            "from (a dataset or flag with a NaN or Inf) or report this as an exporter bug"
        ) from None


def _non_finite(obj, path=""):
    """(dotted path, value) of the first non-finite float in a JSON-like object, or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (path or "(top level)", obj)
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for k, v in items:
        found = _non_finite(v, f"{path}.{k}" if path else str(k))
        if found is not None:
            return found
    return None
