"""import(export(x)) == x for everything URDF carries (bbd.urdf.NOT_CARRIED
lists the rest), on the example robots and on generated trees."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from bbd_urdftest import EXAMPLES, topology_diff
from hypothesis import given, settings
from hypothesis import strategies as st

from bbd.config import load_robot
from bbd.errors import ConfigError
from bbd.robot import (
    Geometry,
    GeometryKind,
    Inertial,
    Joint,
    JointType,
    Limits,
    Link,
    Origin,
    Topology,
)
from bbd.urdf import NOT_CARRIED, carried, topology_to_urdf, urdf_to_topology


def roundtrip(t: Topology) -> Topology:
    return urdf_to_topology(topology_to_urdf("r", t))


@pytest.mark.parametrize("name", ["so101", "pantilt", "wx200"])
def test_example_robots_roundtrip(name: str) -> None:
    topology = load_robot(EXAMPLES / f"{name}.toml").topology
    assert topology_diff(carried(topology), roundtrip(topology)) == []


def test_so101_roundtrip_is_exact_for_everything_urdf_carries() -> None:
    """The SO-101 carries nothing URDF lacks except `home` (all 0 there), so
    the round trip gives back the very topology, bit for bit."""
    topology = load_robot(EXAMPLES / "so101.toml").topology
    assert carried(topology) == topology
    assert roundtrip(topology) == topology
    # and what the comparison looks at is really there
    assert len(topology.joints) == 7 and len(topology.links) == 8
    assert topology.links["lower_arm"].collision is not None


def test_the_comparison_sees_a_changed_field() -> None:
    topology = load_robot(EXAMPLES / "so101.toml").topology
    joints = dict(topology.joints)
    j = joints["elbow_flex"]
    assert j.limit.upper is not None
    upper = j.limit.upper
    joints["elbow_flex"] = replace(j, limit=replace(j.limit, upper=upper + 1e-6))
    changed = Topology(links=topology.links, joints=joints)
    assert topology_diff(topology, changed) == [
        f"joints.elbow_flex.limit.upper: {upper!r} != {upper + 1e-6!r}"]


def test_what_urdf_cannot_carry_is_left_out() -> None:
    base = Link("base", collision=Geometry(GeometryKind.SPHERE, (0.1,), rgba=(1, 0, 0, 1)))
    t = Topology(
        links={"base": base, "a": Link("a"), "b": Link("b")},
        joints={
            "free": Joint("free", JointType.REVOLUTE, "base", "a", home=0.3,
                          limit=Limits(velocity=2.0)),
            "spin": Joint("spin", JointType.CONTINUOUS, "a", "b",
                          limit=Limits(lower=-1.0, upper=1.0, effort=1.5)),
        })
    back = roundtrip(t)
    assert back.joints["free"].home == 0.0  # Joint.home
    assert back.joints["free"].type is JointType.CONTINUOUS  # revolute without bounds
    assert back.joints["free"].limit == Limits(velocity=2.0)
    assert back.joints["spin"].limit == Limits(effort=1.5)  # no bounds on continuous
    assert back.links["base"].collision is not None
    assert back.links["base"].collision.rgba is None  # no material on collisions
    assert back == carried(t)
    assert {"Joint.home"} <= set(NOT_CARRIED)


@pytest.mark.parametrize("jtype", [JointType.REVOLUTE, JointType.PRISMATIC])
def test_a_one_sided_limit_cannot_be_exported(jtype: JointType) -> None:
    t = Topology(links={"a": Link("a"), "b": Link("b")},
                 joints={"j": Joint("j", jtype, "a", "b", limit=Limits(lower=-1.0))})
    with pytest.raises(ConfigError) as e:
        topology_to_urdf("r", t, file="r.toml")
    assert e.value.file == "r.toml" and e.value.path == "joints.j.limit"
    assert "needs both lower and upper" in e.value.message


# ---- generated trees ---------------------------------------------------------------------

# names with XML's special characters: the export must escape them
_names = st.text(alphabet="abcxyz_09-&<>\"' é", min_size=1, max_size=8)
_real = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
_positive = st.floats(1e-6, 1e3, allow_nan=False, allow_infinity=False)
_vec3 = st.tuples(_real, _real, _real)
_origin = st.builds(Origin, xyz=_vec3, rpy=st.tuples(*[st.floats(-math.pi, math.pi)] * 3))


@st.composite
def _geometry(draw: st.DrawFn, visual: bool) -> Geometry:
    kind = draw(st.sampled_from(list(GeometryKind)))
    n = {GeometryKind.BOX: 3, GeometryKind.CYLINDER: 2, GeometryKind.SPHERE: 1}.get(kind)
    mesh = None
    size: tuple[float, ...]
    if n is None:
        mesh = draw(st.sampled_from(["arm.stl", "meshes/a b.stl", "package://arm/x.dae"]))
        size = draw(st.one_of(st.just(()), st.tuples(_positive, _positive, _positive)))
    else:
        size = tuple(draw(st.lists(_positive, min_size=n, max_size=n)))
    rgba = draw(st.none() | st.tuples(*[st.floats(0, 1)] * 4)) if visual else None
    return Geometry(kind, size, mesh, draw(_origin), rgba)


@st.composite
def _link(draw: st.DrawFn, name: str) -> Link:
    inertial = draw(st.none() | st.builds(
        Inertial, mass=_positive, origin=_origin,
        inertia=st.tuples(_positive, _positive, _positive, _real, _real, _real)))
    return Link(name, inertial, draw(st.none() | _geometry(True)),
                draw(st.none() | _geometry(False)))


@st.composite
def _limits(draw: st.DrawFn, jtype: JointType) -> Limits:
    rate = st.none() | _positive
    velocity, effort = draw(rate), draw(rate)
    if jtype in (JointType.REVOLUTE, JointType.PRISMATIC):
        lo, hi = sorted(draw(st.tuples(_real, _real)))
        return Limits(lo, hi, velocity, effort)
    if jtype is JointType.FIXED:
        lo, hi = sorted(draw(st.tuples(_real, _real)))
        return draw(st.sampled_from([Limits(), Limits(lo, hi, velocity, effort)]))
    return Limits(velocity=velocity, effort=effort)


@st.composite
def topologies(draw: st.DrawFn) -> Topology:
    names = draw(st.lists(_names, min_size=1, max_size=6, unique=True))
    links = {n: draw(_link(n)) for n in names}
    joints: dict[str, Joint] = {}
    joint_names = draw(st.lists(_names, min_size=len(names) - 1, max_size=len(names) - 1,
                                unique=True))
    for i, child in enumerate(names[1:], start=1):
        parent = names[draw(st.integers(0, i - 1))]
        jtype = draw(st.sampled_from(list(JointType)))
        axis = draw(_vec3.filter(lambda v: math.hypot(*v) > 1e-3))
        norm = math.hypot(*axis)
        joints[joint_names[i - 1]] = Joint(
            joint_names[i - 1], jtype, parent, child, draw(_origin),
            (axis[0] / norm, axis[1] / norm, axis[2] / norm), draw(_limits(jtype)),
            damping=draw(st.sampled_from([0.0, 0.25])), friction=draw(st.sampled_from([0.0, 1e-3])))
    return Topology(links=links, joints=joints)


@settings(max_examples=150, deadline=None)
@given(topologies())
def test_generated_trees_roundtrip(t: Topology) -> None:
    assert topology_diff(carried(t), roundtrip(t)) == []
