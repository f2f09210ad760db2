"""Nothing lost: every exporter writer goes through cedm_export.files.atomic (issue 10)."""

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from cedm_export.files import atomic, write_text


def test_a_whole_write_replaces_the_file(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("old")
    write_text(p, "new")
    assert p.read_text() == "new"
    assert sorted(tmp_path.iterdir()) == [p]


def test_an_interrupted_write_keeps_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic(p) as tmp:
            Path(tmp).write_text("half of the new")
            raise KeyboardInterrupt
    assert p.read_text() == "old"
    assert sorted(tmp_path.iterdir()) == [p]


def test_json_refuses_nan_and_infinity_by_field():
    """No JSON the exporter writes may hold NaN or Infinity (invalid JSON, unreadable by the runtime)."""
    from cedm_export.errors import CedmError
    from cedm_export.files import json_text

    assert json_text({"b": 1.5, "a": [1, "x"]}, sort_keys=True) == '{"a": [1, "x"], "b": 1.5}'
    for bad, field in (({"a": {"b": [1.0, float("inf")]}}, "'a.b.1' is inf"), ({"t": float("nan")}, "'t' is nan")):
        with pytest.raises(CedmError, match=field):
            json_text(bad, "policy config")


def test_a_written_file_gets_the_umask_mode_not_0600(tmp_path):
    from safetensors.numpy import save_file

    mask = os.umask(0o022)
    try:
        with atomic(tmp_path / "p.safetensors") as tmp:
            save_file({"x": np.zeros(2, np.float32)}, str(tmp))
            os.chmod(tmp, 0o600)  # as a writer may create it
        assert stat.S_IMODE(os.stat(tmp_path / "p.safetensors").st_mode) == 0o644
    finally:
        os.umask(mask)
