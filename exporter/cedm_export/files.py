"""Writing files so that nothing is lost: each is written to a temporary file in its own folder
and renamed over its final name only once it is whole. An interrupted or failed write leaves the
old file (or none) under the final name, and no temporary file behind. JSON (configs, metadata,
logs) is made by `json_text`, which refuses NaN and Infinity rather than write invalid JSON."""

import json
import math
import os
from contextlib import contextmanager
from pathlib import Path

from .errors import CedmError


@contextmanager
def atomic(path):
    """Yield a temporary path beside `path`; when the block ends without an error it replaces
    `path` (one rename), and in every case the temporary file is gone afterwards."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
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
