"""The exporter refuses what the Rust loader would: its capacities are the runtime's constants."""

import re
from pathlib import Path

from cedm_export import limits

LIB_RS = Path(__file__).resolve().parents[2] / "runtime" / "src" / "lib.rs"


def rust_const(name):
    m = re.search(rf"pub const {name}: usize = (\d+);", LIB_RS.read_text())
    assert m, f"{name} not found in {LIB_RS}"
    return int(m.group(1))


def test_capacities_match_the_runtime():
    assert limits.K_MAX == rust_const("K_MAX")
    assert limits.S_MAX == rust_const("S_MAX")
    assert limits.A_MAX == rust_const("A_MAX")
    assert limits.BINS_MAX == rust_const("COND_MAX")
