"""The package's layers point one way: no cycle between its folders (first-party imports, module-level and
local alike), configuration imports without MuJoCo, and every local import says why it is local."""

import ast
import re
import subprocess
import sys
from pathlib import Path
from typing import get_args

from mosar.method.config import Method
from mosar.method.methods import METHODS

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


def test_no_branch_on_the_method_name_outside_the_method_registry():
    """What differs between methods is supplied by mosar.method.methods; elsewhere a method is not told apart by
    its name or ablation."""
    branch = re.compile(r"\b(method|ablation)\s*(==|!=|\bin\b|\bnot in\b)\s*[(\"']")
    hits = [
        f"{f.relative_to(SRC)}:{i}: {line.strip()}"
        for f in sorted(SRC.rglob("*.py"))
        if f.name != "methods.py"
        for i, line in enumerate(f.read_text().splitlines(), 1)
        if branch.search(line) and "step_chunk" not in line  # a worker's RPC method, not a training method
    ]
    assert hits == []
    assert branch.search('if cfg.method == "mosar":') and branch.search("elif self.ablation in ('no-rl',)")


def test_every_method_choice_is_registered():
    assert set(get_args(Method)) == set(METHODS)
