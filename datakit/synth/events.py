"""What the ego did that a driving benchmark counts: per-frame flags, the typed event log and its counts.

Three views of one thing:

- :class:`Events`: the flags of one frame (``events`` of the measurement record). ``collision`` is
  true on every frame the ego's box touches an actor, and ``collision_type`` says which kind.
- :class:`WorldEvent`: one entry of ``World.event_log``, each *infraction* once: a collision
  deduplicated as CARLA's scenario_runner ``CollisionTest`` does (:class:`CollisionFilter`), a red
  light run, and the onset of leaving the road, invading the other lane or leaving the route.
  The closed-loop evaluator writes these as ``events.jsonl`` and computes its metrics from them.
- :class:`Infractions`: the counts of the log, by kind.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["ACTOR_TYPES", "EVENT_KINDS", "Events", "WorldEvent", "Infractions", "CollisionFilter",
           "COLLISION_RADIUS_M", "MAX_ID_TIME_S", "MIN_COLLISION_SPEED"]

ACTOR_TYPES = ("vehicle", "pedestrian", "static")
EVENT_KINDS = ("collision", "red_light", "off_road", "lane_invasion", "route_deviation")

# Collision deduplication, the constants of CARLA scenario_runner's CollisionTest criterion
# (srunner/scenariomanager/scenarioatomics/atomic_criteria.py, master / leaderboard-2.0 era):
#   COLLISION_RADIUS = 5  # Two collisions that happen within this distance count as one
#   MAX_ID_TIME = 5       # Two collisions with the same id that happen within this time count as one
#   EPSILON = 0.1         # Collisions at lower this speed won't be counted as the actor's fault
# Without them one crash is dozens of contacts (a box overlaps for many frames, and bumps repeat).
COLLISION_RADIUS_M = 5.0    # m the ego moves from the last collision before a new one can count
MAX_ID_TIME_S = 5.0         # s after a collision before the same actor can count again
MIN_COLLISION_SPEED = 0.1   # m/s: contacts while the ego (nearly) stands are not its fault


@dataclass(frozen=True)
class Events:
    """What happened at this frame (``events`` of the measurement record)."""

    collision: bool = False
    lane_invasion: bool = False
    red_light: bool = False
    off_road: bool = False
    collision_type: str | None = None   # "vehicle" | "pedestrian" | "static" while ``collision``

    def to_dict(self) -> dict[str, bool | str]:
        """The record's ``events`` object; ``collision_type`` only on frames with a collision."""
        out: dict[str, bool | str] = {"collision": self.collision, "lane_invasion": self.lane_invasion,
                                      "red_light": self.red_light, "off_road": self.off_road}
        if self.collision and self.collision_type is not None:
            out["collision_type"] = self.collision_type
        return out


@dataclass(frozen=True)
class WorldEvent:
    """One infraction of the ego, as the event log keeps it (one ``events.jsonl`` line).

    ``actor_id``/``actor_type`` name what a collision was with (static objects have no id, as in
    CARLA, where they are actor 0); both are None for the other kinds.
    """

    t: float                       # s, simulation time of the frame
    frame: int                     # frame index
    x: float                       # m, world: the ego's centre
    y: float                       # m
    kind: str                      # one of EVENT_KINDS
    actor_id: int | None = None    # the other actor (vehicles and pedestrians)
    actor_type: str | None = None  # one of ACTOR_TYPES for a collision, else None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with fixed precision (positions to the mm, time to the µs)."""
        d = asdict(self)
        d["t"], d["x"], d["y"] = round(self.t, 6), round(self.x, 3), round(self.y, 3)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "WorldEvent":
        """Inverse of :meth:`to_dict`."""
        return cls(float(d["t"]), int(d["frame"]), float(d["x"]), float(d["y"]), str(d["kind"]),
                   None if d.get("actor_id") is None else int(d["actor_id"]), d.get("actor_type"))


@dataclass
class Infractions:
    """Counts of the event log by kind (collisions also by actor type)."""

    collisions: int = 0
    red_lights: int = 0
    off_road: int = 0
    lane_invasions: int = 0
    route_deviations: int = 0
    collisions_vehicle: int = 0
    collisions_pedestrian: int = 0
    collisions_static: int = 0

    def add(self, event: WorldEvent) -> None:
        """Count one logged event."""
        if event.kind == "collision":
            self.collisions += 1
            name = f"collisions_{event.actor_type}"
            setattr(self, name, getattr(self, name) + 1)
        elif event.kind == "red_light":
            self.red_lights += 1
        elif event.kind == "off_road":
            self.off_road += 1
        elif event.kind == "lane_invasion":
            self.lane_invasions += 1
        elif event.kind == "route_deviation":
            self.route_deviations += 1

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


class CollisionFilter:
    """Decides which contacts are new collisions, as scenario_runner's ``CollisionTest`` does.

    Call :meth:`update` once per step with the ego's position (it forgets the last collision's
    place once the ego is more than ``COLLISION_RADIUS_M`` from it, and its actor
    ``MAX_ID_TIME_S`` after it), then :meth:`accept` for each contact of the step.
    """

    def __init__(self) -> None:
        self._id: int | None = None
        self._time = 0.0
        self._location: tuple[float, float] | None = None

    def update(self, t: float, x: float, y: float) -> None:
        """Forget what no longer suppresses a collision (CollisionTest.update)."""
        last = self._location
        if last is not None and math.hypot(x - last[0], y - last[1]) > COLLISION_RADIUS_M:
            self._location = None
        if self._id is not None and t - self._time > MAX_ID_TIME_S:
            self._id = None

    def accept(self, t: float, x: float, y: float, speed: float, actor_id: int | None) -> bool:
        """True when a contact with ``actor_id`` (None: a static object) at the ego's (x, y) counts.

        Args:
            t: s, simulation time.
            x: m, the ego's position.
            y: m.
            speed: m/s, the ego's speed.
            actor_id: the other actor; None for static objects (their id never suppresses).
        """
        if actor_id is not None and actor_id == self._id:
            return False
        last = self._location
        if last is not None and math.hypot(x - last[0], y - last[1]) <= COLLISION_RADIUS_M:
            return False
        if speed < MIN_COLLISION_SPEED:
            return False
        self._time, self._location = t, (x, y)
        if actor_id is not None:
            self._id = actor_id
        return True
