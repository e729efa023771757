"""Traffic: lane pieces, the pool spawning out of view, lights and right of way at junctions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datakit.errors import ConfigError
from datakit.synth import Autopilot, Route, TrafficConfig, WalkerConfig, World, WorldConfig, lane_graph, trail
from datakit.synth.actors import OBJECT_RANGE
from datakit.synth.pool import vehicle_capacity
from datakit.synth.traffic import EGO_ID

from .conftest import make_world, turn_route


@pytest.fixture(scope="module")
def long_route(town) -> Route:
    nodes, _ = trail(town, np.random.default_rng(4), 450)
    return Route(town, nodes)


def _busy(town, route, seed: int = 1, vehicles: int = 14) -> World:
    cfg = WorldConfig(traffic=TrafficConfig(vehicles=vehicles), walkers=WalkerConfig(count=10, area="route"))
    return World(town, route, cfg, np.random.default_rng(seed), start_s=2.0)


def test_route_is_its_lane_pieces(town, long_route) -> None:
    graph = lane_graph(town)
    for pid, s0 in zip(long_route.piece_ids, long_route.piece_s):
        piece = graph.pieces[pid]
        assert long_route.offsets(pid) == [s0]
        assert np.allclose(long_route.point_at(s0 + piece.length / 2), piece.pose(piece.length / 2)[:2], atol=1e-6)
    # conflicts are symmetric, never reflexive, and crossing straights conflict
    for a, others in graph.conflicts.items():
        assert a not in others and all(a in graph.conflicts[b] for b in others)


def test_vehicles_appear_and_vanish_out_of_view(town, long_route) -> None:
    world = _busy(town, long_route)
    assert world.cfg.traffic.spawn_min_m > OBJECT_RANGE          # beyond what the renderer draws
    known = {v.id: (v.x, v.y) for v in world.npcs}
    spawned = removed = 0
    pilot = Autopilot()
    for _ in range(500):
        ego_before = (world.ego.x, world.ego.y)
        world.step(pilot(world))
        now = {v.id: (v.x, v.y) for v in world.npcs}
        for vid in now.keys() - known.keys():
            spawned += 1
            assert math.dist(now[vid], (world.ego.x, world.ego.y)) > OBJECT_RANGE + 5.0
        for vid in known.keys() - now.keys():
            removed += 1
            assert math.dist(known[vid], ego_before) > OBJECT_RANGE
        known = now
    assert spawned >= 3 and removed >= 3
    assert world.infractions.collisions == 0


def test_an_empty_lane_ahead_gets_a_new_vehicle_out_of_view(town, long_route) -> None:
    world = _busy(town, long_route)
    tr = world.traffic
    for _ in range(30):
        world.step(Autopilot()(world))
    tr.vehicles = [v for v in tr.vehicles if tr.route_s(v, world.route_s) is None]   # nobody ahead in the lane
    first_new = tr._next_id
    for _ in range(20):
        world.step(Autopilot()(world))
    ahead = [v for v in tr.vehicles if (s := tr.route_s(v, world.route_s)) is not None and s > world.route_s]
    assert ahead and all(v.id >= first_new for v in ahead)
    assert all(math.dist((v.x, v.y), (world.ego.x, world.ego.y)) > OBJECT_RANGE for v in ahead)
    lo, hi = world.cfg.traffic.cruise_range
    assert all(v.cruise <= (lo + hi) / 2 for v in ahead)         # slower: the ego will catch up with it
    assert len(tr.vehicles) <= world.cfg.traffic.vehicles


def test_vehicles_enter_junctions_only_on_green_or_a_yellow_they_cannot_stop_for(town, long_route) -> None:
    world = _busy(town, long_route, seed=2, vehicles=20)
    tr, pieces = world.traffic, world.traffic.pieces
    timing = world.lights.timing
    red_s = timing.period - timing.green_s - timing.yellow_s
    where = {v.id: v.plan[0] for v in tr.vehicles}
    entries = 0
    for _ in range(900):
        t = world.time
        world.step(Autopilot()(world))
        for v in tr.vehicles:
            before, now = where.get(v.id), v.plan[0]
            if before is not None and before != now and pieces[now].is_connector and pieces[now].junction:
                entries += 1
                state = world.lights.state(pieces[now].node, pieces[now].direction, t)
                if state == "red":  # only just red: it was past stopping on yellow
                    assert red_s - world.lights.remaining(pieces[now].node, pieces[now].direction, t) < 1.0
            where[v.id] = now
    assert entries >= 10


def test_nobody_enters_a_junction_the_ego_occupies(town) -> None:
    route = turn_route(town, "straight")
    c = route.crossings[0]
    world = make_world(town, route, traffic=TrafficConfig(vehicles=0))
    world.lights.fix(c.node, "green")                    # every approach green: only the right of way decides
    graph, tr = lane_graph(town), world.traffic
    ego_in, node, ego_out = graph.pieces[c.piece].nodes
    arm = next(m for m in town.neighbors[node].values() if m not in (ego_in, ego_out))
    exit_ = next(m for m in town.neighbors[node].values() if m not in (arm,) and m != ego_in)
    seg = graph.segments[(arm, node)]
    # a car on the side road arriving when the ego does: its manoeuvre crosses or joins the ego's
    npc = tr.add([seg, graph.connectors[(arm, node, exit_)]], graph.pieces[seg].length - 25.0, 6.0, 6.0,
                 varies_pace=False)
    assert c.piece in graph.conflicts[graph.connectors[(arm, node, exit_)]]
    world.ego = world.ego.__class__(**{**world.ego.__dict__, "speed": 6.0})
    pilot = Autopilot()
    both_inside = 0
    for _ in range(200):
        world.step(pilot(world))
        inside = [vid for vid, _ in tr._inside.get(node, [])]
        both_inside += EGO_ID in inside and npc.id in inside
    assert both_inside == 0
    assert world.infractions.collisions == 0 and world.route_s > c.s_exit


def test_capacity_limits_the_vehicles(town, long_route) -> None:
    cap = vehicle_capacity(town, long_route, 2.0, TrafficConfig())
    assert 20 < cap < 200
    world = _busy(town, long_route, vehicles=cap + 50)   # a world places what fits, the pool tops up later
    assert len(world.npcs) == cap
    with pytest.raises(ConfigError, match="traffic option vehicles must be ≥ 0, got -1"):
        TrafficConfig(vehicles=-1)
    with pytest.raises(ConfigError, match="spawn_min_m must be ≥ 90 m"):
        TrafficConfig(spawn_min_m=50.0)
