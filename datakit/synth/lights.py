"""Traffic lights: a two-phase cycle at every junction (east-west approaches, then north-south ones)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datakit.errors import ConfigError
from datakit.synth.town import Town

__all__ = ["LightTiming", "TrafficLights"]


@dataclass(frozen=True)
class LightTiming:
    """Durations of one axis's phases; the cycle is green, yellow, all-red, then the other axis."""

    green_s: float = 7.0      # s of green per approach axis
    yellow_s: float = 2.0     # s
    all_red_s: float = 1.0    # s, both axes red between phases

    def __post_init__(self) -> None:
        for name in ("green_s", "yellow_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"light {name} must be > 0 s, got {getattr(self, name)!r}")
        if not self.all_red_s >= 0:
            raise ConfigError(f"light all_red_s must be ≥ 0 s, got {self.all_red_s!r}")

    @property
    def period(self) -> float:
        """s of one full cycle (both axes)."""
        return 2 * (self.green_s + self.yellow_s + self.all_red_s)


class TrafficLights:
    """Two-phase lights at every junction: the east-west approaches, then the north-south ones.

    Each junction has its own phase offset. ``fix(node, state)`` pins a junction's lights for
    every approach to one state (scenarios and tests).

    Args:
        town: the town (its junctions get lights).
        timing: phase durations.
        rng: draws the phase offsets.
    """

    def __init__(self, town: Town, timing: LightTiming, rng: np.random.Generator) -> None:
        self.timing = timing
        self.period = timing.period
        self.offset = {n: float(rng.uniform(0, self.period)) for n in town.junctions}
        self.fixed: dict[int, str] = {}
        # the phase boundaries, computed once (state() runs for every vehicle, walker and camera each step)
        self._half, self._green, self._yellow_end = self.period / 2, timing.green_s, timing.green_s + timing.yellow_s

    def fix(self, node: int, state: str | None) -> None:
        """Pin junction ``node`` to ``state`` ("red", "yellow", "green"), or release it with None."""
        if state is None:
            self.fixed.pop(node, None)
        else:
            self.fixed[node] = state

    def _phase(self, node: int, approach: int, t: float) -> float:
        phase = (t + self.offset[node]) % self.period
        if approach % 2 == 1:  # north-south axis runs half a period later
            phase = (phase + self.period / 2) % self.period
        return phase

    def state(self, node: int, approach: int, t: float) -> str:
        """State of the light facing traffic that enters ``node`` travelling in ``approach``."""
        if node in self.fixed:
            return self.fixed[node]
        phase = (t + self.offset[node]) % self.period          # _phase, inlined
        if approach % 2 == 1:
            phase = (phase + self._half) % self.period
        if phase < self._green:
            return "green"
        if phase < self._yellow_end:
            return "yellow"
        return "red"

    def remaining(self, node: int, approach: int, t: float) -> float:
        """s until the light of ``approach`` at ``node`` changes state (inf while pinned by :meth:`fix`)."""
        if node in self.fixed:
            return math.inf
        c = self.timing
        phase = self._phase(node, approach, t)
        for end in (c.green_s, c.green_s + c.yellow_s, self.period):
            if phase < end:
                return end - phase
        return 0.0
