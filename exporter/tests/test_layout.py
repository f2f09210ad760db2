"""The exporter's layout (ARCHITECTURE.md): no two of its modules import each other, directly or
round a circle (imports inside functions count: they are the same dependency, made on use), and
every question about a kind goes through the registry (`archs.py`)."""

import ast
import re
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "cedm_export"


def imports(path):
    """The package's modules that `path` imports, anywhere in it."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                out.add(node.module.split(".")[0])
            else:
                out.update(a.name for a in node.names)
    return out


def test_no_import_circle_in_the_exporter():
    mods = {p.stem: p for p in PKG.glob("*.py")}
    graph = {m: imports(p) & set(mods) - {m} for m, p in mods.items()}
    state = {}

    def visit(m, path):
        state[m] = "open"
        for n in sorted(graph[m]):
            assert state.get(n) != "open", "import circle: " + " -> ".join(path + [n])
            if n not in state:
                visit(n, path + [n])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_no_kind_is_named_outside_the_registry():
    """A tuple of kind names in code (`arch in ("dt", "cedt")`) asks the registry's question by
    hand; archs.py answers it (takes_mask, histogram, baseline, CE_PAIRS)."""
    kinds = "dt|cedt|dc|cedc|dmamba|cedmamba"
    pattern = re.compile(rf"""\(\s*["']({kinds})["']\s*,\s*["']({kinds})["']""")
    found = []
    for p in sorted(PKG.glob("*.py")):
        if p.name in ("archs.py", "paper.py"):
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if pattern.search(line) and not line.lstrip().startswith("#"):
                found.append(f"{p.name}:{i}: {line.strip()}")
    assert not found, "\n".join(found)
