"""The package's layout: the layers of docs/architecture.md, held by the import graph.

The graph is drawn from every import the code can run: module-level ones, those inside
functions and methods, inside ``try``/``if`` blocks, and ``importlib.import_module`` calls
whose argument the test can resolve to constant strings. Its nodes are the package's
modules (``quadcrawler.x.y``); a package's ``__init__`` is the node of the package, and
importing ``a.b.c`` also imports ``a`` and ``a.b`` (their ``__init__`` runs first). The layer
table is read from docs/architecture.md, the one place it is written down.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

import quadcrawler

ROOT = Path(quadcrawler.__file__).parent
PACKAGE = "quadcrawler"
ARCHITECTURE = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"

FACADE = "facade"
"""The layer cell of the root ``quadcrawler/__init__.py`` in the table."""
FACADE_EAGER_MAX = 4
"""The root ``__init__`` may import, at module level, layers up to this one (descriptions
and the model); inside functions (PEP 562's ``__getattr__`` over ``_LAZY`` and
``_SUBPACKAGES``) anything."""

EXTENSION_MODULES = {
    # compiled modules the package imports but whose source is not a .py file of the tree
    "_aot": "the install-time build of the kernels (setup.py, _aot_build.py); imports "
            "nothing of the package",
}

DYNAMIC_ALLOWED: dict[tuple[str, str], str] = {
    # (module, source of the import_module argument): why the test need not resolve it.
    # Empty: every dynamic import in the package resolves to constant strings today.
}

# Third-party packages the package imports. Only numpy may load with ``import quadcrawler``;
# every other one is imported inside the function that needs it, or by a module that
# ``import quadcrawler`` does not load, and ``test_import_quadcrawler_loads_no_heavy_...``
# holds that. A new third-party import fails ``test_every_third_party_import_is_known``
# until it is entered here, eager or lazy.
EAGER_THIRD_PARTY = {
    "numpy": "arrays everywhere, the one dependency of the description and model layers",
}
LAZY_THIRD_PARTY = {
    "mujoco": "the MuJoCo engine (engines/mujoco)",
    "dask": "sweeps on a cluster (pulled in by distributed)",
    "distributed": "sweeps on a cluster (sweep/runner)",
    "pyarrow": "the sweep store's Parquet tables",
    "matplotlib": "figures (viz/plots, in the plot worker's child process)",
    "rerun": "Rerun recordings (viz/rerun), an optional extra",
    "numba": "the JIT kernels, when the install-time build is missing or stale",
    "scipy": "rotations, solvers and spatial queries of the model's heavier paths",
    "can": "python-can: the bus (hardware/)",
    "cantools": "the DBC database (hardware/)",
    "mcap": "MCAP files of a decoded bus log (calibration/convert.py)",
    "tqdm": "progress bars (_progress)",
    "rich": "tables and bars of the commands (app/)",
    "imageio": "videos of the MuJoCo plant (engines/mujoco/render)",
    "PIL": "pillow: images of the MuJoCo plant",
    "qpsolvers": "the controller's QP (control/)",
    "daqp": "the QP solver the controller asks qpsolvers for",
    "pinocchio": "the kinematics cross-check of bench (app/bench), an optional extra",
}


# --- the layer table (docs/architecture.md) --------------------------------------------------


@dataclass(frozen=True)
class Layer:
    rank: int | None  # None: the facade (the root __init__)
    name: str
    entries: tuple[str, ...]  # top-level names: "errors" a module, "engines/" a package


def layer_table(path: Path = ARCHITECTURE) -> list[Layer]:
    """The rows of the markdown table under the ``| Layer |`` header of docs/architecture.md."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if re.match(r"\|\s*Layer\s*\|", line))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rank = None if cells[0] == FACADE else int(cells[0])
        entries = tuple(re.findall(r"`([^`]+)`", cells[2]))
        rows.append(Layer(rank, cells[1], entries))
    return rows


def _modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the package: dotted name -> file (a package's is its ``__init__``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _top_entry(module: str) -> str:
    """The table entry a module belongs to: ``errors``, ``engines/``, ... or the root."""
    parts = module.split(".")[1:]
    if not parts:
        return PACKAGE
    is_package = (ROOT / parts[0]).is_dir()
    return parts[0] + ("/" if is_package else "")


def _layer_of() -> dict[str, Layer]:
    """Table entry -> its layer."""
    out = {}
    for layer in layer_table():
        for entry in layer.entries:
            out[entry] = layer
    return out


def _rank(module: str, layers: dict[str, Layer]) -> int:
    layer = layers[_top_entry(module)]
    return FACADE_EAGER_MAX if layer.rank is None else layer.rank


def _label(module: str, layers: dict[str, Layer]) -> str:
    layer = layers.get(_top_entry(module))
    if layer is None:
        return "no layer"
    return f"{FACADE}" if layer.rank is None else f"layer {layer.rank} {layer.name}"


# --- the import graph ------------------------------------------------------------------------


@dataclass(frozen=True)
class Import:
    """One import a module can run."""

    source: str  # the importing module
    target: str  # an imported module (of the package, or a third-party/stdlib name)
    line: int
    lazy: bool  # inside a function or method (runs when called, not when imported)
    via: str  # "" for a direct import; else the import that runs this package __init__


def _package_of(name: str, path: Path) -> list[str]:
    parts = name.split(".")
    return parts if path.name == "__init__.py" else parts[:-1]


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _constant_strings(node: ast.expr | None) -> list[str] | None:
    """The strings a literal tuple/list/set (or a dict's values) holds, or None."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        out = [e.value for e in node.elts if isinstance(e, ast.Constant)]
        return out if len(out) == len(node.elts) and all(isinstance(s, str) for s in out) else None
    return None


class _Collections:
    """Module-level constant collections (``JIT_HOMES``, ``_LAZY``, ``_SUBPACKAGES``) by module,
    followed through ``from x import NAME``."""

    def __init__(self, modules: dict[str, Path]):
        self.modules = modules
        self._cache: dict[str, dict[str, tuple[list[str], list[str]]]] = {}

    def of(self, module: str) -> dict[str, tuple[list[str], list[str]]]:
        """NAME -> (keys, values): a tuple's elements are both its keys and its values."""
        if module not in self._cache:
            self._cache[module] = {}
            tree = ast.parse(self.modules[module].read_text())
            for node in tree.body:
                if isinstance(node, ast.Assign) and len(node.targets) == 1:
                    target, value = node.targets[0], node.value
                elif isinstance(node, ast.AnnAssign) and node.value is not None:
                    target, value = node.target, node.value
                else:
                    continue
                if not isinstance(target, ast.Name):
                    continue
                if isinstance(value, ast.Dict):
                    keys = _constant_strings(ast.Tuple(elts=list(value.keys)))
                    values = _constant_strings(ast.Tuple(elts=list(value.values)))
                    if keys is not None and values is not None:
                        self._cache[module][target.id] = (keys, values)
                else:
                    items = _constant_strings(value)
                    if items is not None:
                        self._cache[module][target.id] = (items, items)
        return self._cache[module]

    @cache  # noqa: B019 (one instance per graph)
    def root_homes(self) -> dict[str, str]:
        """Name the root ``__init__`` offers -> the module that defines it."""
        out = {}
        for node in ast.parse(self.modules[PACKAGE].read_text()).body:
            if isinstance(node, ast.ImportFrom) and node.level:
                home = _resolve_from(node, [PACKAGE])
                out.update({alias.asname or alias.name: home for alias in node.names})
        lazy = self.of(PACKAGE).get("_LAZY")
        if lazy is not None:
            out.update({name: _resolve_relative(home, [PACKAGE])
                        for name, home in zip(*lazy, strict=True)})
        return out

    def lookup(self, module: str, name: str,
               tree: ast.Module) -> tuple[list[str], list[str]] | None:
        found = self.of(module).get(name)
        if found is not None:
            return found
        pkg = _package_of(module, self.modules[module])
        for node in ast.walk(tree):  # ``from ._compiled import JIT_HOMES``, anywhere
            if isinstance(node, ast.ImportFrom) and any(
                    (a.asname or a.name) == name for a in node.names):
                home = _resolve_from(node, pkg)
                if home in self.modules:
                    return self.of(home).get(name)
        return None


def _resolve_from(node: ast.ImportFrom, pkg: list[str]) -> str:
    if node.level:
        base = pkg[: len(pkg) - node.level + 1]
        return ".".join(base + (node.module.split(".") if node.module else []))
    return node.module or ""


def _resolve_relative(name: str, pkg: list[str]) -> str:
    """``importlib.import_module(".x", __name__)``-style names, against the module's package."""
    if not name.startswith("."):
        return name
    level = len(name) - len(name.lstrip("."))
    base = pkg[: len(pkg) - level + 1]
    rest = name.lstrip(".")
    return ".".join(base + ([rest] if rest else []))


def _scope_domain(var: str, parents: list[ast.AST], resolve) -> list[str] | None:
    """The values ``var`` takes where the call is: the innermost ``if var in C:``, ``for var in
    C`` or comprehension around it (``C`` a literal or a module-level collection)."""
    for node in reversed(parents):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and isinstance(
                node.test.left, ast.Name) and node.test.left.id == var and isinstance(
                node.test.ops[0], ast.In):
            return resolve(node.test.comparators[0], "keys")
        loops = [node] if isinstance(node, ast.For) else list(getattr(node, "generators", []))
        for loop in loops:
            target, it = loop.target, loop.iter
            if isinstance(target, ast.Name) and target.id == var:
                return resolve(it, "keys")
            if isinstance(target, ast.Tuple) and isinstance(it, ast.Call) and isinstance(
                    it.func, ast.Attribute) and it.func.attr == "items":
                for k, elt in enumerate(target.elts):
                    if isinstance(elt, ast.Name) and elt.id == var:
                        return resolve(it.func.value, "keys" if k == 0 else "values")
    return None


def _dynamic_targets(call: ast.Call, module: str, tree: ast.Module, parents: list[ast.AST],
                     collections: _Collections) -> list[str] | None:
    """The modules an ``import_module(...)`` call can import, or None if unresolved."""
    pkg = _package_of(module, collections.modules[module])

    def resolve(node: ast.expr, part: str = "values") -> list[str] | None:
        strings = _constant_strings(node)
        if strings is not None:
            return strings
        if isinstance(node, ast.Name):
            found = collections.lookup(module, node.id, tree)
            if found is not None:
                return found[0] if part == "keys" else found[1]
            return _scope_domain(node.id, parents, resolve)
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name):
            found = collections.lookup(module, node.value.id, tree)
            return None if found is None else found[1]
        if isinstance(node, ast.JoinedStr):  # f".{name}": one formatted name between constants
            pieces: list[list[str]] = [[]]
            for value in node.values:
                if isinstance(value, ast.Constant):
                    options = [str(value.value)]
                elif isinstance(value, ast.FormattedValue):
                    options = resolve(value.value)
                    if options is None:
                        return None
                else:
                    return None
                pieces = [p + [o] for p in pieces for o in options] if pieces != [[]] else [
                    [o] for o in options]
            return ["".join(p) for p in pieces]
        return None

    if not call.args:
        return None
    names = resolve(call.args[0])
    if names is None:
        return None
    relative = len(call.args) > 1 or any(k.arg == "package" for k in call.keywords)
    return [_resolve_relative(n, pkg) if relative else n for n in names]


def _is_import_module(call: ast.Call) -> bool:
    func = call.func
    return (isinstance(func, ast.Name) and func.id == "import_module") or (
        isinstance(func, ast.Attribute) and func.attr == "import_module")


def _walk_imports(module: str, path: Path, modules: dict[str, Path],
                  collections: _Collections) -> list[tuple[str | None, int, bool | str]]:
    """(target, line, lazy) for every import the module can run; (None, line, source) for a
    dynamic import the test cannot resolve."""
    tree = ast.parse(path.read_text())
    pkg = _package_of(module, path)

    found: list[tuple[str | None, int, bool | str]] = []

    def visit(node: ast.AST, parents: list[ast.AST], lazy: bool) -> None:
        """``lazy``: inside a function or method (runs when called)."""
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            # ``if TYPE_CHECKING:``: type-only imports, they never run: exempt (the ``else``
            # branch does run)
            for child in node.orelse:
                visit(child, parents, lazy)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append((alias.name, node.lineno, lazy))
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_from(node, pkg)
            found.append((base, node.lineno, lazy))
            for alias in node.names:  # ``from . import _kernels``: a module is imported too
                if f"{base}.{alias.name}" in modules or f"{base}.{alias.name}".removeprefix(
                        f"{PACKAGE}.") in EXTENSION_MODULES:
                    found.append((f"{base}.{alias.name}", node.lineno, lazy))
                elif base == PACKAGE and alias.name in collections.root_homes():
                    # a name of the facade: the module that defines it is imported (a lazy
                    # name's on access, an eager one's with the root)
                    found.append((collections.root_homes()[alias.name], node.lineno, lazy))
        elif isinstance(node, ast.Call) and _is_import_module(node):
            targets = _dynamic_targets(node, module, tree, parents, collections)
            if targets is None:
                found.append((None, node.lineno, ast.unparse(node.args[0]) if node.args else ""))
            else:
                for target in targets:
                    found.append((target, node.lineno, lazy))
        inner = lazy or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, [*parents, node], inner)

    visit(tree, [], False)
    return found


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts))]


@dataclass(frozen=True)
class Graph:
    modules: dict[str, Path]
    imports: list[Import]  # edges between the package's modules
    external: list[Import]  # imports of third-party and standard-library names
    unresolved: list[str]  # dynamic imports the test cannot resolve (file:line: source)

    def edges(self) -> dict[str, dict[str, list[Import]]]:
        out: dict[str, dict[str, list[Import]]] = {m: {} for m in self.modules}
        out.update({f"{PACKAGE}.{m}": {} for m in EXTENSION_MODULES})
        for imp in self.imports:
            out[imp.source].setdefault(imp.target, []).append(imp)
        return out


@cache
def import_graph(root: Path = ROOT) -> Graph:
    """The graph of the package at ``root`` (a folder named ``quadcrawler``), read, not run."""
    modules = _modules(root)
    known = set(modules) | {f"{PACKAGE}.{m}" for m in EXTENSION_MODULES}
    collections = _Collections(modules)
    imports, external, unresolved = [], [], []
    for name, path in modules.items():
        own = {name, *_ancestors(name)}  # own packages are initialising already
        for target, line, lazy in _walk_imports(name, path, modules, collections):
            if target is None:  # then ``lazy`` holds the source of the unresolved argument
                if (name, lazy) not in DYNAMIC_ALLOWED:
                    unresolved.append(f"{_rel(path)}:{line}: import_module({lazy})")
                continue
            if target.split(".")[0] != PACKAGE:
                external.append(Import(name, target, line, lazy, ""))
                continue
            if target not in known:
                unresolved.append(f"{_rel(path)}:{line}: imports {target}, which does not exist")
                continue
            for anc in [*_ancestors(target), target]:  # a.b.c runs a/__init__, a/b/__init__
                if anc not in own and anc in known:
                    imports.append(Import(name, anc, line, lazy, "" if anc == target else target))
    return Graph(modules, imports, external, unresolved)


def _rel(path: Path) -> str:
    for parent in path.parents:
        if parent.name == PACKAGE:
            return str(path.relative_to(parent.parent))
    return str(path)


def _describe(imp: Import, graph: Graph) -> str:
    path = graph.modules[imp.source]
    where = " (inside a function)" if imp.lazy else ""
    runs = f" (importing {imp.via} runs its __init__)" if imp.via else ""
    return f"{_rel(path)}:{imp.line}{where}: {imp.source} -> {imp.target}{runs}"


def _strongly_connected(edges: dict[str, dict[str, list[Import]]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        component.append(m)
                        if m == node:
                            break
                    out.append(sorted(component))
    return out


def _cycle_through(start: str, component: set[str],
                   edges: dict[str, dict[str, list[Import]]]) -> list[str]:
    """A shortest chain start -> ... -> start inside one component (breadth first)."""
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for child in sorted(edges[node]):
                if child not in component:
                    continue
                if child == start:
                    chain = [node]
                    while chain[-1] != start:
                        chain.append(previous[chain[-1]])
                    return [start, *reversed(chain[:-1]), start]
                if child not in previous:
                    previous[child] = node
                    following.append(child)
        frontier = following
    raise AssertionError(f"{start} is in no cycle")


# --- the tests -------------------------------------------------------------------------------


def test_every_module_belongs_to_exactly_one_layer():
    layers = layer_table()
    entries = [e for layer in layers for e in layer.entries]
    doubled = sorted({e for e in entries if entries.count(e) > 1})
    assert not doubled, f"in more than one layer of {ARCHITECTURE.name}: {doubled}"
    table = set(entries)
    missing = sorted({f"{_top_entry(m)} ({_rel(p)})" for m, p in _modules().items()
                      if _top_entry(m) not in table})
    assert not missing, (
        f"modules in no layer of the table in {ARCHITECTURE.name} (add them to one): "
        + ", ".join(missing))
    present = {_top_entry(m) for m in _modules()} | set(EXTENSION_MODULES)
    stale = sorted(table - present)
    assert not stale, f"the layer table in {ARCHITECTURE.name} names what does not exist: {stale}"


def test_the_root_is_the_facade_and_the_ranks_climb():
    layers = layer_table()
    assert [layer.rank for layer in layers if layer.rank is not None] == list(
        range(len(layers) - 1))
    facade = [layer for layer in layers if layer.rank is None]
    assert len(facade) == 1 and facade[0].entries == (PACKAGE,)


def test_every_dynamic_import_resolves():
    graph = import_graph()
    assert not graph.unresolved, (
        "dynamic imports the layering test cannot resolve (make the argument a constant "
        "string or a module-level collection of them, or allow-list it in DYNAMIC_ALLOWED "
        "with the reason):\n  " + "\n  ".join(graph.unresolved))


def test_the_dynamic_imports_are_in_the_graph():
    # the resolver sees through the package's import_module calls (guards against a
    # test that silently resolves nothing)
    edges = import_graph().edges()
    assert {"quadcrawler.app.stability_report", "quadcrawler.engines.kinematic",
            "quadcrawler.viz"} <= set(edges["quadcrawler"])
    assert "quadcrawler._stability_kernels" in edges["quadcrawler._compiled"]
    assert "quadcrawler._aot" in edges["quadcrawler._compiled"]


def test_no_import_cycles():
    graph = import_graph()
    edges = graph.edges()
    report = []
    for component in _strongly_connected(edges):
        if len(component) < 2:
            continue
        members = set(component)
        chain = _cycle_through(component[0], members, edges)
        lines = [f"cycle of {len(component)} modules: {', '.join(component)}",
                 "  for example " + " -> ".join(chain), "  every import inside it:"]
        for src in component:
            for dst in sorted(set(edges[src]) & members):
                lines.extend("    " + _describe(imp, graph) for imp in edges[src][dst])
        report.append("\n".join(lines))
    assert not report, (f"{len(report)} import cycle(s) between the package's modules "
                        "(imports inside functions count):\n" + "\n".join(report))


def test_no_module_imports_a_higher_layer():
    graph = import_graph()
    layers = _layer_of()
    offenders = []
    for imp in graph.imports:
        if imp.via:  # the package __init__ of a target: the same layer as the target
            continue
        if imp.source == PACKAGE and imp.lazy:  # the facade's PEP 562 names: any layer
            continue
        if imp.target.removeprefix(f"{PACKAGE}.") in EXTENSION_MODULES:
            continue
        if _top_entry(imp.source) not in layers or _top_entry(imp.target) not in layers:
            continue  # test_every_module_belongs_to_exactly_one_layer names it
        if _rank(imp.target, layers) > _rank(imp.source, layers):
            offenders.append(f"{_describe(imp, graph)}: {_label(imp.source, layers)} imports "
                             f"{_label(imp.target, layers)}")
    assert not offenders, (
        f"{len(offenders)} import(s) from a lower layer to a higher one "
        f"(layers in {ARCHITECTURE.relative_to(ARCHITECTURE.parents[1])}):\n  "
        + "\n  ".join(sorted(offenders)))


def test_every_third_party_import_is_known():
    graph = import_graph()
    known = set(EAGER_THIRD_PARTY) | set(LAZY_THIRD_PARTY) | set(sys.stdlib_module_names)
    unknown = sorted({f"{imp.target.split('.')[0]} ({_rel(graph.modules[imp.source])}:"
                      f"{imp.line})" for imp in graph.external
                      if imp.target.split(".")[0] not in known})
    assert not unknown, ("third-party imports in neither EAGER_THIRD_PARTY nor "
                         "LAZY_THIRD_PARTY of this test: " + ", ".join(unknown))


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
    # the issue's list (mujoco, dask, distributed, pyarrow, matplotlib, numba) and every other
    # third-party package the package imports lazily
    heavy = tuple(LAZY_THIRD_PARTY)
    assert {"mujoco", "dask", "distributed", "pyarrow", "matplotlib", "numba"} <= set(heavy)
    code = ("import quadcrawler, sys; import quadcrawler as qc; [getattr(qc, n) for n in "
            "('load_machine', 'forward_twist', 'Scenario')]; "
            f"print([m for m in {heavy!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]", f"import quadcrawler loads {out}"


# Every name ``quadcrawler`` exported when the layers were drawn (issue 24): a later change
# may add names, but may not drop one of these without changing this list on purpose.
PUBLIC_NAMES = (
    "CSV_COLUMNS", "DEFAULT_TASK", "LEG_NAMES", "NAMED_SOILS", "TWIST_NAMES",
    "ContactJacobians", "ContactWarning", "ExternalForce", "FlatTerrain", "HeightmapTerrain",
    "InputError", "InputProfile", "JointLimitEvent", "JointLimitWarning", "Leg", "Machine",
    "PostureSolution", "RateSolution", "Scenario", "SimulationResult", "SlopeTerrain", "Soil",
    "Solution", "SprocketSolution", "StabilityMargins", "StabilityResult", "State",
    "StepTerrain", "Terrain", "Trajectory", "TwistSolution", "alpha_jacobians",
    "constraint_jacobians", "contact_frames", "coordinated_sprocket_rates", "format_table",
    "forward_twist", "initial_state", "inverse_rates", "load_machine", "load_scenario",
    "machine_from_dict", "pack_rates", "posture_inverse", "read_trajectory_csv",
    "scenario_from_dict", "simulate", "simulate_reference", "sprocket_positions",
    "sprocket_positions_world", "stability_analysis", "stability_margins", "stability_report",
    "unpack_rates",
)


@pytest.mark.parametrize("name", PUBLIC_NAMES)
def test_every_name_exported_at_issue_24_still_resolves(name):
    assert name in quadcrawler.__all__, f"quadcrawler.__all__ no longer lists {name}"
    assert getattr(quadcrawler, name) is not None, name


def test_every_public_name_resolves():
    for name in quadcrawler.__all__:
        assert getattr(quadcrawler, name) is not None, name
    assert callable(quadcrawler.simulate)  # the function, not a module of that name
    for name in quadcrawler._SUBPACKAGES:
        assert getattr(quadcrawler, name).__name__ == f"{PACKAGE}.{name}"


MAX_LINES = 800
SIZE_EXCUSE = "one coherent unit"
"""What a module above :data:`MAX_LINES` lines must say in its docstring (and why)."""


def test_modules_stay_small_unless_they_say_why():
    offenders = []
    for path in sorted(ROOT.rglob("*.py")):
        text = path.read_text()
        lines = text.count("\n")
        if lines > MAX_LINES and SIZE_EXCUSE not in (ast.get_docstring(ast.parse(text)) or ""):
            offenders.append(f"{_rel(path)}: {lines} lines")
    assert not offenders, (
        f"modules above {MAX_LINES} lines whose docstring does not say why they are "
        f"'{SIZE_EXCUSE}' (split them, or say why not):\n  " + "\n  ".join(offenders))


def test_argparse_lives_in_the_command_only():
    users = sorted(str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py")
                   if "argparse" in p.read_text())
    assert users == ["app/cli.py", "app/cli_bus.py"]  # the command line and its bus commands


# --- the folder list of docs/architecture.md -------------------------------------------------

_PATH = re.compile(r"^[\w./]+(\.py|/)$")


def folder_list(path: Path = ARCHITECTURE) -> list[tuple[int, str, list[str]]]:
    """(line number, the entry, further paths named) per bullet of "The folder list"."""
    lines = path.read_text().splitlines()
    start = lines.index("## The folder list")
    out = []
    for number, line in enumerate(lines[start + 1:], start + 2):
        if line.startswith("## "):
            break
        if line.startswith("- "):
            names = re.findall(r"`([^`]+)`", line)
            out.append((number, names[0], [n for n in names[1:] if _PATH.match(n)]))
    return out


def test_the_folder_list_matches_the_tree():
    listed = {entry.rstrip("/") for _, entry, _ in folder_list()}
    tree = {p.name for p in ROOT.iterdir() if p.suffix == ".py"} | {
        p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    unlisted = sorted(tree - listed)
    assert not unlisted, f"packages and modules missing from the folder list of " \
                         f"{ARCHITECTURE.name}: {unlisted}"
    problems = []
    for number, entry, paths in folder_list():
        here = ROOT / entry.rstrip("/")
        if not here.exists() or (entry.endswith("/") != here.is_dir()):
            problems.append(f"{ARCHITECTURE.name}:{number}: {entry} does not exist")
        for name in paths:
            if not any((base / name.rstrip("/")).exists() for base in (here, ROOT)):
                problems.append(f"{ARCHITECTURE.name}:{number}: {name} (in {entry}) does not exist")
    assert not problems, "\n".join(problems)


def test_the_paths_the_architecture_names_exist():
    repo = ARCHITECTURE.parents[1]
    text = ARCHITECTURE.read_text()
    start = text.index("## The folder list")
    missing = sorted({name for name in re.findall(r"`([^`]+)`", text[:start] + text[
        text.index("Where to look"):]) if "/" in name.rstrip("/") and _PATH.match(name)
        and not any((base / name.rstrip("/")).exists() for base in (ROOT, ROOT.parent, repo))})
    assert not missing, f"{ARCHITECTURE.name} names paths that do not exist: {missing}"


def test_the_graph_counts_every_import_that_can_run(tmp_path):
    # a small package of the same name, read by the same code as the real one
    files = {
        "__init__.py": "from .low import A\n_LAZY = {'B': '.high'}\n"
                       "def __getattr__(name):\n    import importlib\n"
                       "    return importlib.import_module(_LAZY[name], __name__)\n",
        "low.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                  "    from .high import B  # types only: exempt\nelse:\n    from . import other\n"
                  "A = 1\ndef f():\n    try:\n        from .pkg.deep import x\n"
                  "    except ImportError:\n        pass\n",
        "other.py": "",
        "high.py": "B = 2\nclass K:\n    def m(self):\n        from quadcrawler import low\n",
        "dyn.py": "import importlib\ndef g(name):\n    return importlib.import_module(name)\n",
        "pkg/__init__.py": "", "pkg/deep.py": "x = 1\n",
    }
    root = tmp_path / PACKAGE
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    graph = import_graph(root)
    got = {(i.source, i.target, i.lazy) for i in graph.imports}
    q = PACKAGE
    assert (f"{q}.low", f"{q}.other", False) in got  # in the else branch of TYPE_CHECKING
    assert not any(s == f"{q}.low" and t == f"{q}.high" for s, t, _ in got)  # type only
    assert (f"{q}.low", f"{q}.pkg.deep", True) in got  # inside a function, in a try block
    assert (f"{q}.low", f"{q}.pkg", True) in got  # importing pkg.deep runs pkg/__init__
    assert (f"{q}.high", f"{q}.low", True) in got  # in a method, an absolute import
    assert (q, f"{q}.high", True) in got and (q, f"{q}.low", False) in got  # lazy and eager
    assert [u.split(": ", 1)[1] for u in graph.unresolved] == ["import_module(name)"]
    cycles = [c for c in _strongly_connected(graph.edges()) if len(c) > 1]
    assert cycles == []  # low -> high is type-only, high -> low is not: no cycle
