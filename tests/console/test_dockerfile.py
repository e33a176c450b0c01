"""The Dockerfile cannot be built here: check what can be checked without building it.

Every path it COPYs exists and is not excluded by .dockerignore; its command is a real console script
whose arguments the CLI accepts; its Python and its torch pins match pyproject.toml; the port it
exposes is the console's; and every package the console imports at run time is installed by
`pip install .` (a runtime dependency, or one of theirs).
"""

from __future__ import annotations

import ast
import fnmatch
import importlib.metadata
import json
import re
import shlex
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "Dockerfile"


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            keyword, _, rest = line.partition(" ")
            out.append((keyword.upper(), rest.strip()))
    return out


def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def pinned(requirements: list[str]) -> dict[str, str]:
    """name → version of the `==` pins among requirement strings."""
    pins = {}
    for text in requirements:
        req = Requirement(text)
        for spec in req.specifier:
            if spec.operator == "==":
                pins[canonicalize_name(req.name)] = spec.version
    return pins


def test_every_copied_path_exists_and_is_not_ignored():
    ignored = [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")]
    copies = [args for keyword, args in instructions() if keyword in ("COPY", "ADD")]
    assert copies, "the Dockerfile copies nothing"
    for args in copies:
        parts = [p for p in shlex.split(args) if not p.startswith("--")]
        assert "--from" not in args, f"multi-stage COPY not expected: {args}"
        for source in parts[:-1]:
            path = REPO / source
            assert path.exists(), f"Dockerfile: COPY {source}: no such file or folder in the repository"
            name = source.rstrip("/")
            assert not any(fnmatch.fnmatch(name, pattern) for pattern in ignored), f"{source} is in .dockerignore"
    # What the console needs at run time is in the image.
    copied = {Path(p.rstrip("/")).as_posix() for args in copies for p in shlex.split(args)[:-1]}
    for needed in ("pyproject.toml", "bevpf_core", "app", "configs", "web_assets", "models"):
        assert needed in copied, f"the Dockerfile does not copy {needed}"
    assert (REPO / "models" / "lite_demo.pt").is_file()


def test_the_command_is_a_console_script_the_cli_accepts():
    from app import cli

    commands = [args for keyword, args in instructions() if keyword in ("CMD", "ENTRYPOINT")]
    assert len(commands) == 1, "expected exactly one CMD / ENTRYPOINT"
    argv = json.loads(commands[0])  # exec form: signals reach the console (clean shutdown on SIGTERM)
    scripts = pyproject()["project"]["scripts"]
    assert argv[0] in scripts, f"{argv[0]!r} is not a console script of pyproject.toml ({', '.join(scripts)})"
    module, _, func = scripts[argv[0]].partition(":")
    assert (module, func) == ("app.cli", "main")
    args = cli.build_parser().parse_args(argv[1:])
    assert args.command == "console" and args.host == "0.0.0.0"
    exposed = [int(port.split("/")[0]) for keyword, rest in instructions() if keyword == "EXPOSE"
               for port in rest.split()]
    assert exposed == [args.port], f"EXPOSE {exposed} but the console listens on {args.port}"


def test_python_and_torch_match_pyproject():
    (base,) = [rest for keyword, rest in instructions() if keyword == "FROM"]
    match = re.fullmatch(r"python:(\d+)\.(\d+)(?:\.\d+)?-slim(?:-\w+)?", base)
    assert match, f"FROM {base}: expected an official python:X.Y-slim image"
    version = f"{match[1]}.{match[2]}"
    assert version in SpecifierSet(pyproject()["project"]["requires-python"])
    assert version == f"{sys.version_info.major}.{sys.version_info.minor}", "the image's Python differs from the dev venv's"
    installed = [
        token
        for keyword, rest in instructions()
        if keyword == "RUN" and "pip install" in rest
        for token in shlex.split(rest)
        if "==" in token
    ]
    dockerfile_pins = pinned(installed)
    project_pins = pinned(pyproject()["project"]["dependencies"])
    for name in ("torch", "torchvision"):
        assert dockerfile_pins.get(name) == project_pins[name], f"{name}: Dockerfile {dockerfile_pins.get(name)} " \
            f"vs pyproject {project_pins[name]}"
    assert any(keyword == "RUN" and re.search(r"pip install (-e )?\.$", rest) for keyword, rest in instructions()), \
        "the package itself is not installed"


def _runtime_closure() -> set[str]:
    """Canonical names of pyproject's runtime dependencies and, transitively, of theirs (as installed here)."""
    todo = [Requirement(r).name for r in pyproject()["project"]["dependencies"]]
    seen: set[str] = set()
    while todo:
        name = canonicalize_name(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = importlib.metadata.requires(name) or []
        except importlib.metadata.PackageNotFoundError:
            continue
        for text in requires:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return seen


def _console_imports() -> set[str]:
    """Top-level third-party modules imported anywhere in the console's code (lazily or not)."""
    files = [*sorted((REPO / "app" / "console").glob("*.py")), REPO / "app" / "commands" / "console.py"]
    modules = set()
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                modules |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules.add(node.module.split(".")[0])
    # Playwright drives the bandwidth measurement (`python -m app.console_probe`), a developer tool
    # imported lazily with an install hint; the console itself never imports it.
    dev_tools = ("playwright",)
    return {
        m for m in modules
        if m not in sys.stdlib_module_names and m not in ("app", "bevpf_core", "__future__", *dev_tools)
    }


def test_the_image_installs_every_package_the_console_imports():
    distributions = importlib.metadata.packages_distributions()
    closure = _runtime_closure()
    missing = []
    for module in sorted(_console_imports()):
        names = {canonicalize_name(d) for d in distributions.get(module, [module])}
        if not names & closure:
            missing.append(f"{module} ({', '.join(sorted(names))})")
    assert not missing, f"imported by the console but not installed by `pip install .`: {', '.join(missing)}"


def test_the_console_imports_are_found():
    """The check above sees the console's real imports (guards against an empty scan)."""
    modules = _console_imports()
    assert {"fastapi", "httpx", "websockets", "viser", "numpy", "torch", "uvicorn"} <= modules
