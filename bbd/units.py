"""Unit strings -> SI numbers: the one table the robot file, command
arguments and bbctl share.

Dependency-free on purpose (standard library only): bbctl imports it to parse
``velocity=30deg/s`` without pulling in the daemon.

Example::

    parse_number("30deg/s")                      # 0.5235... (rad/s)
    parse_number("45 mm")                        # 0.045
    split_quantity("90 deg")                     # (90.0, "deg")
    UNITS["deg"]                                 # (Dimension.ANGLE, 0.01745...)
"""

from __future__ import annotations

import math
import re
from enum import StrEnum


class Dimension(StrEnum):
    """What a numeric field measures; decides which unit strings it accepts."""

    ANGLE = "angle"
    LENGTH = "length"
    ANGULAR_VELOCITY = "angular velocity"
    VELOCITY = "velocity"
    MASS = "mass"
    TORQUE = "torque"
    FORCE = "force"
    TIME = "time"


_DEG = math.pi / 180.0
#: unit -> (dimension, factor to SI). Keys are matched after removing spaces.
UNITS: dict[str, tuple[Dimension, float]] = {
    "rad": (Dimension.ANGLE, 1.0),
    "deg": (Dimension.ANGLE, _DEG),
    "°": (Dimension.ANGLE, _DEG),
    "m": (Dimension.LENGTH, 1.0),
    "cm": (Dimension.LENGTH, 0.01),
    "mm": (Dimension.LENGTH, 0.001),
    "rad/s": (Dimension.ANGULAR_VELOCITY, 1.0),
    "deg/s": (Dimension.ANGULAR_VELOCITY, _DEG),
    "°/s": (Dimension.ANGULAR_VELOCITY, _DEG),
    "rpm": (Dimension.ANGULAR_VELOCITY, 2.0 * math.pi / 60.0),
    "m/s": (Dimension.VELOCITY, 1.0),
    "cm/s": (Dimension.VELOCITY, 0.01),
    "mm/s": (Dimension.VELOCITY, 0.001),
    "kg": (Dimension.MASS, 1.0),
    "g": (Dimension.MASS, 0.001),
    "N*m": (Dimension.TORQUE, 1.0),
    "N·m": (Dimension.TORQUE, 1.0),
    "Nm": (Dimension.TORQUE, 1.0),
    "N": (Dimension.FORCE, 1.0),
    "s": (Dimension.TIME, 1.0),
    "ms": (Dimension.TIME, 0.001),
    "min": (Dimension.TIME, 60.0),
}

#: a number, then an optional unit
QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


def split_quantity(text: str) -> tuple[float, str]:
    """``"90 deg"`` -> ``(90.0, "deg")`` (spaces inside the unit removed);
    ValueError when `text` does not start with a number.

    Example::

        split_quantity("-1.5e2 N m")   # (-150.0, "Nm")
    """
    m = QUANTITY.match(text)
    if m is None:
        raise ValueError(f"{text!r} is not a number")
    return float(m.group(1)), m.group(2).replace(" ", "")


def parse_number(text: str) -> float:
    """A number with an optional unit of any dimension, in SI; ValueError (its
    message fit for a user) when it is neither.

    Example::

        parse_number("30deg")   # 0.5235...
        parse_number("2")       # 2.0
    """
    number, unit = split_quantity(text)
    if unit:
        known = UNITS.get(unit)
        if known is None:
            raise ValueError(f"{text!r}: unknown unit {unit!r}; known units: "
                             + ", ".join(UNITS))
        number *= known[1]
    if not math.isfinite(number):
        raise ValueError(f"{text!r} is not a finite number")
    return number
