"""Open-loop position estimate for actuators without feedback (PWM servos).

Behaves like Beam Bots' `OpenLoopPositionEstimator` with linear easing: on a
command the estimate travels from where it is toward the target at the
joint's velocity limit, and sits on the target once the expected arrival time
has passed. With no velocity limit the estimate jumps to the target.

One deliberate difference: BB starts each motion from the previous *target*;
this starts from the present *estimate*, so a command that interrupts a
motion does not make the estimate jump back.

Time is passed in (monotonic seconds), so the arithmetic is testable alone.

Example::

    est = OpenLoopEstimator(position=0.0)
    est.command(1.0, speed=2.0, now=10.0)   # arrives at 10.5
    est.position(10.25)                     # 0.5
    est.velocity(10.25)                     # 2.0
    est.position(11.0)                      # 1.0
"""

from __future__ import annotations

import math


class OpenLoopEstimator:
    """See the module doc."""

    __slots__ = ("speed", "start", "t0", "target")

    def __init__(self, position: float) -> None:
        self.start = position
        self.target = position
        self.t0 = 0.0
        self.speed: float | None = None

    def command(self, target: float, speed: float | None, now: float) -> None:
        """A new target; `speed` (units/s, > 0) or None for an instant move."""
        if target == self.target and speed == self.speed:
            return  # the same command again (a retried write): keep the motion going
        self.start = self.position(now)
        self.target = target
        self.t0 = now
        self.speed = speed if speed is not None and speed > 0 and math.isfinite(speed) else None

    def hold(self, now: float) -> None:
        """Stop the estimate where it is (outputs went off)."""
        p = self.position(now)
        self.start = self.target = p
        self.t0 = now

    def arrival(self) -> float:
        """Monotonic time the motion ends (`t0` for an instant move)."""
        if self.speed is None:
            return self.t0
        return self.t0 + abs(self.target - self.start) / self.speed

    def position(self, now: float) -> float:
        if self.speed is None or now >= self.arrival():
            return self.target
        elapsed = max(0.0, now - self.t0)
        return self.start + math.copysign(self.speed * elapsed, self.target - self.start)

    def velocity(self, now: float) -> float:
        if self.speed is None or now >= self.arrival() or now < self.t0:
            return 0.0
        return math.copysign(self.speed, self.target - self.start)
