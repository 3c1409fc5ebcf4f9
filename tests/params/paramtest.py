"""Paths of the parameter tests' robots (a module of its own: test files
importing names from `conftest` get whichever conftest was imported first)."""

from pathlib import Path

HERE = Path(__file__).resolve().parent
ROBOTS = HERE / "robots"
PARAMS_ROBOT = ROBOTS / "params.toml"
ARM_ROBOT = ROBOTS / "arm.toml"
