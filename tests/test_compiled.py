"""The install-time kernels (``quadcrawler._aot``) against numba's JIT, and the choice between them.

The agreement tests need the extension that ``pip install`` builds: they skip
where the package is imported from a source tree that was not installed (a
worktree on ``PYTHONPATH``), and :func:`test_the_install_built_the_extension`
fails where it was installed and the build is missing or stale.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

import quadcrawler
from quadcrawler import _compiled
from quadcrawler.contact import initial_state
from quadcrawler.scenario import load_scenario

PACKAGE = Path(quadcrawler.__file__).resolve().parent


def _installed_from_this_tree() -> bool:
    """True when the imported package is the one ``pip install`` (editable or not) installed."""
    try:
        dist = metadata.distribution("quadcrawler")
    except metadata.PackageNotFoundError:
        return False
    direct = dist.read_text("direct_url.json")
    if direct and json.loads(direct).get("dir_info", {}).get("editable"):
        url = json.loads(direct)["url"]
        return PACKAGE.is_relative_to(Path(url.removeprefix("file://")).resolve())
    return any(Path(dist.locate_file(f)).resolve() == PACKAGE / "__init__.py"
               for f in dist.files or [] if str(f).endswith("quadcrawler/__init__.py"))


def _aot():
    module, reason = _compiled._aot_module()
    if module is None:
        pytest.skip(f"no usable install-time build here: {reason}")
    return _compiled.KernelSet("aot", "", **{n: getattr(module, n) for n in _compiled.EXPORTS})


def test_the_install_built_the_extension(monkeypatch):
    monkeypatch.delenv(_compiled.ENV_JIT, raising=False)
    if not _installed_from_this_tree():
        pytest.skip("the package is imported from a tree pip did not install")
    module, reason = _compiled._aot_module()
    assert module is not None, reason
    assert tuple(module.source_digest()) == _compiled.source_digest()


def _run(kernels, scenario, monkeypatch):
    from quadcrawler.engines.kinematic import simulate

    monkeypatch.setattr(_compiled, "_loaded", kernels)
    return simulate(scenario)


@pytest.mark.parametrize("name", ["pitch", "rough", "slope", "turn"])
def test_the_simulator_agrees_with_the_jit(name, monkeypatch):
    aot = _aot()
    scenario = load_scenario(name)
    if scenario.n_steps > 4000:  # the first seconds are enough to exercise every branch
        from dataclasses import replace

        scenario = replace(scenario, duration=4.0)
    a = _run(aot, scenario, monkeypatch).trajectory
    j = _run(_compiled.jit_kernels(), scenario, monkeypatch).trajectory
    for field in ("position_a", "R_ab", "alpha", "beta", "twist_b", "alpha_rate",
                  "sprocket_rate", "gap"):
        x, y = getattr(a, field), getattr(j, field)
        scale = max(1.0, float(np.max(np.abs(y))))
        assert np.max(np.abs(x - y)) <= 1e-12 * scale, field
    assert np.max(np.abs(a.residual - j.residual)) <= 1e-12


def test_the_terrain_queries_and_margins_agree_with_the_jit(monkeypatch):
    aot, jit = _aot(), _compiled.jit_kernels()
    rough = load_scenario("rough")
    kind, params = rough.terrain.kernel_params()
    params = np.ascontiguousarray(params, dtype=float)
    rng = np.random.default_rng(3)
    xs, ys = rng.uniform(-3, 3, 40), rng.uniform(-3, 3, 40)
    for x, y in zip(xs, ys, strict=True):
        assert np.allclose(aot.height_normal(kind, params, x, y),
                           jit.height_normal(kind, params, x, y), rtol=0, atol=1e-13)
        assert np.allclose(aot.patch_plane(kind, params, x, y, 0.6, 0.8, 1.2, 0.5),
                           jit.patch_plane(kind, params, x, y, 0.6, 0.8, 1.2, 0.5),
                           rtol=0, atol=1e-13)
    outs = []
    for k in (aot, jit):
        h, n = np.empty(40), np.empty((40, 3))
        k.batch_height_normal(kind, params, xs.copy(), ys.copy(), h, n)
        outs.append((h, n))
    assert np.allclose(outs[0][0], outs[1][0], atol=1e-13)
    assert np.allclose(outs[0][1], outs[1][1], atol=1e-13)

    from quadcrawler.stability.fast import stability_margins

    scenario = load_scenario("slope")
    state = initial_state(scenario)
    results = []
    for k in (aot, jit):
        monkeypatch.setattr(_compiled, "_loaded", k)
        results.append(stability_margins(scenario.machine, state, scenario.terrain,
                                         np.array([0.3, -0.2, 0.1])))
    a, j = results
    assert abs(a.static_margin_m - j.static_margin_m) <= 1e-12
    assert abs(a.fasm - j.fasm) <= 1e-9 * max(1.0, abs(j.fasm))
    assert abs(a.nesm_m - j.nesm_m) <= 1e-12
    assert (a.fasm_edge, a.nesm_edge, a.n_edges) == (j.fasm_edge, j.nesm_edge, j.n_edges)


def test_a_simulate_with_the_extension_never_imports_numba():
    _aot()
    code = ("import sys; from quadcrawler.scenario import load_scenario; "
            "from quadcrawler.engines.kinematic import simulate; "
            "r = simulate(load_scenario('step')); r.metrics(); "
            "print(sorted(m for m in ('numba', 'llvmlite', 'scipy') if m in sys.modules))")
    env = {k: v for k, v in __import__("os").environ.items() if k != _compiled.ENV_JIT}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env).stdout.strip()
    assert out == "[]"


class _FakeModule:
    def __init__(self, digest):
        self._digest = digest

    def source_digest(self):
        return self._digest


def test_a_stale_missing_or_refused_build_falls_back_to_the_jit(monkeypatch):
    real = _compiled.import_module
    monkeypatch.delenv(_compiled.ENV_JIT, raising=False)

    def fake(digest):
        def imp(name):
            if name == "quadcrawler._aot":
                if digest is None:
                    raise ImportError("no module named quadcrawler._aot")
                return _FakeModule(digest)
            return real(name)
        return imp

    stale = tuple(d + 1 for d in _compiled.source_digest())
    monkeypatch.setattr(_compiled, "import_module", fake(stale))
    module, reason = _compiled._aot_module()
    assert module is None and "older than" in reason
    monkeypatch.setattr(_compiled, "import_module", fake(None))
    module, reason = _compiled._aot_module()
    assert module is None and "no install-time build" in reason
    current = _compiled.source_digest()
    monkeypatch.setattr(_compiled, "import_module", fake(current))
    module, reason = _compiled._aot_module()
    assert module is not None and reason == ""
    monkeypatch.setenv(_compiled.ENV_JIT, "1")
    module, reason = _compiled._aot_module()
    assert module is None and _compiled.ENV_JIT in reason
    # the fallback is the JIT dispatchers themselves
    monkeypatch.setattr(_compiled, "_loaded", None)
    k = _compiled.kernels()
    from quadcrawler import _kernels

    assert k.source == "jit" and k.run_steps is _kernels.run_steps
    monkeypatch.setattr(_compiled, "_loaded", None)


def test_the_digest_follows_every_source_file(tmp_path):
    for rel in _compiled.SOURCES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes((PACKAGE / rel).read_bytes())
    base = _compiled.source_digest(tmp_path)
    assert base == _compiled.source_digest()
    for rel in _compiled.SOURCES:
        f = tmp_path / rel
        text = f.read_bytes()
        f.write_bytes(text + b"\n# an edit\n")
        assert _compiled.source_digest(tmp_path) != base, rel
        f.write_bytes(text)


def _module_file(name: str) -> str:
    return str(Path(*name.split(".")[1:]).with_suffix(".py"))


def test_the_digest_covers_every_module_the_compiled_code_comes_from():
    """Each exported kernel, and each compiled function it reaches, lives in SOURCES;
    and every package module those files import (their constants) is in SOURCES too."""
    from importlib import import_module

    from numba.core.registry import CPUDispatcher

    seen, todo = set(), [getattr(import_module(_compiled.JIT_HOMES[n]), n)
                         for n in _compiled.EXPORTS]
    modules = set()
    while todo:
        d = todo.pop()
        if id(d) in seen:
            continue
        seen.add(id(d))
        fn = getattr(d, "py_func", d)
        modules.add(fn.__module__)
        for name in fn.__code__.co_names:
            g = fn.__globals__.get(name)
            if isinstance(g, CPUDispatcher):
                todo.append(g)
    assert {_module_file(m) for m in modules} <= set(_compiled.SOURCES)
    # Python run on import, never compiled: the compile notice, the cache check
    runtime_only = {"_notice.py", "_jit_cache.py"}
    for rel in _compiled.SOURCES:
        name = "quadcrawler." + rel[:-3].replace("/", ".")
        pkg = name.split(".")[:-1]
        for node in ast.parse((PACKAGE / rel).read_text()).body:
            if isinstance(node, ast.ImportFrom) and node.level:
                base = pkg[: len(pkg) - node.level + 1]
                target = ".".join(base + (node.module.split(".") if node.module else []))
                f = _module_file(target)
                assert f in _compiled.SOURCES or f in runtime_only, f"{rel} imports {target}"
