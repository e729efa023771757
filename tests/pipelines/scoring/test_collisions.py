"""Collision deduplication by CARLA CollisionTest's rules: boundaries, forgetting, idempotence."""

from __future__ import annotations

from hypothesis import given, strategies as st

from pipelines.scoring import MAX_AREA_OF_COLLISION_M, MAX_ID_TIME_S, MIN_AREA_OF_COLLISION_M, dedup_collisions
from pipelines.scoring.routelog import Event


def _c(t: float, x: float, actor: int | None = 5, kind: str = "collision", y: float = 0.0) -> Event:
    return Event(t=t, frame=int(t * 10), x=x, y=y, kind=kind, actor_id=actor,
                 actor_type="vehicle" if kind == "collision" and actor else ("static" if kind == "collision" else None))


def _kept(*events: Event) -> list[tuple[float, float]]:
    return [(e.t, e.x) for e in dedup_collisions(events)[0]]


def test_constants_are_carlas() -> None:
    assert (MAX_ID_TIME_S, MIN_AREA_OF_COLLISION_M, MAX_AREA_OF_COLLISION_M) == (5.0, 3.0, 5.0)


def test_same_actor_within_max_id_time_counts_once() -> None:
    # 20 m apart, so only the id rule applies; exactly 5 s later is still "within"
    assert _kept(_c(0.0, 0.0), _c(5.0, 20.0)) == [(0.0, 0.0)]
    assert _kept(_c(0.0, 0.0), _c(5.01, 20.0)) == [(0.0, 0.0), (5.01, 20.0)]
    # another actor right after, far away: counts
    assert _kept(_c(0.0, 0.0), _c(0.1, 20.0, actor=6)) == [(0.0, 0.0), (0.1, 20.0)]


def test_any_actor_near_a_remembered_collision_is_the_same_crash() -> None:
    # 3 m is within MIN_AREA_OF_COLLISION; after MAX_ID_TIME the place still holds it (ego never left)
    assert _kept(_c(0.0, 0.0), _c(1.0, 3.0, actor=6)) == [(0.0, 0.0)]
    assert _kept(_c(0.0, 0.0), _c(9.0, 1.0)) == [(0.0, 0.0)]
    assert _kept(_c(0.0, 0.0), _c(1.0, 3.01, actor=6)) == [(0.0, 0.0), (1.0, 3.01)]


def test_a_location_is_forgotten_once_the_ego_is_seen_farther_than_max_area() -> None:
    lane = lambda t, x: _c(t, x, actor=None, kind="lane_invasion")  # noqa: E731
    # ego logged 5.0 m away (not farther): still remembered; 5.5 m away: forgotten, the next contact counts
    assert _kept(_c(0.0, 0.0), lane(1.0, 5.0), _c(2.0, 1.0, actor=6)) == [(0.0, 0.0), (1.0, 5.0)]
    assert _kept(_c(0.0, 0.0), lane(1.0, 5.5), _c(2.0, 1.0, actor=6)) == [(0.0, 0.0), (1.0, 5.5), (2.0, 1.0)]


def test_static_objects_never_become_the_last_id() -> None:
    assert _kept(_c(0.0, 0.0, actor=0), _c(1.0, 10.0, actor=0)) == [(0.0, 0.0), (1.0, 10.0)]
    assert _kept(_c(0.0, 0.0, actor=None), _c(1.0, 10.0, actor=None)) == [(0.0, 0.0), (1.0, 10.0)]


def test_a_dropped_contact_returns_with_the_dropped_list_and_order_is_by_time() -> None:
    kept, dropped = dedup_collisions([_c(1.0, 0.5), _c(0.0, 0.0), _c(3.0, 40.0, actor=9)])
    assert [(e.t, e.x) for e in kept] == [(0.0, 0.0), (3.0, 40.0)]
    assert [(e.t, e.x) for e in dropped] == [(1.0, 0.5)]


_events = st.lists(st.builds(
    _c, t=st.floats(0, 60, allow_nan=False).map(lambda v: round(v, 1)),
    x=st.floats(-20, 20, allow_nan=False).map(lambda v: round(v, 1)),
    actor=st.sampled_from([None, 0, 1, 2, 3]),
    kind=st.sampled_from(["collision", "collision", "collision", "lane_invasion"])), max_size=25)


@given(_events)
def test_dedup_is_idempotent(events: list[Event]) -> None:
    once, _ = dedup_collisions(events)
    twice, dropped = dedup_collisions(once)
    assert twice == once and dropped == []
    assert all(e.kind == "collision" for e in dedup_collisions(events)[1])
