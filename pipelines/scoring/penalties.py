"""The infraction penalty table: the multiplicative factor each infraction costs a route's driving score.

The CARLA leaderboard 2.x scores a route as ``driving score = route completion × infraction penalty``,
the penalty starting at 1.0 and multiplied once per infraction event by a fixed factor
(``PENALTY_VALUE_DICT``) or by a factor computed from a percentage the event carries
(``PENALTY_PERC_DICT``). Source: carla-simulator/leaderboard, branch leaderboard-2.x,
``leaderboard/utils/statistics_manager.py`` (``compute_route_statistics``). The numbers there agree
with the evaluation issue's (pedestrian 0.50, vehicle 0.60, static 0.65, red light 0.70, stop 0.80,
scenario timeout 0.70); the file also has yield-to-emergency-vehicle 0.70, outside-route-lanes
``[0, 'increases']`` (factor 1 − %/100) and minimum speed ``[0.7, 'unused']`` (no factor), kept here.
Route deviation, vehicle blocked and route timeout end a route without a factor.

The table is data with a version string, printed with every result, so a number can be traced to the
factors that made it (``docs/evaluation.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

__all__ = ["PenaltyTable", "LEADERBOARD_2X", "PERCENT_RULES"]

PERCENT_RULES = ("increases", "decreases", "unused")   # the leaderboard's PENALTY_PERC_DICT kinds


@dataclass(frozen=True)
class PenaltyTable:
    """Multiplicative factors per infraction key (``collision_vehicle``, ``red_light``, … see ``docs/evaluation.md``).

    Attributes:
        version: printed with every result, e.g. ``"leaderboard-2.x@carla-simulator/leaderboard:…"``.
        factors: infraction key → factor applied once per event (keys absent here cost nothing).
        percent: infraction key → ``(base, rule)`` for events carrying a percentage ``value``:
            ``increases``: factor ``1 − (1 − base)·value/100``; ``decreases``: ``1 − (1 − base)·(1 − value/100)``;
            ``unused``: 1.
    """

    version: str
    factors: Mapping[str, float]
    percent: Mapping[str, tuple[float, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key, f in self.factors.items():
            if not 0.0 <= f <= 1.0:
                raise ValueError(f"penalty table {self.version}: factor of {key} must be in [0, 1], got {f}")
        for key, (base, rule) in self.percent.items():
            if rule not in PERCENT_RULES or not 0.0 <= base <= 1.0:
                raise ValueError(f"penalty table {self.version}: percent rule of {key} must be (base in [0, 1], "
                                 f"one of {', '.join(PERCENT_RULES)}), got ({base}, {rule!r})")

    def factor(self, key: str, value: float | None = None) -> float:
        """The factor one event of infraction ``key`` costs.

        Args:
            key: the infraction key (``collision_pedestrian``, ``red_light``, ``outside_route_lanes``, …).
            value: the event's percentage, for keys with a percent rule (0..100).

        Returns:
            A factor in [0, 1]; 1.0 for keys without a penalty.
        """
        if key in self.factors:
            return float(self.factors[key])
        if key in self.percent:
            base, rule = self.percent[key]
            pct = min(max(float(value or 0.0), 0.0), 100.0) / 100.0
            if rule == "increases":
                return 1.0 - (1.0 - base) * pct
            if rule == "decreases":
                return 1.0 - (1.0 - base) * (1.0 - pct)
        return 1.0

    def to_dict(self) -> dict[str, Any]:
        """The JSON form printed with results: version, factors, percent rules (sorted keys)."""
        return {"version": self.version, "factors": dict(sorted(self.factors.items())),
                "percent": {k: list(v) for k, v in sorted(self.percent.items())}}


# carla-simulator/leaderboard (leaderboard-2.x) leaderboard/utils/statistics_manager.py:
# PENALTY_VALUE_DICT and PENALTY_PERC_DICT, keyed by our infraction keys (docs/evaluation.md § Penalties).
LEADERBOARD_2X = PenaltyTable(
    version="leaderboard-2.x@carla-simulator/leaderboard:leaderboard/utils/statistics_manager.py",
    factors={
        "collision_pedestrian": 0.50,      # TrafficEventType.COLLISION_PEDESTRIAN
        "collision_vehicle": 0.60,         # COLLISION_VEHICLE
        "collision_static": 0.65,          # COLLISION_STATIC
        "red_light": 0.70,                 # TRAFFIC_LIGHT_INFRACTION
        "stop_sign": 0.80,                 # STOP_INFRACTION
        "scenario_timeout": 0.70,          # SCENARIO_TIMEOUT
        "yield_emergency_vehicle": 0.70,   # YIELD_TO_EMERGENCY_VEHICLE
    },
    percent={
        "outside_route_lanes": (0.0, "increases"),   # OUTSIDE_ROUTE_LANES_INFRACTION: [0, 'increases']
        "min_speed": (0.7, "unused"),                # MIN_SPEED_INFRACTION: [0.7, 'unused']
    },
)
