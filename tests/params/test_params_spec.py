"""Declaring parameters in the robot file, and the bounds and types of each type."""

from __future__ import annotations

import math
import textwrap
from typing import Any

import pytest
from paramtest import ARM_ROBOT, PARAMS_ROBOT

from bbd.config import load_robot, load_robot_text
from bbd.errors import ConfigError
from bbd.params import ParamSpec, ParamType, option_refs, resolve_options


def robot_with(params: str, extra: str = "") -> Any:
    return load_robot_text('name = "r"\n' + textwrap.dedent(extra) + textwrap.dedent(params),
                           file="r.toml")


def one(table: str) -> ParamSpec:
    spec = robot_with("[parameters.g.p]\n" + textwrap.dedent(table)).parameters["g.p"]
    assert isinstance(spec, ParamSpec)
    return spec


def config_error(params: str, extra: str = "") -> ConfigError:
    with pytest.raises(ConfigError) as e:
        robot_with(params, extra)
    return e.value


def test_the_example_robot_declares_every_type() -> None:
    specs = load_robot(PARAMS_ROBOT).parameters
    assert {n: s.type.value for n, s in specs.items()} == {
        "motion.speed": "float", "motion.gain": "float", "counter.count": "int",
        "flags.verbose": "bool", "labels.name": "str", "mode.kind": "enum"}
    speed = specs["motion.speed"]
    # numbers are SI: "30 deg/s" is stored in rad/s, like every other quantity
    assert speed.default == pytest.approx(math.radians(30))
    assert (speed.minimum, speed.maximum) == (0.0, pytest.approx(math.pi))
    assert speed.unit == "deg/s"
    assert specs["mode.kind"].choices == ("slow", "fast")
    assert speed.path == ["param", "motion", "speed"]


@pytest.mark.parametrize(("table", "good", "bad"), [
    ('type = "float"\ndefault = 1.0\nmin = 0.5\nmax = 2.0',
     [(0.5, 0.5), (2, 2.0), (1.25, 1.25)],
     [(0.49, "below min", {"min": 0.5}), (2.01, "above max", {"max": 2.0}),
      ("1.0", "expected a number", {}), (True, "expected a number", {}),
      (math.nan, "finite", {}), (math.inf, "finite", {}), (None, "expected a number", {})]),
    ('type = "int"\ndefault = 3\nmin = -2\nmax = 10',
     [(-2, -2), (10, 10)],
     [(11, "above max", {"max": 10}), (-3, "below min", {"min": -2}),
      (2.0, "expected an integer", {}), (False, "expected an integer", {}),
      ("3", "expected an integer", {})]),
    ('type = "bool"\ndefault = false',
     [(True, True), (False, False)],
     [(1, "expected a boolean", {}), ("true", "expected a boolean", {})]),
    ('type = "str"\ndefault = "x"',
     [("", ""), ("any text", "any text")],
     [(3, "expected a string", {}), (["a"], "expected a string", {})]),
    ('type = "enum"\ndefault = "a"\nchoices = ["a", "b"]',
     [("b", "b")],
     [("c", "not one of the choices", {"choices": ["a", "b"]}),
      (1, "expected a string", {})]),
])
def test_bounds_and_types(table: str, good: list[tuple[Any, Any]],
                          bad: list[tuple[Any, str, dict[str, Any]]]) -> None:
    spec = one(table)
    for value, stored in good:
        got, reason, _ = spec.check(value)
        assert reason == "" and got == stored and type(got) is type(stored), value
    for value, why, facts in bad:
        got, reason, data = spec.check(value)
        assert got is None and why in reason, (value, reason)
        for k, v in facts.items():
            assert data[k] == v


def test_a_float_with_a_unit_accepts_unit_strings() -> None:
    spec = one('type = "float"\ndefault = "10 deg"\nmax = "90 deg"\nunit = "deg"')
    assert spec.check("45 deg")[0] == pytest.approx(math.pi / 4)
    assert spec.check("0.5 rad")[0] == 0.5
    assert spec.check("91 deg")[1] == "above max"
    got, reason, facts = spec.check("3 mm")
    assert got is None and "length unit" in reason and facts == {"unit": "deg"}


@pytest.mark.parametrize(("table", "path", "words"), [
    ('type = "float"', "parameters.g.p.default", "required"),
    ('type = "complex"\ndefault = 1', "parameters.g.p.type", "float"),
    ('type = "float"\ndefault = 1\nmin = 2', "parameters.g.p.default", "below min"),
    ('type = "float"\ndefault = 1\nmin = 3\nmax = 2', "parameters.g.p", "above max"),
    ('type = "int"\ndefault = 1.5', "parameters.g.p.default", "integer"),
    ('type = "int"\ndefault = 1\nmax = 2.5', "parameters.g.p.max", "integer"),
    ('type = "bool"\ndefault = true\nmax = 1', "parameters.g.p.max", "no max"),
    ('type = "enum"\ndefault = "a"', "parameters.g.p.choices", "needs choices"),
    ('type = "enum"\ndefault = "c"\nchoices = ["a"]', "parameters.g.p.default", "choices"),
    ('type = "str"\ndefault = "a"\nchoices = ["a"]', "parameters.g.p.choices", "only an enum"),
    ('type = "float"\ndefault = 1\nunit = "furlong"', "parameters.g.p.unit", "unknown unit"),
    ('type = "int"\ndefault = 1\nunit = "deg"', "parameters.g.p.unit", "only a float"),
    ('type = "float"\ndefault = "3 deg"', "parameters.g.p.default", "unit"),
    ('type = "float"\ndefault = "3 mm"\nunit = "deg"', "parameters.g.p.default", "length"),
    ('type = "float"\ndefault = 1\ndefualt = 2', "parameters.g.p.defualt", "unknown key"),
])
def test_bad_declarations_name_the_key(table: str, path: str, words: str) -> None:
    e = config_error("[parameters.g.p]\n" + table)
    assert e.path == path and words in e.message, e.message


def test_handler_options_must_reference_declared_parameters() -> None:
    extra = """
    [commands.go]
    handler = "params_handlers:Follow"
    options = { speed = { param = "motion.sped" } }
    """
    e = config_error('[parameters.motion.speed]\ntype = "float"\ndefault = 1.0\n', extra)
    assert e.path == "commands.go.options.speed" and "motion.speed" in e.message


def test_option_references_resolve_anywhere_in_the_options() -> None:
    options = {"speed": {"param": "a.b"}, "nested": [{"param": "c.d"}, 3], "to": "idle"}
    assert option_refs(options) == {"a.b", "c.d"}
    assert resolve_options(options, {"a.b": 1.5, "c.d": "x"}) == \
        {"speed": 1.5, "nested": ["x", 3], "to": "idle"}


def test_bindings_are_checked_against_actuators_and_the_driver() -> None:
    specs = load_robot(ARM_ROBOT).parameters
    p = specs["servo.p_gain"]
    assert p.bind is not None and p.bind.actuators == ("shoulder", "elbow")
    assert p.bind.register == "p_gain" and p.bind.needs_torque_off
    assert specs["servo.elbow_d"].bind is not None
    # bounds default to the register's range
    assert (specs["servo.elbow_d"].minimum, specs["servo.elbow_d"].maximum) == (0, 254)
    tl = specs["servo.torque_limit"].bind
    assert tl is not None and not tl.needs_torque_off  # an SRAM register
    text = ARM_ROBOT.read_text()
    for old, new, path, words in [
        ('register = "p_gain"', 'register = "p_gian"', "parameters.servo.p_gain.bind.register",
         "d_gain"),
        ('actuators = ["*"], register = "p_gain"', 'actuators = ["wrist"], register = "p_gain"',
         "parameters.servo.p_gain.bind.actuators[0]", "unknown actuator"),
        ('max = 64', 'max = 300', "parameters.servo.p_gain.max", "does not fit"),
        ('type = "int"\ndefault = 28', 'type = "float"\ndefault = 28.0',
         "parameters.servo.p_gain.bind", "int"),
    ]:
        assert old in text
        with pytest.raises(ConfigError) as e:
            load_robot_text(text.replace(old, new, 1), file="arm.toml")
        assert e.value.path == path and words in e.value.message, e.value.message


def test_types_enum_is_complete() -> None:
    assert {t.value for t in ParamType} == {"float", "int", "bool", "str", "enum"}
