"""numba's on-disk cache follows every kernel source, not only the file of each kernel."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numba.core.config
import pytest

import quadcrawler
from quadcrawler import _jit_cache

PROBE = """
import numpy as np
from quadcrawler import _params as p
from quadcrawler import _terrain_kernels as t
print(t.height_grad(p.FLAT, np.array([0.5, 1.0, 0.0, 7.0]), 1.0, 1.0)[0])
"""


def _fake_tree(root: Path) -> None:
    for rel in _jit_cache.KERNEL_SOURCES:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(f"# {rel}\n")


def _cache_files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*.nb[ic]")}


def test_an_edit_of_any_kernel_source_clears_the_cached_kernels(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.core.config, "CACHE_DIR", "")  # the in-tree __pycache__
    _fake_tree(tmp_path)
    ours = [tmp_path / "__pycache__" / "_kernels.run_steps-10.py311.nbi",
            tmp_path / "__pycache__" / "_terrain_kernels.height_grad-5.py311.1.nbc",
            tmp_path / "control" / "__pycache__" / "_kernels.build_qp-185.py311.nbi"]
    other = tmp_path / "__pycache__" / "somebody_else.f-1.py311.nbi"
    for p in [*ours, other]:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    assert _jit_cache.ensure_fresh(tmp_path, force=True)  # no stamp yet: cleared
    assert _cache_files(tmp_path) == {str(other.relative_to(tmp_path))}
    assert (tmp_path / "__pycache__" / _jit_cache.STAMP).read_text().strip() == \
        _jit_cache.kernel_digest(tmp_path)
    ours[0].write_bytes(b"y")  # compiled again from the current sources
    assert not _jit_cache.ensure_fresh(tmp_path, force=True)  # same sources: kept
    assert ours[0].exists()
    (tmp_path / "_params.py").write_text("FLAT = 1\n")  # a file no kernel's own
    assert _jit_cache.ensure_fresh(tmp_path, force=True)
    assert not ours[0].exists() and other.exists()


def test_the_digest_covers_every_file_with_kernels():
    root = Path(quadcrawler.__file__).parent
    with_njit = {str(p.relative_to(root)) for p in root.rglob("*.py")
                 if "@njit" in p.read_text() or "njit(" in p.read_text()}
    assert with_njit <= set(_jit_cache.KERNEL_SOURCES), with_njit - set(_jit_cache.KERNEL_SOURCES)


@pytest.mark.slow
def test_a_kernel_compiled_against_an_old_constant_is_not_loaded(tmp_path):
    """The layout codes of ``_params.py`` are compile-time constants of the terrain kernels:
    numba alone keeps the kernel compiled against the old codes (a flat terrain then reads
    as a slope, 7.5 m instead of 0.5 m); the cache check recompiles it."""
    pkg = tmp_path / "quadcrawler"
    shutil.copytree(Path(quadcrawler.__file__).parent, pkg,
                    ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.pyd"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "QUADCRAWLER_JIT": "1"}
    env.pop("NUMBA_CACHE_DIR", None)

    def run() -> float:
        out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                             text=True, check=True, cwd=tmp_path)
        return float(out.stdout.strip().splitlines()[-1])

    assert run() == 0.5
    assert any(pkg.joinpath("__pycache__").glob("_terrain_kernels.height_grad-*.nbi"))
    params = pkg / "_params.py"
    text = params.read_text()
    assert "FLAT, SLOPE, STEP, GRID = 0, 1, 2, 3" in text
    params.write_text(text.replace("FLAT, SLOPE, STEP, GRID = 0, 1, 2, 3",
                                   "FLAT, SLOPE, STEP, GRID = 1, 0, 2, 3"))
    assert run() == 0.5
