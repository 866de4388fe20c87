"""The package's layout: no import cycles, no reaching into private names, a light import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import quadcrawler

ROOT = Path(quadcrawler.__file__).parent
HEAVY = ("mujoco", "dask", "distributed", "pyarrow", "matplotlib", "rerun")


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _package(name: str, path: Path) -> list[str]:
    parts = name.split(".")
    return parts if path.name == "__init__.py" else parts[:-1]


def _top_level_imports(name: str, path: Path) -> list[tuple[str, ast.ImportFrom | ast.Import]]:
    """Modules of the package imported at import time (TYPE_CHECKING blocks excluded)."""
    tree = ast.parse(path.read_text())
    pkg = _package(name, path)
    found = []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                target = ".".join(base + (node.module.split(".") if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] == "quadcrawler":
                found.append((target, node))
                for alias in node.names:  # ``from . import _kernels``: a module
                    found.append((f"{target}.{alias.name}", node))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "quadcrawler":
                    found.append((alias.name, node))
    return found


def test_no_import_cycles():
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        own = set()
        parts = name.split(".")
        for k in range(1, len(parts) + 1):
            own.add(".".join(parts[:k]))
        for target, _ in _top_level_imports(name, path):
            if target not in mods or target in own:  # own packages are already initialising
                continue
            graph[name].add(target)
            tparts = target.split(".")
            for k in range(1, len(tparts)):  # importing a.b.c runs a/__init__, a/b/__init__
                anc = ".".join(tparts[:k])
                if anc not in own:
                    graph[name].add(anc)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_no_module_imports_another_modules_private_names():
    mods = _modules()
    offenders = []
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom) or not (node.level or (
                    node.module or "").startswith("quadcrawler")):
                continue
            for alias in node.names:
                if alias.name.startswith("_"):
                    # a private *module* (``from . import _kernels``) is fine, its names are not
                    base = (node.module or "").split(".")[-1]
                    if not any(m.endswith(f".{alias.name}") for m in mods) or base.startswith("_"):
                        offenders.append(f"{path.relative_to(ROOT)}: {alias.name}")
    assert offenders == []


def test_import_quadcrawler_loads_no_heavy_dependency():
    code = ("import quadcrawler, sys; import quadcrawler as qc; [getattr(qc, n) for n in "
            "('load_machine', 'forward_twist', 'Scenario')]; "
            f"print([m for m in {HEAVY!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_every_public_name_resolves():
    for name in quadcrawler.__all__:
        assert getattr(quadcrawler, name) is not None, name
    assert callable(quadcrawler.simulate)  # the function, not a module of that name


def test_modules_stay_small_unless_they_say_why():
    for path in ROOT.rglob("*.py"):
        lines = path.read_text().count("\n")
        if lines > 800:
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            assert "one coherent unit" in doc, f"{path.relative_to(ROOT)}: {lines} lines"


def test_argparse_lives_in_the_command_only():
    users = sorted(str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py")
                   if "argparse" in p.read_text())
    assert users == ["app/cli.py"]
