"""Loader-level tests of the machine and scenario files (docs/conventions.md sections 3-4).

Every validation rule gets its own test: the loaders raise
:class:`quadcrawler.errors.InputError` naming the file, the key and the
offending value, and nothing else.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import quadcrawler as qc
from quadcrawler import load_machine, load_scenario, machine_from_dict, scenario_from_dict
from quadcrawler.errors import InputError

from conftest import default_machine_dict, dump_toml

SHIPPED_SCENARIOS = ("pitch", "roll", "heave", "drive")


# --------------------------------------------------------------------------- helpers



def shipped_text(kind: str, name: str) -> str:
    folder = {"machine": "machines", "scenario": "scenarios"}[kind]
    return (resources.files("quadcrawler") / "data" / folder / f"{name}.toml").read_text()




def short_scenario_dict(**over: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "machine": "default",
        "duration": 0.05,
        "dt": 0.01,
        "initial": {"alpha_deg": [60.0, 60.0, 60.0, 60.0]},
        "terrain": {"kind": "flat"},
        "inputs": {
            "time": [0.0, 0.05],
            "alpha_rate_deg_s": [[1.0, 1.0, -1.0, -1.0], [1.0, 1.0, -1.0, -1.0]],
            "sprocket": "coordinated",
            "forward_speed": [0.0, 0.1],
        },
    }
    data.update(over)
    return data


def raises_input_error(fn, *args, **kw) -> InputError:
    with pytest.raises(InputError) as info:
        fn(*args, **kw)
    err = info.value
    assert "\n" not in err.one_line()
    assert str(err) == err.one_line()
    return err


def machine_error(data: dict[str, Any]) -> InputError:
    err = raises_input_error(machine_from_dict, data, file="m.toml")
    assert err.file == "m.toml"
    assert err.one_line().startswith("m.toml:")
    return err


def scenario_error(data: dict[str, Any]) -> InputError:
    err = raises_input_error(scenario_from_dict, data, file="<dict>")
    assert err.file == "<dict>"
    return err


def set_path(data: dict[str, Any], path: tuple, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(data)
    node = out
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return out


def dotted_key(path: tuple) -> str:
    """The key an error names for ``path``: ``("leg", 1, "hip", 0)`` -> ``leg[2].hip[0]``."""
    out = ""
    for prev, k in zip((None, *path), path, strict=False):
        if isinstance(k, int):
            out += f"[{k + 1}]" if prev == "leg" else f"[{k}]"
        else:
            out += f".{k}" if out else k
    return out


def del_path(data: dict[str, Any], path: tuple) -> dict[str, Any]:
    out = copy.deepcopy(data)
    node = out
    for k in path[:-1]:
        node = node[k]
    del node[path[-1]]
    return out


# --------------------------------------------------------------------------- shipped files


def test_default_machine_values():
    m = load_machine("default")
    assert m.name == "default"
    assert m.platform_mass == 8000.0
    np.testing.assert_array_equal(m.platform_size, [4.0, 2.0, 0.8])
    assert len(m.legs) == 4
    assert [leg.name for leg in m.legs] == list(qc.LEG_NAMES)
    np.testing.assert_array_equal(
        m.hips_b, [[1.5, 1.0, -0.4], [1.5, -1.0, -0.4], [-1.5, 1.0, -0.4], [-1.5, -1.0, -0.4]]
    )
    np.testing.assert_array_equal(m.link_lengths, [1.2] * 4)
    np.testing.assert_array_equal(m.directions, [1, 1, -1, -1])
    np.testing.assert_array_equal(m.sides, [1, -1, 1, -1])
    np.testing.assert_array_equal(m.sprocket_radii, [0.3] * 4)
    np.testing.assert_array_equal(m.outriggers, [0.0] * 4)
    # SI inside: alpha limits in radians
    np.testing.assert_allclose(m.alpha_lower, [math.radians(20.0)] * 4, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.alpha_upper, [math.radians(85.0)] * 4, rtol=0, atol=1e-15)
    for leg in m.legs:
        assert leg.alpha_limits == pytest.approx((math.radians(20.0), math.radians(85.0)))
        assert leg.outrigger_limits == (0.0, 0.5)
        assert leg.crawler_length == 1.2
        assert leg.crawler_width == 0.4
    # inertia of the 8 t box 4 x 2 x 0.8 m about its centre
    a, b, c = 4.0, 2.0, 0.8
    np.testing.assert_allclose(
        m.platform_inertia_b, np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * 8000 / 12
    )
    assert m.source.endswith("default.toml")


def test_default_machine_by_path_equals_by_name(tmp_path):
    p = tmp_path / "copy.toml"
    p.write_text(shipped_text("machine", "default"))
    a, b = load_machine(p), load_machine("default")
    np.testing.assert_array_equal(a.hips_b, b.hips_b)
    np.testing.assert_array_equal(a.alpha_upper, b.alpha_upper)
    assert a.source == str(p)


@pytest.mark.parametrize("name", SHIPPED_SCENARIOS)
def test_shipped_scenarios_load(name):
    s = load_scenario(name)
    assert s.name == name
    assert s.machine.name == "default"
    assert s.duration > 0 and s.dt > 0
    assert s.n_steps == round(s.duration / s.dt)
    assert s.inputs.time.ndim == 1
    assert s.inputs.alpha_rate.shape == (s.inputs.time.size, 4)
    assert np.all(np.diff(s.inputs.time) > 0)
    assert np.all(s.initial_alpha >= s.machine.alpha_lower)
    assert np.all(s.initial_alpha <= s.machine.alpha_upper)
    np.testing.assert_allclose(s.initial_alpha, np.radians(60.0))
    assert s.inputs.sprocket == "coordinated"
    assert s.terrain.kind == "flat"


def test_scenario_degrees_become_radians():
    data = short_scenario_dict()
    data["initial"]["rpy_deg"] = [1.0, -2.0, 30.0]
    s = scenario_from_dict(data)
    np.testing.assert_allclose(s.initial_rpy, np.radians([1.0, -2.0, 30.0]))
    np.testing.assert_allclose(s.inputs.alpha_rate[0], np.radians([1.0, 1.0, -1.0, -1.0]))
    np.testing.assert_allclose(s.inputs.forward_speed, [0.0, 0.1])


def test_given_sprocket_rates():
    data = short_scenario_dict()
    inp = data["inputs"]
    del inp["sprocket"], inp["forward_speed"]
    inp["sprocket_rate"] = [[0.1, 0.2, 0.3, 0.4], [0.1, 0.2, 0.3, 0.4]]
    s = scenario_from_dict(data)
    assert s.inputs.sprocket == "given"
    np.testing.assert_allclose(s.inputs.sprocket_rate[1], [0.1, 0.2, 0.3, 0.4])


# --------------------------------------------------------------------------- immutability


def test_machine_is_frozen():
    m = load_machine("default")
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.name = "other"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.platform_mass = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.legs[0].link_length = 2.0  # type: ignore[misc]
    assert isinstance(m.legs, tuple)


@pytest.mark.parametrize(
    "array",
    ["hips_b", "link_lengths", "directions", "sides", "outriggers", "sprocket_radii",
     "alpha_lower", "alpha_upper", "platform_size", "platform_inertia_b"],
)
def test_machine_arrays_read_only(array):
    m = load_machine("default")
    a = getattr(m, array)
    assert not a.flags.writeable
    with pytest.raises(ValueError):
        a.flat[0] = 123.0


def test_leg_arrays_read_only():
    m = load_machine("default")
    with pytest.raises(ValueError):
        m.legs[0].hip_b[0] = 9.0
    assert m.hips_b[0, 0] == 1.5


# --------------------------------------------------------------------------- machine rules


def test_machine_missing_file(tmp_path):
    missing = tmp_path / "nope.toml"
    err = raises_input_error(load_machine, missing)
    assert err.file == str(missing)
    assert "no such machine file" in err.message


def test_machine_unknown_shipped_name():
    err = raises_input_error(load_machine, "defualt")
    assert err.file == "defualt"
    assert "default" in err.message  # lists the shipped names


@pytest.mark.parametrize(
    "content",
    [b"[platform\nmass = 1\n", b"name = \n", b"a = 1\na = 2\n", b"\xff\xfe\x00garbage\x81",
     b"\x00\x01\x02\x03", bytes(range(256))],
    ids=["unclosed", "novalue", "duplicate", "binary", "nul", "allbytes"],
)
def test_machine_malformed_file(tmp_path, content):
    p = tmp_path / "bad.toml"
    p.write_bytes(content)
    err = raises_input_error(load_machine, p)
    assert err.file == str(p)
    assert "TOML" in err.message or "UTF-8" in err.message


def test_machine_unreadable_path_is_folder(tmp_path):
    (tmp_path / "dir.toml").mkdir()
    err = raises_input_error(load_machine, tmp_path / "dir.toml")
    assert err.file == str(tmp_path / "dir.toml")


@pytest.mark.parametrize("n", [0, 1, 3, 5])
def test_machine_exactly_four_legs(n):
    data = default_machine_dict()
    data["leg"] = (data["leg"] * 2)[:n]
    err = machine_error(data)
    assert err.key == "leg"
    assert "four" in err.message


@pytest.mark.parametrize("value", [{"hip": [1, 1, 1]}, [1, 2, 3, 4], "legs"])
def test_machine_leg_must_be_array_of_tables(value):
    data = set_path(default_machine_dict(), ("leg",), value)
    err = machine_error(data)
    assert err.key == "leg"


@pytest.mark.parametrize(
    ("order", "key"),
    [
        ((1, 0, 2, 3), "leg[1].hip"),  # left/right swapped at the front
        ((0, 1, 3, 2), "leg[3].hip"),  # left/right swapped at the rear
        ((2, 1, 0, 3), "leg[1].hip"),  # front-left and rear-left swapped
        ((0, 3, 2, 1), "leg[2].hip"),  # front-right and rear-right swapped
        ((3, 2, 1, 0), "leg[1].hip"),  # reversed
    ],
)
def test_machine_leg_order_by_hips(order, key):
    data = default_machine_dict()
    legs = data["leg"]
    for leg in legs:
        del leg["name"]  # order is judged by the hips, not the names
    data["leg"] = [legs[i] for i in order]
    err = machine_error(data)
    assert err.key == key
    assert "leg order" in err.message


def test_machine_leg_order_equal_hips_refused():
    data = default_machine_dict()
    data["leg"][1]["hip"] = [1.5, 1.0, -0.4]  # on top of leg 1
    err = machine_error(data)
    assert err.key == "leg[1].hip"


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("platform", "mass"), 0.0),
        (("platform", "mass"), -1.0),
        (("platform", "size"), [4.0, 0.0, 0.8]),
        (("platform", "size"), [-4.0, 2.0, 0.8]),
        (("crawler", "sprocket_radius"), 0.0),
        (("crawler", "length"), -1.2),
        (("crawler", "width"), 0.0),
        (("crawler", "mass"), -600.0),
        (("leg", 1, "link_length"), 0.0),
        (("leg", 2, "link_length"), -1.2),
        (("leg", 0, "sprocket_radius"), -0.3),
        (("leg", 3, "link_mass"), 0.0),
        (("leg", 3, "mass"), -1.0),
        (("leg", 0, "outrigger"), -0.1),
    ],
)
def test_machine_positive_values(path, value):
    data = set_path(default_machine_dict(), path, value)
    err = machine_error(data)
    assert err.key is not None and err.key.startswith(dotted_key(path))
    assert err.value == value or (isinstance(value, list) and err.value in value)
    assert "positive" in err.message or "negative" in err.message


@pytest.mark.parametrize(
    "limits", [[85.0, 20.0], [50.0, 50.0], [-190.0, 20.0], [20.0, 181.0]]
)
def test_machine_alpha_limits_ordered(limits):
    data = set_path(default_machine_dict(), ("leg", 2, "alpha_limits_deg"), limits)
    err = machine_error(data)
    assert err.key == "leg[3].alpha_limits_deg"
    assert err.value == limits


def test_machine_outrigger_limits_ordered():
    data = set_path(default_machine_dict(), ("leg", 0, "outrigger_limits"), [0.5, 0.1])
    err = machine_error(data)
    assert err.key == "leg[1].outrigger_limits"


@pytest.mark.parametrize("e", [0.6, 1.0])
def test_machine_outrigger_within_limits(e):
    data = set_path(default_machine_dict(), ("leg", 1, "outrigger"), e)
    err = machine_error(data)
    assert err.key == "leg[2].outrigger"
    assert err.value == e


def test_machine_outrigger_without_limits_defaults_to_zero_range():
    data = default_machine_dict()
    del data["leg"][0]["outrigger_limits"]
    data["leg"][0]["outrigger"] = 0.2
    err = machine_error(data)
    assert err.key == "leg[1].outrigger"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    ("path", "key"),
    [
        (("platform", "mass"), "platform.mass"),
        (("platform", "size", 1), "platform.size[1]"),
        (("crawler", "sprocket_radius"), "crawler.sprocket_radius"),
        (("leg", 0, "hip", 2), "leg[1].hip[2]"),
        (("leg", 3, "link_length"), "leg[4].link_length"),
        (("leg", 1, "alpha_limits_deg", 0), "leg[2].alpha_limits_deg[0]"),
        (("leg", 2, "outrigger"), "leg[3].outrigger"),
    ],
)
def test_machine_finite_numbers(path, key, bad):
    data = set_path(default_machine_dict(), path, bad)
    err = machine_error(data)
    assert err.key == key
    assert "finite" in err.message


@pytest.mark.parametrize(
    ("path", "value", "key"),
    [
        (("platform", "mass"), "heavy", "platform.mass"),
        (("platform", "mass"), True, "platform.mass"),
        (("platform", "mass"), [8000.0], "platform.mass"),
        (("platform", "size"), 4.0, "platform.size"),
        (("platform", "size", 0), "4", "platform.size[0]"),
        (("platform",), 8000.0, "platform"),
        (("crawler",), [1, 2], "crawler"),
        (("leg", 0, "hip"), "1.5, 1, -0.4", "leg[1].hip"),
        (("leg", 0, "direction"), 1, "leg[1].direction"),
        (("leg", 0, "name"), 3, "leg[1].name"),
        (("name",), 1.0, "name"),
        (("description",), ["a"], "description"),
    ],
)
def test_machine_wrong_types(path, value, key):
    data = set_path(default_machine_dict(), path, value)
    err = machine_error(data)
    assert err.key == key
    assert err.value == value


@pytest.mark.parametrize(
    ("path", "value", "key"),
    [
        (("platform", "size"), [4.0, 2.0], "platform.size"),
        (("platform", "size"), [4.0, 2.0, 0.8, 1.0], "platform.size"),
        (("leg", 1, "hip"), [1.5, -1.0], "leg[2].hip"),
        (("leg", 1, "hip"), [], "leg[2].hip"),
        (("leg", 0, "alpha_limits_deg"), [20.0], "leg[1].alpha_limits_deg"),
        (("leg", 0, "outrigger_limits"), [0.0, 0.1, 0.5], "leg[1].outrigger_limits"),
    ],
)
def test_machine_wrong_lengths(path, value, key):
    data = set_path(default_machine_dict(), path, value)
    err = machine_error(data)
    assert err.key == key
    assert "values" in err.message


@pytest.mark.parametrize(
    ("path", "key"),
    [
        (("platform",), "platform"),
        (("platform", "mass"), "platform.mass"),
        (("platform", "size"), "platform.size"),
        (("leg",), "leg"),
        (("leg", 2, "hip"), "leg[3].hip"),
        (("leg", 2, "link_length"), "leg[3].link_length"),
        (("leg", 2, "direction"), "leg[3].direction"),
        (("leg", 2, "alpha_limits_deg"), "leg[3].alpha_limits_deg"),
    ],
)
def test_machine_missing_required_key(path, key):
    err = machine_error(del_path(default_machine_dict(), path))
    assert err.key == key
    assert "missing" in err.message


@pytest.mark.parametrize(
    ("path", "key", "suggestion"),
    [
        (("nme",), "nme", "name"),
        (("platfrom",), "platfrom", "platform"),
        (("platform", "mas"), "platform.mas", "mass"),
        (("crawler", "sprocket_radious"), "crawler.sprocket_radious", "sprocket_radius"),
        (("leg", 1, "link_lenght"), "leg[2].link_lenght", "link_length"),
        (("leg", 3, "alpha_limit_deg"), "leg[4].alpha_limit_deg", "alpha_limits_deg"),
        (("leg", 0, "zzz"), "leg[1].zzz", None),
    ],
)
def test_machine_unknown_keys(path, key, suggestion):
    data = set_path(default_machine_dict(), path, 1.0)
    err = machine_error(data)
    assert err.key == key
    assert "unknown key" in err.message
    if suggestion is None:
        assert "did you mean" not in err.message
    else:
        assert f"did you mean '{suggestion}'" in err.message


@pytest.mark.parametrize(
    ("value", "suggestion"),
    [("forwards", "forward"), ("backwrd", "backward"), ("sideways", None), ("", None)],
)
def test_machine_direction(value, suggestion):
    data = set_path(default_machine_dict(), ("leg", 0, "direction"), value)
    err = machine_error(data)
    assert err.key == "leg[1].direction"
    assert err.value == value
    assert "forward" in err.message and "backward" in err.message
    if suggestion:
        assert f"did you mean '{suggestion}'" in err.message


def test_machine_top_level_not_a_table():
    with pytest.raises(InputError):
        machine_from_dict([1, 2, 3])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "inertia",
    [
        [[1.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],  # not symmetric
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 5.0]],  # triangle inequality
        [1.0, 1.0, -1.0],
        [1.0, 1.0],
    ],
)
def test_machine_inertia_checked(inertia):
    data = set_path(default_machine_dict(), ("platform", "inertia"), inertia)
    err = machine_error(data)
    assert err.key is not None and err.key.startswith("platform.inertia")


def test_machine_inertia_given():
    data = set_path(default_machine_dict(), ("platform", "inertia"), [5000.0, 12000.0, 13000.0])
    m = machine_from_dict(data)
    np.testing.assert_allclose(np.diag(m.platform_inertia_b), [5000.0, 12000.0, 13000.0])


def test_machine_leg_overrides_crawler_defaults():
    data = default_machine_dict()
    data["leg"][2]["sprocket_radius"] = 0.45
    m = machine_from_dict(data)
    np.testing.assert_allclose(m.sprocket_radii, [0.3, 0.3, 0.45, 0.3])


@pytest.mark.parametrize(
    ("path", "key"),
    [(("platform", "mass"), "platform.mass"),
     (("leg", 0, "alpha_limits_deg", 0), "leg[1].alpha_limits_deg[0]")],
)
def test_machine_huge_integer_is_input_error(path, key):
    err = machine_error(set_path(default_machine_dict(), path, 10**400))
    assert err.key == key


def test_machine_file_huge_integer(tmp_path):
    """tomllib accepts integers of any size; beyond float range they are refused."""
    p = tmp_path / "m.toml"
    text = shipped_text("machine", "default")
    p.write_text(text.replace("mass = 8000.0", "mass = 1" + "0" * 400))
    err = raises_input_error(load_machine, p)
    assert err.key == "platform.mass"


@pytest.mark.parametrize(
    "text", ["a = " + "[" * 5000 + "]" * 5000, "a = " + "{b = " * 3000 + "1" + "}" * 3000],
    ids=["arrays", "tables"],
)
def test_deeply_nested_toml_is_input_error(tmp_path, text):
    """tomllib recurses per nesting level; too deep is an input error, not RecursionError."""
    p = tmp_path / "deep.toml"
    p.write_text(text)
    err = raises_input_error(load_machine, p)
    assert err.file == str(p)


def test_machine_error_one_line_names_file_key_value(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(
        shipped_text("machine", "default").replace("link_length = 1.2             # m",
                                                   "link_length = -2.5")
    )
    err = raises_input_error(load_machine, p)
    line = err.one_line()
    assert str(p) in line
    assert "leg[1].link_length" in line
    assert "-2.5" in line


# --------------------------------------------------------------------------- user machine


def user_machine_dict() -> dict[str, Any]:
    """A machine unlike the default: other hips, links, directions, radii.

    The hip heights are chosen so that, at alpha = 60 deg on every leg and a
    level platform, all four crawlers touch flat ground.
    """
    data = {
        "name": "user",
        "platform": {"mass": 5000.0, "size": [3.0, 1.6, 0.6]},
        "crawler": {"sprocket_radius": 0.25, "length": 1.0, "width": 0.3},
        "leg": [
            {"hip": [1.2, 0.7, -0.3], "link_length": 0.9, "direction": "backward",
             "alpha_limits_deg": [10.0, 80.0]},
            {"hip": [1.0, -0.9, -0.2], "link_length": 1.1, "direction": "forward",
             "alpha_limits_deg": [15.0, 75.0], "sprocket_radius": 0.3},
            {"hip": [-1.3, 0.8, -0.35], "link_length": 1.0, "direction": "forward",
             "alpha_limits_deg": [10.0, 80.0], "outrigger": 0.1,
             "outrigger_limits": [0.0, 0.3]},
            {"hip": [-1.1, -0.6, -0.25], "link_length": 1.3, "direction": "backward",
             "alpha_limits_deg": [5.0, 85.0]},
        ],
    }
    for leg in data["leg"]:
        r = leg.get("sprocket_radius", 0.25)
        leg["hip"][2] = -1.4 + leg["link_length"] * math.sin(math.radians(60.0)) + r
    return data


def test_user_machine_loads_and_runs(tmp_path):
    mp = tmp_path / "user.toml"
    mp.write_text(dump_toml(user_machine_dict()))
    m = load_machine(mp)
    assert m.name == "user"
    np.testing.assert_array_equal(m.directions, [-1, 1, 1, -1])
    np.testing.assert_array_equal(m.link_lengths, [0.9, 1.1, 1.0, 1.3])
    np.testing.assert_array_equal(m.sprocket_radii, [0.25, 0.3, 0.25, 0.25])
    np.testing.assert_array_equal(m.outriggers, [0.0, 0.0, 0.1, 0.0])
    np.testing.assert_allclose(m.alpha_lower, np.radians([10.0, 15.0, 10.0, 5.0]))

    sc = short_scenario_dict(machine="user.toml")
    # front against rear is not a no-slip motion for this uneven machine: with the
    # default correction the legs would follow the ground a little; keep them exact
    sc["contact"] = {"correction": "pose"}
    sp = tmp_path / "s.toml"
    sp.write_text(dump_toml(sc))
    s = load_scenario(sp)
    assert s.machine.name == "user"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # all four crawlers on the ground, no joint limit
        result = qc.simulate(s)
    assert result.events == ()
    tr = result.trajectory
    assert tr.t.size == s.n_steps + 1 == 6
    table = tr.table()
    assert np.all(np.isfinite(table))
    np.testing.assert_allclose(tr.alpha[0], np.radians(60.0))
    # joint rates as commanded, the joint angles integrate them
    np.testing.assert_allclose(tr.alpha[-1] - tr.alpha[0],
                               np.radians([1.0, 1.0, -1.0, -1.0]) * 0.05, atol=1e-9)
    # all four crawlers rest on the ground at the start
    np.testing.assert_allclose(tr.gap[0], 0.0, atol=1e-9)

    # and the default machine through the same path gives the same kind of result
    d = qc.simulate(scenario_from_dict(short_scenario_dict()))
    assert d.trajectory.table().shape == table.shape


# --------------------------------------------------------------------------- scenario rules


def test_scenario_missing_file(tmp_path):
    missing = tmp_path / "nope.toml"
    err = raises_input_error(load_scenario, missing)
    assert err.file == str(missing)
    assert "no such scenario file" in err.message


@pytest.mark.parametrize(
    "content", [b"duration = = 1\n", b"[inputs\n", b"\x89PNG\r\n\x1a\n\x00\x00", b"\xc3\x28"],
    ids=["equals", "header", "png", "bad-utf8"],
)
def test_scenario_malformed_file(tmp_path, content):
    p = tmp_path / "bad.toml"
    p.write_bytes(content)
    err = raises_input_error(load_scenario, p)
    assert err.file == str(p)


def test_scenario_empty_file(tmp_path):
    p = tmp_path / "empty.toml"
    p.write_text("")
    err = raises_input_error(load_scenario, p)
    assert err.file == str(p)
    assert err.key == "duration"


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"duration": 0.0}, "duration"),
        ({"duration": -1.0}, "duration"),
        ({"duration": math.nan}, "duration"),
        ({"duration": math.inf}, "duration"),
        ({"duration": "1 s"}, "duration"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.01}, "dt"),
        ({"dt": math.nan}, "dt"),
        ({"dt": 0.1}, "dt"),  # larger than duration
        ({"dt": 0.03}, "dt"),  # does not divide 0.05 s
        ({"duration": 100.0, "dt": 1e-6}, "dt"),  # too many steps
    ],
)
def test_scenario_duration_dt(over, key):
    err = scenario_error(short_scenario_dict(**over))
    assert err.key == key
    assert err.value == over[key] or (math.isnan(err.value) and math.isnan(over[key]))


def test_scenario_missing_duration():
    err = scenario_error(del_path(short_scenario_dict(), ("duration",)))
    assert err.key == "duration"


@pytest.mark.parametrize(
    "over", [{"duration": 1e307}, {"duration": 1e300, "dt": 1e-300}], ids=["long", "tiny-dt"]
)
def test_scenario_huge_step_count_is_input_error(over):
    err = scenario_error(short_scenario_dict(**over))
    assert err.key in ("dt", "duration")


@pytest.mark.parametrize(
    ("alpha", "key", "value"),
    [
        ([19.9, 60, 60, 60], "initial.alpha_deg[0]", 19.9),
        ([60, 85.5, 60, 60], "initial.alpha_deg[1]", 85.5),
        ([60, 60, -10, 60], "initial.alpha_deg[2]", -10.0),
        ([60, 60, 60, 90], "initial.alpha_deg[3]", 90.0),
    ],
)
def test_scenario_initial_alpha_within_machine_limits(alpha, key, value):
    data = short_scenario_dict()
    data["initial"]["alpha_deg"] = alpha
    err = scenario_error(data)
    assert err.key == key
    assert err.value == pytest.approx(value)
    assert "alpha_limits_deg" in err.message and "default" in err.message


@pytest.mark.parametrize("alpha", [[20.0, 85.0, 20.0, 85.0]])
def test_scenario_initial_alpha_at_limits_accepted(alpha):
    data = short_scenario_dict()
    data["initial"]["alpha_deg"] = alpha
    s = scenario_from_dict(data)
    np.testing.assert_allclose(s.initial_alpha, np.radians(alpha))


def test_scenario_initial_alpha_uses_user_machine_limits(tmp_path):
    (tmp_path / "user.toml").write_text(dump_toml(user_machine_dict()))
    data = short_scenario_dict(machine="user.toml")
    data["initial"]["alpha_deg"] = [60, 78, 60, 60]  # leg 2 of "user" stops at 75
    p = tmp_path / "s.toml"
    p.write_text(dump_toml(data))
    err = raises_input_error(load_scenario, p)
    assert err.file == str(p)
    assert err.key == "initial.alpha_deg[1]"
    assert "user" in err.message


@pytest.mark.parametrize(
    ("path", "value", "key"),
    [
        (("initial", "alpha_deg"), [60, 60, 60], "initial.alpha_deg"),
        (("initial", "alpha_deg"), [60, 60, 60, 60, 60], "initial.alpha_deg"),
        (("initial", "alpha_deg"), 60, "initial.alpha_deg"),
        (("initial", "alpha_deg"), [60, 60, math.nan, 60], "initial.alpha_deg[2]"),
        (("initial", "alpha_deg"), [60, 60, "60", 60], "initial.alpha_deg[2]"),
        (("initial", "rpy_deg"), [0, 0], "initial.rpy_deg"),
        (("initial", "rpy_deg"), [0, math.inf, 0], "initial.rpy_deg[1]"),
        (("initial", "rpy_deg"), [0, 89.5, 0], "initial.rpy_deg[1]"),
        (("initial", "position"), [0], "initial.position"),
        (("initial", "position"), [0, 0, 0, 0], "initial.position"),
        (("initial", "outrigger"), [0, 0, 0.6, 0], "initial.outrigger[2]"),
        (("initial", "outrigger"), [0, -0.1, 0, 0], "initial.outrigger[1]"),
        (("initial",), [60, 60, 60, 60], "initial"),
    ],
)
def test_scenario_initial_values(path, value, key):
    err = scenario_error(set_path(short_scenario_dict(), path, value))
    assert err.key == key


def test_scenario_missing_initial():
    err = scenario_error(del_path(short_scenario_dict(), ("initial",)))
    assert err.key == "initial"
    err = scenario_error(del_path(short_scenario_dict(), ("initial", "alpha_deg")))
    assert err.key == "initial.alpha_deg"


@pytest.mark.parametrize(
    ("rows", "key"),
    [
        ([[0, 0, 0], [0, 0, 0, 0]], "inputs.alpha_rate_deg_s[0]"),
        ([[0, 0, 0, 0], [0, 0, 0, 0, 0]], "inputs.alpha_rate_deg_s[1]"),
        ([0, 0, 0, 0], "inputs.alpha_rate_deg_s[0]"),
        ([], "inputs.alpha_rate_deg_s"),
        ([[0, 0, 0, 0], [0, math.nan, 0, 0]], "inputs.alpha_rate_deg_s[1][1]"),
        ([[0, 0, 0, 0], [0, 0, "fast", 0]], "inputs.alpha_rate_deg_s[1][2]"),
    ],
)
def test_scenario_input_rows_of_four(rows, key):
    err = scenario_error(set_path(short_scenario_dict(), ("inputs", "alpha_rate_deg_s"), rows))
    assert err.key == key


@pytest.mark.parametrize(
    "time", [[0.0, 0.0], [0.05, 0.0], [0.0, 0.05, 0.02], [0.0, math.nan], []]
)
def test_scenario_time_strictly_increasing(time):
    data = short_scenario_dict()
    k = max(len(time), 1)
    data["inputs"]["time"] = time
    data["inputs"]["alpha_rate_deg_s"] = [[0, 0, 0, 0]] * k
    data["inputs"]["forward_speed"] = [0.0] * k
    err = scenario_error(data)
    assert err.key is not None and err.key.startswith("inputs.time")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("alpha_rate_deg_s", [[0, 0, 0, 0]]),
        ("alpha_rate_deg_s", [[0, 0, 0, 0]] * 3),
        ("forward_speed", [0.0]),
        ("forward_speed", [0.0, 0.0, 0.0]),
    ],
)
def test_scenario_row_counts_match_time(field, value):
    err = scenario_error(set_path(short_scenario_dict(), ("inputs", field), value))
    assert err.key == f"inputs.{field}"


@pytest.mark.parametrize(
    "rate", [[[0, 0, 0, 0]], [[0, 0, 0, 0]] * 3, [[0, 0, 0]] * 2]
)
def test_scenario_sprocket_rate_rows(rate):
    data = short_scenario_dict()
    inp = data["inputs"]
    del inp["sprocket"], inp["forward_speed"]
    inp["sprocket_rate"] = rate
    err = scenario_error(data)
    assert err.key is not None and err.key.startswith("inputs.sprocket_rate")


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"sprocket_rate": [[0, 0, 0, 0]] * 2}, "inputs.sprocket_rate"),  # both given
        ({"sprocket": None, "forward_speed": None}, "inputs.sprocket"),  # neither
        ({"sprocket": "coordinatd"}, "inputs.sprocket"),
        ({"sprocket": "given"}, "inputs.sprocket"),
        ({"sprocket": 1}, "inputs.sprocket"),
    ],
)
def test_scenario_sprocket_rate_vs_coordinated(change, key):
    data = short_scenario_dict()
    for k, v in change.items():
        if v is None:
            del data["inputs"][k]
        else:
            data["inputs"][k] = v
    err = scenario_error(data)
    assert err.key == key
    if change.get("sprocket") == "coordinatd":
        assert "did you mean 'coordinated'" in err.message


def test_scenario_coordinated_without_speed_is_zero():
    data = short_scenario_dict()
    del data["inputs"]["forward_speed"]
    s = scenario_from_dict(data)
    np.testing.assert_array_equal(s.inputs.forward_speed, [0.0, 0.0])


@pytest.mark.parametrize(
    ("terrain", "key", "suggestion"),
    [
        ({"kind": "hilly"}, "terrain.kind", None),
        ({"kind": "flatt"}, "terrain.kind", "flat"),
        ({"kind": 0}, "terrain.kind", None),
        ({"kind": "flat", "heigth": 1.0}, "terrain.heigth", "height"),
        ({"kind": "flat", "height": math.nan}, "terrain.height", None),
        ("flat", "terrain", None),
    ],
)
def test_scenario_terrain(terrain, key, suggestion):
    err = scenario_error(short_scenario_dict(terrain=terrain))
    assert err.key == key
    if suggestion:
        assert f"did you mean '{suggestion}'" in err.message


@pytest.mark.parametrize(
    ("path", "key", "suggestion"),
    [
        (("durration",), "durration", "duration"),
        (("machnie",), "machnie", "machine"),
        (("initial", "alpha"), "initial.alpha", "alpha_deg"),
        (("initial", "rpy"), "initial.rpy", "rpy_deg"),
        (("inputs", "times"), "inputs.times", "time"),
        (("inputs", "sprocket_rates"), "inputs.sprocket_rates", "sprocket_rate"),
        (("inputs", "xyz"), "inputs.xyz", None),
    ],
)
def test_scenario_unknown_keys(path, key, suggestion):
    err = scenario_error(set_path(short_scenario_dict(), path, 1.0))
    assert err.key == key
    assert "unknown key" in err.message
    if suggestion:
        assert f"did you mean '{suggestion}'" in err.message
    else:
        assert "did you mean" not in err.message


def test_scenario_machine_path_relative_to_scenario_file(tmp_path, monkeypatch):
    sub = tmp_path / "cases" / "deep"
    sub.mkdir(parents=True)
    (sub / "machines").mkdir()
    (sub / "machines" / "user.toml").write_text(dump_toml(user_machine_dict()))
    p = sub / "s.toml"
    p.write_text(dump_toml(short_scenario_dict(machine="machines/user.toml")))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    s = load_scenario(p)
    assert s.machine.name == "user"
    assert Path(s.machine.source).resolve() == (sub / "machines" / "user.toml").resolve()
    # a relative scenario path works too
    monkeypatch.chdir(tmp_path)
    s = load_scenario("cases/deep/s.toml")
    assert s.machine.name == "user"


def test_scenario_machine_relative_to_file_wins_over_cwd(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "m.toml").write_text(dump_toml(user_machine_dict()))
    other = dict(user_machine_dict(), name="cwd-one")
    (tmp_path / "m.toml").write_text(dump_toml(other))
    p = tmp_path / "a" / "s.toml"
    p.write_text(dump_toml(short_scenario_dict(machine="m.toml")))
    monkeypatch.chdir(tmp_path)
    assert load_scenario(p).machine.name == "user"


def test_scenario_machine_not_found(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(dump_toml(short_scenario_dict(machine="missing/machine.toml")))
    err = raises_input_error(load_scenario, p)
    assert err.file == str(p)
    assert err.key == "machine"
    assert err.value == "missing/machine.toml"


def test_scenario_bad_machine_file_names_machine_file(tmp_path):
    bad = user_machine_dict()
    bad["leg"][1]["link_length"] = -1.0
    (tmp_path / "m.toml").write_text(dump_toml(bad))
    p = tmp_path / "s.toml"
    p.write_text(dump_toml(short_scenario_dict(machine="m.toml")))
    err = raises_input_error(load_scenario, p)
    assert Path(err.file).name == "m.toml"
    assert err.key == "leg[2].link_length"
    assert err.value == -1.0


def test_scenario_machine_wrong_type():
    err = scenario_error(short_scenario_dict(machine=3))
    assert err.key == "machine"


def test_scenario_top_level_not_a_table():
    with pytest.raises(InputError):
        scenario_from_dict("duration = 1")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "name", ["default", "pitch"], ids=["machine-name-as-scenario", "scenario-name"]
)
def test_shipped_name_of_other_kind(name):
    if name == "default":
        with pytest.raises(InputError):
            load_scenario("default")
    else:
        with pytest.raises(InputError):
            load_machine("pitch")


def test_input_error_one_line_format():
    err = InputError("must be positive", file="f.toml", key="a.b", value=-1.0)
    assert err.one_line() == "f.toml: key 'a.b': must be positive (got -1.0)"
    err = InputError("bad\nthing", file="f.toml")
    assert err.one_line() == "f.toml: bad thing"
    err = InputError("long", key="k", value="x" * 200)
    assert len(err.one_line()) < 120
    assert isinstance(err, ValueError)


@pytest.mark.parametrize("sep", ["\r", "\u2028"], ids=["cr", "u2028"])
def test_input_error_one_line_with_line_separators_in_key(sep):
    data = short_scenario_dict()
    data[f"bad{sep}key"] = 1
    err = scenario_error(data)
    assert len(err.one_line().splitlines()) == 1


def test_machine_huge_finite_values_give_finite_inertia():
    data = default_machine_dict()
    data["platform"]["mass"] = 1e300
    data["platform"]["size"] = [1e200, 1e200, 1e200]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            m = machine_from_dict(data)
        except InputError as err:
            assert err.key is not None and err.key.startswith("platform")
            return
    assert np.all(np.isfinite(m.platform_inertia_b))


# --------------------------------------------------------------------------- file primitives


def test_json_bytes_is_strict_json_of_arrays_and_numpy_scalars():
    from quadcrawler._files import json_bytes

    data = {"a": np.array([1.0, np.nan]), "b": np.float32(0.5), 3: (np.int64(2), math.inf)}
    assert json_bytes(data) == b'{\n  "a": [\n    1.0,\n    null\n  ],\n  "b": 0.5,\n  "3": [\n' \
        b'    2,\n    null\n  ]\n}\n'


def test_app_write_json_writes_the_core_json_bytes(tmp_path):
    from quadcrawler._files import json_bytes
    from quadcrawler.app.output import write_json

    data = {"x": np.arange(3.0), "y": {"z": np.nan}}
    write_json(tmp_path / "m.json", data)
    assert (tmp_path / "m.json").read_bytes() == json_bytes(data)


def test_atomic_write_replaces_whole_and_leaves_nothing_on_failure(tmp_path, monkeypatch):
    import os

    from quadcrawler._files import atomic_write

    target = tmp_path / "t.bin"
    atomic_write(target, b"first")
    atomic_write(target, b"second")
    assert target.read_bytes() == b"second"

    def broken(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk gone"):
        atomic_write(target, b"third")
    assert target.read_bytes() == b"second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.bin"]


def test_check_creatable_refuses_a_file_as_parent(tmp_path):
    from quadcrawler._files import check_creatable

    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="is not a folder"):
        check_creatable(tmp_path / "f" / "out")
    assert check_creatable(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
