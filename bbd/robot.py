"""The robot's topology: links, joints, limits, in SI units.

This is the resolved model (numbers, not unit strings) that the runtime, the
simulation and the drivers read. `bbd.config` builds it from a robot file.

Example::

    robot.topology.joints["shoulder_pan"].limit.upper   # 1.9198... (rad)
    [j.name for j in robot.topology.movable_joints()]   # in tree order
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum


class JointType(str, Enum):
    REVOLUTE = "revolute"
    CONTINUOUS = "continuous"
    PRISMATIC = "prismatic"
    FIXED = "fixed"


@dataclass(frozen=True)
class Origin:
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Inertial:
    mass: float
    origin: Origin = Origin()
    #: ixx, iyy, izz, ixy, ixz, iyz (kg·m²)
    inertia: tuple[float, float, float, float, float, float] = (1e-4, 1e-4, 1e-4, 0.0, 0.0, 0.0)


class GeometryKind(str, Enum):
    BOX = "box"
    CYLINDER = "cylinder"
    SPHERE = "sphere"
    MESH = "mesh"


@dataclass(frozen=True)
class Geometry:
    """A simple shape: box size (x, y, z), cylinder (radius, length), sphere
    (radius,), or a mesh file with a scale."""

    kind: GeometryKind
    size: tuple[float, ...] = ()
    mesh: str | None = None
    origin: Origin = Origin()
    rgba: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class Link:
    name: str
    inertial: Inertial | None = None
    visual: Geometry | None = None
    collision: Geometry | None = None


@dataclass(frozen=True)
class Limits:
    """Joint limits. lower/upper in rad (m for prismatic); velocity in rad/s
    (m/s); effort in N·m (N). None = not limited."""

    lower: float | None = None
    upper: float | None = None
    velocity: float | None = None
    effort: float | None = None


@dataclass(frozen=True)
class Joint:
    name: str
    type: JointType
    parent: str
    child: str
    origin: Origin = Origin()
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    limit: Limits = Limits()
    damping: float = 0.0
    friction: float = 0.0

    @property
    def movable(self) -> bool:
        return self.type is not JointType.FIXED


@dataclass(frozen=True)
class Topology:
    links: dict[str, Link] = field(default_factory=dict)
    joints: dict[str, Joint] = field(default_factory=dict)

    @property
    def root(self) -> str:
        """The one link that is nobody's child."""
        children = {j.child for j in self.joints.values()}
        roots = [name for name in self.links if name not in children]
        return roots[0] if roots else next(iter(self.links), "")

    def child_joints(self, link: str) -> list[Joint]:
        return [j for j in self.joints.values() if j.parent == link]

    def tree_order(self) -> list[Joint]:
        """Joints depth-first from the root, the order a kinematic chain is built."""
        out: list[Joint] = []
        stack = [self.root]
        while stack:
            link = stack.pop()
            kids = self.child_joints(link)
            out.extend(kids)
            stack.extend(j.child for j in reversed(kids))
        return out

    def movable_joints(self) -> list[Joint]:
        return [j for j in self.tree_order() if j.movable]
