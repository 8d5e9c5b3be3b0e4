"""A real mocap's flaws on a perfect truth stream: seeded noise, latency, rate (pure, deterministic).

One :class:`MocapChannel` per vehicle: ``push`` a lab sample with its arrival time, ``pop_due`` the
samples whose send time has come. Off (the default) it is a pass-through. The noise stream of
instance N is seeded with ``seed`` and N, so two vehicles get independent but repeatable noise.
"""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass, replace

from ground.mocap_config import Imperfections
from ycable.mocap.lab_frame import LabSample

SEED_STRIDE = 1_000_003  # seeds of instances: seed * stride + instance (distinct for any instance < stride)


@dataclass(frozen=True)
class Timed:
    """A sample and the host time [s] its truth arrived (what ``time_usec`` carries)."""

    sample: LabSample
    arrived_s: float
    tag: object = None  # whatever the caller carries along (the relay: the raw truth and the exact sample)


class MocapChannel:
    """The imperfections of one vehicle's mocap stream."""

    def __init__(self, imp: Imperfections, instance: int) -> None:
        self.imp = imp
        self.rng = random.Random(imp.seed * SEED_STRIDE + instance)
        self.queue: deque[Timed] = deque()
        self.last_accepted_s = -float("inf")

    def push(self, sample: LabSample, now_s: float, tag: object = None) -> bool:
        """Take one sample; False when the rate limit drops it."""
        if self.imp.rate_hz > 0.0:
            # accept at most one sample per period; a tenth of the truth's jitter may pass early
            if now_s - self.last_accepted_s < 0.9 / self.imp.rate_hz:
                return False
        self.last_accepted_s = now_s
        if self.imp.position_sigma_m > 0.0:
            s = self.imp.position_sigma_m
            pos = tuple(p + self.rng.gauss(0.0, s) for p in sample.pos_ned_m)
            sample = replace(sample, pos_ned_m=pos)  # type: ignore[arg-type]
        self.queue.append(Timed(sample, now_s, tag))
        return True

    def pop_due(self, now_s: float) -> list[Timed]:
        """The samples whose latency has passed, oldest first."""
        out = []
        while self.queue and now_s - self.queue[0].arrived_s >= self.imp.latency_s:
            out.append(self.queue.popleft())
        return out

    def next_due_s(self) -> float | None:
        """When the oldest queued sample is due (None: nothing queued)."""
        return self.queue[0].arrived_s + self.imp.latency_s if self.queue else None
