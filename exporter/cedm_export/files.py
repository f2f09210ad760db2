"""Writing files so that nothing is lost: each is written to a temporary file in its own folder
and renamed over its final name only once it is whole. An interrupted or failed write leaves the
old file (or none) under the final name, and no temporary file behind."""

import os
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic(path):
    """Yield a temporary path beside `path`; when the block ends without an error it replaces
    `path` (one rename), and in every case the temporary file is gone afterwards."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text):
    """`Path.write_text`, atomically."""
    with atomic(path) as tmp:
        Path(tmp).write_text(text)
