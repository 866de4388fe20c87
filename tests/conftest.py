"""Shared test fixtures: random machines and states, seeded."""

from __future__ import annotations

import json
import math
import sys
import tomllib
from importlib import resources
from typing import Any

import numpy as np
import pytest

# Bytecode caches even where PYTHONDONTWRITEBYTECODE is set (as on this machine): without
# them every pytest-xdist worker compiles the package and re-runs pytest's assertion
# rewriting of every test module at each run, ~4 s of CPU a worker of the ~7 s it takes to
# collect (2.5-3 s with the caches). They go where numba's kernel caches already go
# (__pycache__ folders, ignored by git); a fresh checkout writes them on its first run.
# Set before the package is first imported (the next line).
sys.dont_write_bytecode = False

from quadcrawler import Machine, State, load_machine, machine_from_dict  # noqa: E402


def default_machine_dict() -> dict[str, Any]:
    """The shipped default machine file as a fresh dict (to mutate in a test)."""
    text = (resources.files("quadcrawler") / "data" / "machines" / "default.toml").read_text()
    return tomllib.loads(text)


def random_machine_dict(rng: np.random.Generator) -> dict:
    """A valid machine table with random geometry (front/rear, left/right kept)."""
    legs = []
    for i in range(4):
        front = i < 2
        left = i % 2 == 0
        x = rng.uniform(0.8, 2.5) * (1 if front else -1)
        y = rng.uniform(0.5, 1.5) * (1 if left else -1)
        lo = rng.uniform(5.0, 40.0)
        hi = rng.uniform(70.0, 89.0)
        legs.append(
            {
                "hip": [float(x), float(y), float(rng.uniform(-0.8, 0.1))],
                "link_length": float(rng.uniform(0.6, 2.0)),
                "direction": str(rng.choice(["forward", "backward"])),
                "alpha_limits_deg": [float(lo), float(hi)],
                "outrigger": float(rng.uniform(0.0, 0.3)),
                "outrigger_limits": [0.0, 0.5],
                "sprocket_radius": float(rng.uniform(0.2, 0.5)),
            }
        )
    return {
        "name": "random",
        "platform": {"mass": float(rng.uniform(2000, 20000)), "size": [4.0, 2.0, 0.8]},
        "leg": legs,
    }


def random_machine(rng: np.random.Generator) -> Machine:
    return machine_from_dict(random_machine_dict(rng))


def random_state(machine: Machine, rng: np.random.Generator, tilt_deg: float = 20.0) -> State:
    alpha = rng.uniform(machine.alpha_lower + 0.05, machine.alpha_upper - 0.05)
    rpy = np.radians(rng.uniform(-tilt_deg, tilt_deg, 3))
    rpy[2] = rng.uniform(-np.pi, np.pi)
    return State.from_rpy(machine, alpha, rpy, rng.uniform(-5, 5, 3))


@pytest.fixture
def default_machine() -> Machine:
    return load_machine("default")


@pytest.fixture(params=range(5), ids=lambda k: f"seed{k}")
def machine_and_rng(request) -> tuple[Machine, np.random.Generator]:
    rng = np.random.default_rng(1000 + request.param)
    return random_machine(rng), rng


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(v)}"
                               for k, v in value.items()) + "}"
    raise TypeError(type(value))


def dump_toml(data: dict[str, Any]) -> str:
    """A minimal TOML writer (inline tables; enough for these tests)."""
    return "".join(f"{json.dumps(str(k))} = {_toml_value(v)}\n" for k, v in data.items())


# paths into nested TOML data, for the property tests that mutate files


def key_paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out: list[tuple] = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out.extend(key_paths(v, (*prefix, k)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((*prefix, i))
            out.extend(key_paths(v, (*prefix, i)))
    return out


def table_paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out: list[tuple] = [prefix] if isinstance(node, dict) else []
    if isinstance(node, dict):
        for k, v in node.items():
            out.extend(table_paths(v, (*prefix, k)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.extend(table_paths(v, (*prefix, i)))
    return out


def get_path(node: Any, path: tuple) -> Any:
    for k in path:
        node = node[k]
    return node


# --------------------------------------------------------------------------- scheduling

SHARED_FIXTURES = ("client", "runs", "mujoco_oil_runs", "hydraulic_fault_runs", "slope_run",
                   "trajectories", "pitch_run")
"""Module-scoped fixtures that cost seconds (closed-loop runs, a Dask cluster, simulated
trajectories): the tests that use one run on one pytest-xdist worker (``--dist
loadgroup``, in ``pyproject.toml``), so the fixture is computed once, not once per
worker that happens to get one of its tests."""


def pytest_collection_modifyitems(config, items):
    """Slow tests first (the long ones then do not form the tail of a parallel run), and
    an ``xdist_group`` per shared expensive fixture (see :data:`SHARED_FIXTURES`)."""
    for item in items:
        used = [f for f in SHARED_FIXTURES if f in getattr(item, "fixturenames", ())]
        if used:
            item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}.{used[0]}"))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
