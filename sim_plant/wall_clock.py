"""How far a plant loop paced to the wall clock runs behind it: the worst lateness and each occurrence, logged once.

The plant servers that pace simulated time to the wall clock (vehicle mode, PX4's and ArduPilot's
simulators) report it in their stats: a host that stalls the processes shows here, in wall seconds.
"""

from __future__ import annotations

import logging

LATE_WARN_S = 0.5  # a loop this far behind the wall clock is reported once per occurrence

log = logging.getLogger("sim_plant")


class Lateness:
    """Feed it how far behind the wall clock the loop is, once per step (negative: ahead, it will wait)."""

    def __init__(self) -> None:
        self.max_behind_s = 0.0
        self.events = 0
        self._late = False

    def update(self, behind_s: float, t_s: float) -> None:
        self.max_behind_s = max(self.max_behind_s, behind_s)
        if behind_s <= 0:
            self._late = False
        elif behind_s > LATE_WARN_S and not self._late:
            self._late = True
            self.events += 1
            log.warning("plant loop %.2f s behind the wall clock at t = %.2f s (the host cannot keep up)",
                        behind_s, t_s)  # fmt: skip
