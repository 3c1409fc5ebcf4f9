"""Torque off and timeouts in the simulation, through the real daemon: a
disarmed arm sags under gravity; a MoveTo that cannot arrive times out and
leaves the robot armed, idle and ready for the next move."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from bbd_simtest import SO101, TICKS_PER_S, WEAK_BOOM, SimDaemon, drive, positions, step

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
    takes: asking for level can never succeed. Fast mode, so the physics keeps
    running (ten times real time) while MoveTo's one-second timeout runs out."""
    d = sim(WEAK_BOOM, lockstep=False, speed=10.0)
    with d.client() as c:
        assert c.execute_wait("arm").ok
        out = c.execute_wait("move_to", {"positions": {"pan": 0.5, "lift": 0.0}}, timeout=30)
        assert not out.ok and out.error is not None, out
        assert out.error.kind == "timeout", out.error
        here = positions(c)
        assert abs(here["pan"] - 0.5) < 0.02  # the joint that could move, did
        assert here["lift"] > 0.5  # the boom hangs well below level
        st = c.state()
        assert (st.state, st.safety, st.executing) == ("idle", "armed", [])
        assert st.categories["motion"] == (0, 1)
        # the category is free: the next move is accepted and succeeds
        again = c.execute_wait("move_to", {"positions": {"pan": -0.3}}, timeout=30)
        assert again.ok, again.error
        assert abs(positions(c)["pan"] + 0.3) < 0.02
