"""The package's layers point one way: no cycle between its folders (first-party imports, module-level and
local alike), configuration imports without MuJoCo, and every local import says why it is local."""

import ast
import re
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "mosar"
REASONS = ("startup", "lazy", "cycle", "optional")


def _unit(path: Path) -> str:
    rel = path.relative_to(SRC)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports():
    """(unit of the importing file, unit imported, is the import local, the source line) for every
    ``from mosar.X ...`` in the package."""
    out = []
    for f in SRC.rglob("*.py"):
        text = f.read_text()
        lines = text.splitlines()
        tree = ast.parse(text)
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mosar."):
                out.append((_unit(f), node.module.split(".")[1], id(node) not in top, lines[node.lineno - 1], f))
    return out


def _cycles(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    def reaches(a, b, seen):
        for n in edges.get(a, ()):
            if n == b or (n not in seen and (seen.add(n) or reaches(n, b, seen))):
                return True
        return False

    return sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if reaches(b, a, set())})


def test_no_cycle_between_the_package_folders():
    edges: dict[str, set[str]] = {}
    for src, dst, _, _, _ in _imports():
        if src != dst:
            edges.setdefault(src, set()).add(dst)
    assert _cycles(edges) == []
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [("a", "b"), ("a", "c"), ("b", "c")]  # the check can fail


def test_every_local_import_says_why():
    unexplained = [
        f"{f.relative_to(SRC)}: {line.strip()}"
        for _, _, local, line, f in _imports()
        if local and not re.search(r"#\s*(" + "|".join(REASONS) + r")\b", line)
    ]
    assert unexplained == []


def test_configuration_imports_without_mujoco():
    code = "import sys, mosar.method.config, mosar.cli; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
