"""Joint space <-> servo ticks, shared by the serial servo drivers.

Example::

    m = TickMap(resolution=4096, zero=2048, reverse=False, min_tick=0, max_tick=4095)
    m.to_ticks(math.pi / 2)   # 3072
    m.to_rad(1024)            # -1.5707...
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TickMap:
    """Linear map between a joint angle (rad) and a servo's position ticks.

    `resolution` is ticks per revolution, `zero` the tick at joint zero (the
    calibration), `reverse` flips the direction. Ticks are clamped to
    [min_tick, max_tick] so nothing outside the servo's range reaches the wire.
    """

    resolution: int
    zero: int
    reverse: bool = False
    min_tick: int = 0
    max_tick: int = 4095

    @property
    def rad_per_tick(self) -> float:
        return 2 * math.pi / self.resolution

    def to_ticks(self, rad: float) -> int:
        sign = -1.0 if self.reverse else 1.0
        ticks = round(self.zero + sign * rad / self.rad_per_tick)
        return min(max(ticks, self.min_tick), self.max_tick)

    def to_rad(self, ticks: int) -> float:
        sign = -1.0 if self.reverse else 1.0
        return sign * (ticks - self.zero) * self.rad_per_tick

    def velocity_to_rad(self, ticks_per_s: float) -> float:
        return (-1.0 if self.reverse else 1.0) * ticks_per_s * self.rad_per_tick

    def velocity_to_ticks(self, rad_per_s: float) -> float:
        """Magnitude of a velocity in ticks/s (profile registers are unsigned)."""
        return abs(rad_per_s) / self.rad_per_tick
