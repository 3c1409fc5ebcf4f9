"""Torque off and timeouts in the simulation, through the real daemon: a
disarmed arm sags under gravity; a MoveTo that cannot arrive times out and
leaves the robot armed, idle and ready for the next move."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from bbd_simtest import (
    SO101,
    TICKS_PER_S,
    WEAK_BOOM,
    SimDaemon,
    drive,
    positions,
    robot_variant,
    step,
)

Sim = Callable[..., SimDaemon]

#: upper arm and forearm stretched forward: gravity pulls hard on shoulder_lift
REACH = {"shoulder_lift": 0.5, "elbow_flex": -0.5}


@pytest.mark.parametrize("how", ["disarm command", "safety.disarm"])
def test_disarm_lets_the_arm_sag_under_gravity(sim: Sim, how: str) -> None:
    d = sim(SO101)
    with d.client() as c:
        assert c.execute_wait("arm").ok
        assert drive(c, c.execute("move_to", {"positions": REACH})).ok
        step(c, TICKS_PER_S)
        held = positions(c)
        step(c, TICKS_PER_S)  # armed, the servos hold the pose
        assert abs(positions(c)["shoulder_lift"] - held["shoulder_lift"]) < 0.005
        assert any(abs(j.effort) > 0.05 for j in c.joints().values())  # holding costs torque

        if how == "disarm command":
            assert c.execute_wait("disarm").ok
        else:
            assert c.disarm("test e-stop") == "disarmed"
        assert c.state().safety == "disarmed"
        step(c, 1)  # torque is off from the next physics step on
        assert all(j.effort == 0.0 for j in c.joints().values()), c.joints()
        step(c, TICKS_PER_S // 2 - 1)
        sagged = positions(c)
        # half a second limp: the shoulder falls by a good part of a radian
        assert sagged["shoulder_lift"] - held["shoulder_lift"] > 0.3, (held, sagged)


def test_move_to_times_out_when_the_servo_cannot_lift_the_load(sim: Sim) -> None:
    """The boom's servo gives a quarter of the torque that holding it level
    takes: asking for level can never succeed. The test keeps stepping the
    physics (about ten times real time) while MoveTo's one-second timeout,
    which is wall-clock time, runs out."""
    d = sim(WEAK_BOOM)
    with d.client() as c:
        armed_at = step(c, TICKS_PER_S)  # limp at first: the boom falls
        assert c.execute_wait("arm").ok
        out = drive(c, c.execute("move_to", {"positions": {"pan": 0.5, "lift": 0.0}}),
                    chunk=20, max_ticks=100 * TICKS_PER_S)
        assert not out.ok and out.error is not None, out
        assert out.error.kind == "timeout", out.error
        assert step(c, 1) - armed_at > 1.0  # the physics had its time to get there
        here = positions(c)
        assert abs(here["pan"] - 0.5) < 0.02  # the joint that could move, did
        assert here["lift"] > 0.5  # the boom hangs well below level
        st = c.state()
        assert (st.state, st.safety, st.executing) == ("idle", "armed", [])
        assert st.categories["motion"] == (0, 1)
        # the category is free: the next move is accepted and succeeds
        again = drive(c, c.execute("move_to", {"positions": {"pan": -0.3}}))
        assert again.ok, again.error
        assert abs(positions(c)["pan"] + 0.3) < 0.02


def test_move_to_times_out_when_an_obstacle_blocks_the_arm(sim: Sim, tmp_path: Path) -> None:
    """The SO-101 as shipped (only its move_to timeout cut to one second):
    pointing the straight arm down drives the gripper into the floor."""
    robot = robot_variant(tmp_path, SO101, 'cancel = ["motion"]\ntimeout = 10.0\n\n[commands.home]',
                          'cancel = ["motion"]\ntimeout = 1.0\n\n[commands.home]')
    d = sim(robot)
    with d.client() as c:
        armed_at = step(c, 1)
        assert c.execute_wait("arm").ok
        down = {"shoulder_lift": 1.7, "elbow_flex": 0.0}
        out = drive(c, c.execute("move_to", {"positions": down}),
                    chunk=20, max_ticks=100 * TICKS_PER_S)
        assert not out.ok and out.error is not None, out
        assert out.error.kind == "timeout", out.error
        assert step(c, 1) - armed_at > 1.0  # the physics had its time to get there
        here = positions(c)
        assert 0.3 < here["shoulder_lift"] < 1.3, here  # stopped on the floor, well short
        st = c.state()
        assert (st.state, st.safety, st.executing) == ("idle", "armed", [])
        assert st.categories["motion"] == (0, 1)
        back = drive(c, c.execute("move_to", {"positions": {"shoulder_lift": 0.0}}))
        assert back.ok, back.error
