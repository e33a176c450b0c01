"""The import layers of docs/design.md §1: bevpf_core is a library with no web/GUI; geometry is the leaf."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "bevpf_core"
FORBIDDEN_IN_CORE = ("viser", "fastapi", "uvicorn", "starlette", "matplotlib", "app")


def _loaded_modules_after(code: str) -> set[str]:
    script = f"import sys, json\n{code}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _core_modules() -> list[str]:
    names = []
    for path in sorted(CORE.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        if "__main__" not in parts:
            names.append(".".join(parts))
    return names


def test_bevpf_core_loads_no_web_gui_or_app_modules():
    imports = "\n".join(f"import {name}" for name in _core_modules())
    loaded = _loaded_modules_after(imports)
    bad = sorted(m for m in loaded if m.split(".")[0] in FORBIDDEN_IN_CORE)
    assert not bad, f"importing bevpf_core loaded {bad}"


def test_geometry_loads_nothing_else_of_the_project():
    loaded = _loaded_modules_after("import bevpf_core.geometry")
    project = sorted(m for m in loaded if m.split(".")[0] in ("bevpf_core", "app"))
    other = [m for m in project if m not in ("bevpf_core", "bevpf_core.geometry")
             and not m.startswith("bevpf_core.geometry.")]
    assert not other, f"bevpf_core.geometry pulls in {other}"


def _top_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in tree.body:  # module level only: imports inside functions are allowed to be lazy
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("path", sorted(CORE.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_level_import_of_app_or_web_in_core(path):
    bad = {n for n in _top_level_imports(path) if n.split(".")[0] in FORBIDDEN_IN_CORE}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)} at module level"
