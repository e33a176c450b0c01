"""No import cycles among the modules of `bevpf_core` and `app` (docs/design.md §1).

The import graph is built statically with `ast` from the source files. It counts every import: at
module level, under `if TYPE_CHECKING:` and inside functions. An import moved into a function only
hides a cycle from the interpreter; the two modules still need each other, so neither can be
understood, tested or moved on its own. A cycle is broken by moving what both need into a module of
their own (as `bevpf_core.data.world.assets` was, for `generate` and `contact_sheet`) or by passing
it in.

Edges: `import a.b.c` and `from a.b import c` (c a submodule) point at the module named; `from a.b
import name` (not a submodule) points at `a.b` (its `__init__`). The implicit import of parent
packages is not an edge: it would tie every package to its own submodules.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bevpf_core", "app")

#: Known cycles, as the edges that close them (importer, imported); each must still exist, so that
#: the entry is removed once the cycle is broken.
KNOWN_CYCLE_EDGES: set[tuple[str, str]] = set()


def _module_files() -> dict[str, Path]:
    """Dotted module name → source file, for every module of the project's packages."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module an `ImportFrom` names (relative imports resolved against `importer`)."""
    if node.level == 0:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _project_module(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of `name` that is a project module (`a.b.func` → `a.b`), or None."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def import_graph() -> dict[str, dict[str, int]]:
    """Module → {imported project module: line of the first such import} (see the module docstring)."""
    modules = _module_files()
    graph: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        edges: dict[str, int] = {}
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                source = _resolve(name, is_package, node)
                # `from pkg import sub` imports the submodule `pkg.sub`; other names live in `pkg`.
                targets = [f"{source}.{alias.name}" for alias in node.names]
            else:
                continue
            for target in targets:
                module = _project_module(target, modules)
                if module is not None and module != name:
                    edges.setdefault(module, node.lineno)
        graph[name] = edges
    return graph


def strongly_connected_components(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Tarjan's algorithm (iterative); components with more than one module, each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def _describe(component: list[str], graph: dict[str, dict[str, int]], files: dict[str, Path]) -> str:
    """The modules of a cycle and the imports that tie them, with file and line."""
    members = set(component)
    edges = [
        f"    {a} → {b} ({files[a].relative_to(ROOT)}:{line})"
        for a in component
        for b, line in sorted(graph[a].items())
        if b in members
    ]
    return "\n".join([f"  cycle among {', '.join(component)}:", *edges])


def test_the_graph_sees_imports_of_every_kind():
    """Guards the graph builder itself, so that a missed kind of import cannot pass as no cycle."""
    graph = import_graph()
    assert "bevpf_core.geometry.se2" in graph["bevpf_core.filter.motion"]  # `from pkg import submodule`
    assert "bevpf_core.data.rosbag_writer" in graph["bevpf_core.data.world.generate"]  # inside a function
    assert "bevpf_core.config.schema" in graph["bevpf_core.geo.geomap"]  # under `if TYPE_CHECKING:`
    assert "bevpf_core.config" in graph["app.commands.console"]  # `from pkg import name`: the package
    relative = ast.parse("from ..geometry import se2").body[0]
    assert _resolve("bevpf_core.filter.motion", False, relative) == "bevpf_core.geometry"
    assert _resolve("bevpf_core.filter", True, relative) == "bevpf_core.geometry"


def test_no_import_cycles():
    graph = import_graph()
    stale = sorted(edge for edge in KNOWN_CYCLE_EDGES if edge[1] not in graph.get(edge[0], {}))
    assert not stale, f"known cycle edges no longer exist, remove them from KNOWN_CYCLE_EDGES: {stale}"
    pruned = {a: {b: n for b, n in edges.items() if (a, b) not in KNOWN_CYCLE_EDGES} for a, edges in graph.items()}
    cycles = strongly_connected_components(pruned)
    files = _module_files()
    assert not cycles, "import cycles:\n" + "\n".join(_describe(c, pruned, files) for c in cycles)
