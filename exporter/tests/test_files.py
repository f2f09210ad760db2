"""Nothing lost: every exporter writer goes through cedm_export.files.atomic (issue 10)."""

from pathlib import Path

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
