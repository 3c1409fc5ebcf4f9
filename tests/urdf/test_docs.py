"""docs/howto-urdf.md says what the code does: its Python example runs, its
error example is the message a user gets."""

from __future__ import annotations

import re

import pytest
from bbd_urdftest import ROOT

from bbd.errors import ConfigError
from bbd.urdf import urdf_to_topology

DOC = (ROOT / "docs" / "howto-urdf.md").read_text()


def test_python_example_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    (block,) = re.findall(r"```python\n(.*?)```", DOC, re.S)
    exec(compile(block, "docs/howto-urdf.md", "exec"), {})


def test_error_example_is_the_real_message() -> None:
    shown = next(line for line in DOC.splitlines() if line.startswith("arm.urdf: robot/"))
    text = ('<robot name="r"><link name="a"/><link name="b"/><joint name="shoulder_pan" '
            'type="revolute"><parent link="a"/><child link="b"/><limit lower="-1" '
            'effort="1" velocity="1"/></joint></robot>')
    with pytest.raises(ConfigError) as e:
        urdf_to_topology(text, file="arm.urdf")
    assert str(e.value) == shown
