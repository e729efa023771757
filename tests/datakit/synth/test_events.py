"""The event log: CollisionTest-style deduplication (golden values), typed collisions, per-frame flags."""

from __future__ import annotations

import json
import math

import jsonschema
import numpy as np
import pytest

from datakit.ingest.schemacheck import check_measurement
from datakit.schema import load_json_schema
from datakit.synth import NPC, CollisionFilter, Control, Events, Infractions, WorldEvent
from datakit.synth.events import COLLISION_RADIUS_M, MAX_ID_TIME_S, MIN_COLLISION_SPEED
from datakit.synth.walkers import PEDESTRIAN_ID_BASE

from .conftest import make_world, straight_route


def _count(contacts: list[tuple[float, float, int | None]], speed: float = 5.0, dt: float = 0.1) -> int:
    """Registered collisions of contacts (t s, ego x m, actor id), ticking the filter every ``dt`` like a world."""
    f, n, i = CollisionFilter(), 0, 0
    t_end = contacts[-1][0] + dt
    for step in range(int(round(t_end / dt)) + 1):
        t = step * dt
        while i < len(contacts) and contacts[i][0] <= t + 1e-9:
            x = contacts[i][1]
            f.update(t, x, 0.0)
            n += f.accept(t, x, 0.0, speed, contacts[i][2])
            i += 1
    return n


def test_constants_are_scenario_runners() -> None:
    assert (COLLISION_RADIUS_M, MAX_ID_TIME_S, MIN_COLLISION_SPEED) == (5.0, 5.0, 0.1)


@pytest.mark.parametrize(("contacts", "expected"), [
    ([(0.0, 0.0, 7), (1.0, 8.0, 7)], 1),      # same actor 1 s later (even 8 m on): one collision
    ([(0.0, 0.0, 7), (6.0, 8.0, 7)], 2),      # same actor 6 s later, 8 m on: two
    ([(0.0, 0.0, 7), (6.0, 3.0, 7)], 1),      # 6 s later but within 5 m of the first: still one
    ([(0.0, 0.0, 7), (0.5, 3.0, 9)], 1),      # another actor within 5 m: one (a pile-up is one crash)
    ([(0.0, 0.0, 7), (0.5, 6.0, 9)], 2),      # another actor 6 m on: two
    ([(0.0, 0.0, None), (1.0, 3.0, None)], 1),  # static objects: only the 5 m area suppresses
    ([(0.0, 0.0, None), (1.0, 6.0, None)], 2),  # ... so the next pole 6 m on counts
    ([(t * 0.1, t * 0.5, 7) for t in range(40)], 1),  # 4 s of contact with one actor: one collision
])
def test_collision_dedup_golden_values(contacts, expected) -> None:
    assert _count(contacts) == expected


def test_contacts_at_a_standstill_are_not_the_egos_fault() -> None:
    assert _count([(0.0, 0.0, 7)], speed=0.05) == 0
    assert _count([(0.0, 0.0, 7)], speed=0.1) == 1


def test_world_event_round_trip_and_counts() -> None:
    e = WorldEvent(1.23456789, 12, 3.14159, -2.5, "collision", 42, "pedestrian")
    d = e.to_dict()
    assert d == {"t": 1.234568, "frame": 12, "x": 3.142, "y": -2.5, "kind": "collision", "actor_id": 42,
                 "actor_type": "pedestrian"}
    assert WorldEvent.from_dict(json.loads(json.dumps(d))) == WorldEvent(1.234568, 12, 3.142, -2.5, "collision", 42,
                                                                         "pedestrian")
    inf = Infractions()
    for ev in (e, WorldEvent(0, 0, 0, 0, "collision", None, "static"), WorldEvent(0, 0, 0, 0, "off_road")):
        inf.add(ev)
    assert (inf.collisions, inf.collisions_pedestrian, inf.collisions_static, inf.off_road) == (2, 1, 1, 1)


def test_per_frame_flags_type_a_collision_only_while_it_lasts() -> None:
    assert "collision_type" not in Events().to_dict()
    assert "collision_type" not in Events(collision_type="vehicle").to_dict()
    assert Events(collision=True, collision_type="static").to_dict()["collision_type"] == "static"


def _validates(world) -> None:
    record = world.observation.to_measurement()
    assert check_measurement(record) == []
    jsonschema.validate(record, load_json_schema("measurement"))


def test_ramming_a_stopped_car_is_one_vehicle_collision(town) -> None:
    world = make_world(town, straight_route(town), npcs=[NPC(s=20.0, cruise=0.0, speed=0.0, varies_pace=False)])
    flagged = 0
    for _ in range(80):
        obs = world.step(Control(throttle=1.0))
        if obs.events.collision:
            flagged += 1
            assert obs.events.collision_type == "vehicle"
            _validates(world)
    collisions = [e for e in world.event_log if e.kind == "collision"]
    assert flagged > 3 and len(collisions) == 1      # many frames of contact, one collision
    (hit,) = collisions
    assert hit.actor_type == "vehicle" and hit.actor_id == world.npcs[0].id
    assert world.infractions.collisions == world.infractions.collisions_vehicle == 1


def test_hitting_a_pedestrian_is_typed(town) -> None:
    from datakit.synth import WalkerConfig
    route = straight_route(town)
    world = make_world(town, route, walkers=WalkerConfig(count=1, jaywalk_rate=0.0, crossing_chance=0.0))
    peds = world.walkers
    x, y = route.point_at(25.0)
    peds.mode[0], peds.cx[0], peds.cy[0], peds.c[0] = 2, x, y, 0.0     # standing on the lane, mid-crossing
    peds.nx[0], peds.ny[0], peds.width[0], peds.speed[0] = 0.0, 0.0, 100.0, 0.0   # not moving
    peds.cfg.cross_speed = 1e-9
    for _ in range(60):
        world.step(Control(throttle=0.8))
    (hit,) = [e for e in world.event_log if e.kind == "collision"]
    assert (hit.actor_type, hit.actor_id) == ("pedestrian", PEDESTRIAN_ID_BASE)


def test_driving_into_a_pole_is_a_static_collision(town) -> None:
    route = straight_route(town)
    world = make_world(town, route)
    # steer at the light pole or sign post nearest the first junction
    boxes = town.static_boxes
    centres = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2])
    small = (boxes[:, 2] - boxes[:, 0]) < 0.5
    node_xy = town.nodes[route.crossings[0].node]
    pole = centres[small][np.argmin(np.hypot(*(centres[small] - node_xy).T))]
    for _ in range(200):
        e = world.ego
        want = math.atan2(pole[1] - e.y, pole[0] - e.x)
        err = math.remainder(want - e.yaw, math.tau)
        world.step(Control(steer=max(-1.0, min(1.0, -3.0 * err)), throttle=0.5))
        if any(ev.kind == "collision" for ev in world.event_log):
            break
    kinds = [(ev.kind, ev.actor_type, ev.actor_id) for ev in world.event_log if ev.kind == "collision"]
    assert kinds == [("collision", "static", None)]
    assert any(ev.kind == "off_road" for ev in world.event_log)   # a pole stands off the road
