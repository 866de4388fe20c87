"""Cross-references in the docstrings, comments and docs name real objects.

Every Sphinx role (``:mod:``, ``:class:``, ``:func:``, ``:meth:``, ``:data:``, ``:attr:``,
``:exc:``) in ``src/quadcrawler/**/*.py``, ``docs/*.md`` and ``README.md`` must resolve, and so
must every plain dotted ``quadcrawler.x.y`` mention, backticked or not.

A full dotted path (``quadcrawler.x.Y``, ``~quadcrawler.x.Y``, ``numpy.ndarray``) resolves by
import and ``getattr``. A short one resolves the way Sphinx's Python domain looks it up from
where it is written: inside a class, ``module.Class.name``; then ``module.name`` (which
includes every name the module binds, its imports too); then the name as a full path, then
``quadcrawler.name``. A leading dot (``:func:`.reference_step```) also accepts any module or
object of the package whose full name ends in ``.reference_step`` (Sphinx's suffix search).
Docs files have no module: their short names resolve against ``quadcrawler`` only.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import types
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import quadcrawler

ROOT = Path(quadcrawler.__file__).parent
REPO = Path(__file__).resolve().parents[1]
ROLES = ("mod", "class", "func", "meth", "data", "attr", "exc")
ROLE = re.compile(":(" + "|".join(ROLES) + r"):`([^`\n]+)`")
DOTTED = re.compile(r"(?<![\w./\\-])quadcrawler(?:\.[A-Za-z_]\w*)+")

FILE_SUFFIXES = {
    # ``quadcrawler.dbc`` is the shipped CAN database's file name, not a module
    "dbc", "toml", "csv", "json", "npy", "rrd", "log", "mp4", "png", "html", "parquet",
}
IMPORT = re.compile(r"^\s*from (quadcrawler(?:\.\w+)*) import (\([^)]*\)|[^\n#]+)", re.M)

OPTIONAL_MODULES = {
    # named in the text, but need not import everywhere the tests run
    "quadcrawler._aot": "the install-time build of the kernels: absent where no compiler ran "
                        "at install, or where the source tree is on PYTHONPATH",
}


@dataclass(frozen=True)
class Ref:
    path: Path
    line: int
    role: str  # "" for a plain dotted mention
    target: str
    module: str | None  # the module it is written in (None in docs)
    cls: str | None  # the class it is written in, dotted if nested

    def where(self) -> str:
        return f"{self.path.relative_to(REPO)}:{self.line}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _classes(tree: ast.Module) -> list[tuple[int, int, str]]:
    """(first line, last line, dotted name) of every class, outer ones first."""
    out = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                name = f"{prefix}{child.name}"
                start = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                out.append((start, child.end_lineno or child.lineno, name))
                visit(child, f"{name}.")
            elif not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                visit(child, prefix)
            else:
                visit(child, prefix)  # methods: their docstrings are in the class's context

    visit(tree, "")
    return out


def _sources() -> list[tuple[Path, str | None, list[tuple[int, int, str]]]]:
    out: list[tuple[Path, str | None, list[tuple[int, int, str]]]] = []
    for path in sorted(ROOT.rglob("*.py")):
        out.append((path, _module_name(path), _classes(ast.parse(path.read_text()))))
    for path in [*sorted((REPO / "docs").glob("*.md")), REPO / "README.md"]:
        out.append((path, None, []))
    return out


@cache
def references() -> tuple[Ref, ...]:
    refs = []
    for path, module, classes in _sources():
        for number, line in enumerate(path.read_text().splitlines(), 1):
            cls = None
            for start, end, name in classes:  # the innermost class around the line
                if start <= number <= end:
                    cls = name
            for match in ROLE.finditer(line):
                content = match.group(2)
                titled = re.fullmatch(r".*<(.+)>", content)  # :class:`the title <Target>`
                target = (titled.group(1) if titled else content).strip()
                refs.append(Ref(path, number, match.group(1), target, module, cls))
            for match in DOTTED.finditer(ROLE.sub("", line)):
                if match.group(0).rsplit(".", 1)[1] not in FILE_SUFFIXES:
                    refs.append(Ref(path, number, "", match.group(0), module, cls))
        if module is None:  # docs: ``from quadcrawler.x import a, b`` in their code
            text = path.read_text()
            for match in IMPORT.finditer(text):
                number = text.count("\n", 0, match.start(1)) + 1
                for name in match.group(2).strip("()").replace("\n", " ").split(","):
                    name = name.split(" as ")[0].strip()
                    if name:
                        refs.append(Ref(path, number, "", f"{match.group(1)}.{name}", None, None))
    return tuple(refs)


# --- resolving -------------------------------------------------------------------------------


class _Attribute:
    """An attribute a class declares (a dataclass field, an annotation, ``self.x = ...``)."""


def _declared(cls: type, name: str) -> bool:
    for klass in inspect.getmro(cls):
        if name in getattr(klass, "__dict__", {}).get("__annotations__", {}):
            return True
        if name in (getattr(klass, "__slots__", ()) or ()):
            return True
    if dataclasses.is_dataclass(cls) and name in {f.name for f in dataclasses.fields(cls)}:
        return True
    if name in getattr(cls, "_fields", ()):  # a NamedTuple
        return True
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return False
    return re.search(rf"\bself\.{re.escape(name)}\s*(:[^=\n]+)?=", source) is not None


def _getattr(obj: Any, name: str) -> Any:
    try:
        return getattr(obj, name)
    except AttributeError:
        pass
    if isinstance(obj, type) and _declared(obj, name):
        return _Attribute()
    if isinstance(obj, types.ModuleType) and name in getattr(obj, "__annotations__", {}):
        return _Attribute()
    return None


@cache
def resolve(path: str) -> Any:
    """The object a full dotted path names, or None."""
    parts = path.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        break
    else:
        return None
    for name in parts[k:]:
        obj = _getattr(obj, name)
        if obj is None:
            return None
    return obj


@cache
def _package_modules() -> tuple[str, ...]:
    return tuple(sorted(_module_name(p) for p in ROOT.rglob("*.py")
                        if p.name != "__main__.py"))


def candidates(ref: Ref) -> list[str]:
    """Full paths to try, in Sphinx's order, for a reference as written."""
    target = ref.target.lstrip("~")
    if target.startswith("."):
        target = target[1:]
    out = []
    if ref.module is not None:
        if ref.cls is not None:
            parts = ref.cls.split(".")
            out += [f"{ref.module}.{'.'.join(parts[:k])}.{target}"
                    for k in range(len(parts), 0, -1)]
        out.append(f"{ref.module}.{target}")
    out += [target, f"{quadcrawler.__name__}.{target}"]
    return out


def _kind_ok(role: str, obj: Any) -> bool:
    if role == "mod":
        return isinstance(obj, types.ModuleType)
    if role == "exc":
        return isinstance(obj, type) and issubclass(obj, BaseException)
    if role == "class":
        return isinstance(obj, type)
    if role in ("func", "meth"):  # a function, a method, a numba dispatcher, a property
        return callable(obj) or isinstance(obj, property)
    return True


def find(ref: Ref) -> Any:
    for name in candidates(ref):
        obj = resolve(name)
        if obj is not None and _kind_ok(ref.role, obj):
            return obj
    target = ref.target.lstrip("~")
    if target.startswith("."):  # Sphinx's suffix search, over the package
        for module in _package_modules():
            if module.endswith(target):
                return resolve(module)
            obj = resolve(f"{module}{target}")
            if obj is not None and _kind_ok(ref.role, obj):
                return obj
    return None


def _failures(refs: list[Ref] | tuple[Ref, ...]) -> list[str]:
    out = []
    for ref in refs:
        if ref.target.lstrip("~") in OPTIONAL_MODULES:
            continue
        if find(ref) is None:
            written = f":{ref.role}:`{ref.target}`" if ref.role else ref.target
            context = "" if ref.module is None else f" (in {ref.module}" + (
                f".{ref.cls})" if ref.cls else ")")
            out.append(f"{ref.where()}: {written}{context}")
    return out


def test_the_test_finds_references_and_resolves_like_sphinx():
    refs = references()
    assert len([r for r in refs if r.role]) > 500 and len([r for r in refs if not r.role]) > 50
    here = ROOT / "control" / "controller.py"
    short = Ref(here, 1, "class", "Controller", "quadcrawler.control.controller", None)
    assert find(short) is quadcrawler.control.controller.Controller
    dotted = Ref(here, 1, "func", ".reference_step", "quadcrawler.control.controller", None)
    assert find(dotted) is not None
    assert find(Ref(here, 1, "mod", "quadcrawler.control.no_such_module", None, None)) is None
    assert find(Ref(here, 1, "class", "NoSuchClass", "quadcrawler.control.controller",
                    "Controller")) is None
    assert find(Ref(here, 1, "mod", "quadcrawler.errors.InputError", None, None)) is None
    assert find(Ref(here, 1, "class", "quadcrawler.load_machine", None, None)) is None
    field = Ref(here, 1, "attr", "State.alpha", "quadcrawler.state", None)  # a dataclass field
    assert find(field) is not None


def test_every_role_resolves():
    failures = _failures([r for r in references() if r.role])
    assert not failures, (f"{len(failures)} cross-reference(s) that name no object:\n  "
                          + "\n  ".join(failures))


def test_every_dotted_quadcrawler_name_is_real():
    failures = _failures([r for r in references() if not r.role])
    assert not failures, (f"{len(failures)} quadcrawler.x.y mention(s) that name no module "
                          "or object:\n  " + "\n  ".join(failures))
