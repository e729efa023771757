"""Collision deduplication: one physical crash counts once, as CARLA's ``CollisionTest`` counts it.

A collision sensor fires on every tick two bodies touch, so a producer's raw log holds bursts of
contacts for one crash. scenario_runner (leaderboard-2.x branch,
``srunner/scenariomanager/scenarioatomics/atomic_criteria.py``, ``class CollisionTest``) registers a
contact only when

- its actor id differs from the last registered one, or more than ``MAX_ID_TIME`` = 5 s of game time
  passed since the last registered collision (the id is then forgotten; static objects, id 0, never
  become the last id), and
- the ego is farther than ``MIN_AREA_OF_COLLISION`` = 3 m from every remembered collision location; a
  location is forgotten once the ego is seen farther than ``MAX_AREA_OF_COLLISION`` = 5 m from it.

:func:`dedup_collisions` applies the same rules to a log, as a pure function. A log is not a
trajectory: where CARLA forgets a location on any tick the ego is more than 5 m away, here only the
ego positions the log holds are seen (every kept event's ``x, y``), so an ego that left and came back
between two logged events without any event in between is treated as never having left. The function
is idempotent: a dropped contact changes no state, so a log already deduplicated by its producer
(the synthetic town does it before writing) comes out unchanged.
"""

from __future__ import annotations

import math
from typing import Iterable

from pipelines.scoring.routelog import Event

__all__ = ["MAX_ID_TIME_S", "MIN_AREA_OF_COLLISION_M", "MAX_AREA_OF_COLLISION_M", "time_order",
           "dedup_collisions"]

MAX_ID_TIME_S = 5.0              # CollisionTest.MAX_ID_TIME: how long the last collision id is remembered
MIN_AREA_OF_COLLISION_M = 3.0    # CollisionTest.MIN_AREA_OF_COLLISION: closer than this to a remembered one: ignored
MAX_AREA_OF_COLLISION_M = 5.0    # CollisionTest.MAX_AREA_OF_COLLISION: farther than this: the location is forgotten


def time_order(events: Iterable[Event]) -> list[Event]:
    """Events sorted by (t, frame), ties kept in file order (a stable sort)."""
    return sorted(events, key=lambda e: (e.t, e.frame))


def dedup_collisions(events: Iterable[Event]) -> tuple[list[Event], list[Event]]:
    """Drop repeated contacts of one crash, by CARLA ``CollisionTest``'s rules (module docstring).

    Args:
        events: a route's events, any order; non-collision events pass through (their positions
            still tell where the ego was).

    Returns:
        ``(kept, dropped)``: the events in time order without the dropped collisions, and the dropped ones.
    """
    kept: list[Event] = []
    dropped: list[Event] = []
    remembered: list[tuple[float, float]] = []     # locations of registered collisions, m
    last_id: int | None = None
    last_time = -math.inf                          # s, game time of the last registered collision

    def forget_far(x: float, y: float) -> None:
        remembered[:] = [p for p in remembered if math.hypot(x - p[0], y - p[1]) <= MAX_AREA_OF_COLLISION_M]

    for e in time_order(events):
        if e.kind != "collision":
            forget_far(e.x, e.y)
            kept.append(e)
            continue
        if last_id is not None and e.t - last_time > MAX_ID_TIME_S:
            last_id = None
        same_actor = e.actor_id is not None and e.actor_id == last_id
        near = any(math.hypot(e.x - p[0], e.y - p[1]) <= MIN_AREA_OF_COLLISION_M for p in remembered)
        if same_actor or near:
            dropped.append(e)
            continue
        forget_far(e.x, e.y)
        remembered.append((e.x, e.y))
        last_time = e.t
        if e.actor_id not in (None, 0):            # static objects (id 0) never become the last id
            last_id = e.actor_id
        kept.append(e)
    return kept, dropped
