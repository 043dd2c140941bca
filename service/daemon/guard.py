"""Learning-enable conditions: learning runs only when every one holds, otherwise theta is held.

The freeze reasons are the bits of ``FreezeReason`` (:class:`railcal.codec.status.Freeze`).
"""

from __future__ import annotations

from collections import deque

from railcal.config import GuardSection


class SteadyDetector:
    """Speed and fuel demand steady within bands over the last ``window`` cycles."""

    def __init__(self, g: GuardSection) -> None:
        self.g = g
        self._window = g.steady_window
        self._speed: deque[float] = deque(maxlen=g.steady_window)
        self._fuel: deque[float] = deque(maxlen=g.steady_window)

    def update(self, speed_rpm: float, fuel_kg: float) -> bool:
        self._speed.append(speed_rpm)
        self._fuel.append(fuel_kg)
        if len(self._speed) < self._window:
            return False
        return (max(self._speed) - min(self._speed) <= self.g.speed_band_rpm
                and (max(self._fuel) - min(self._fuel)) * 1e6 <= self.g.fuel_band_mg)

    def reset(self) -> None:
        self._speed.clear()
        self._fuel.clear()


class WarmUp:
    """Counts consecutive good cycles (every learning condition held). Learning starts after more
    than ``activation_cycles`` of them; once it has run, it continues while the cycles stay good
    and, after a bad one, resumes after more than ``resume_cycles``."""

    def __init__(self, g: GuardSection) -> None:
        self.g = g
        self.good = 0
        self.has_learned = False
        self.need = g.activation_cycles
        """good cycles the current stretch needs before learning"""

    def update(self, ok: bool) -> bool:
        """One cycle's verdict; returns whether this cycle learns."""
        if not ok:
            self.restart()
            return False
        self.good += 1
        if self.good > self.need:
            self.has_learned = True
            return True
        return False

    def restart(self) -> None:
        """Count from zero again (a freeze, or a gap in the data)."""
        self.good = 0
        if self.has_learned:
            self.need = self.g.resume_cycles
