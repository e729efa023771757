"""Pedestrians: when they cross, and that the autopilot stops for one on the road."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datakit.errors import ConfigError
from datakit.synth import Autopilot, TrafficConfig, WalkerConfig, World, WorldConfig, random_route
from datakit.synth.walkers import Pedestrians

from .conftest import make_world, straight_route

_WALK, _WAIT, _CROSS = 0, 1, 2


def test_crossings_start_on_the_roads_red_or_with_a_clear_road(town) -> None:
    route = random_route(town, np.random.default_rng(3), 400)
    walkers = WalkerConfig(count=80, crossing_chance=1.0, jaywalk_rate=0.02)
    world = World(town, route, WorldConfig(traffic=TrafficConfig(vehicles=10), walkers=walkers),
                  np.random.default_rng(3), start_s=2.0)
    p, pilot = world.walkers, Autopilot()
    at_corner = mid_block = 0
    for _ in range(500):
        mode, u = p.mode.copy(), p.u.copy()
        vehicles = np.array([(v.x, v.y) for v in world.npcs] + [(world.ego.x, world.ego.y)])
        world.step(pilot(world))
        t = world.time
        for i in np.flatnonzero((p.mode == _CROSS) & (mode != _CROSS)).tolist():
            if p.u[i] <= 0.0 or p.u[i] >= p.length[i]:   # at a junction corner: the road's red, long enough
                at_corner += 1
                at_b = p.u[i] >= p.length[i]
                node = int(p.node_b[i] if at_b else p.node_a[i])
                approach = int(p.k[i] if at_b else (p.k[i] + 2) % 4)
                assert world.lights.state(node, approach, t) == "red"
                assert world.lights.remaining(node, approach, t) >= p.width[i] / max(p.speed[i], 1.3)
            else:                      # mid-block: nobody within the gap
                mid_block += 1
                xy = (p.ox[i] + p.dx[i] * u[i], p.oy[i] + p.dy[i] * u[i])
                assert np.hypot(*(vehicles - xy).T).min() > walkers.jaywalk_gap_m - 10.0  # vehicles move < 10 m/step
    assert at_corner >= 5 and mid_block >= 3
    assert world.infractions.collisions_pedestrian == 0


def test_autopilot_stops_for_a_pedestrian_on_the_road(town) -> None:
    route = straight_route(town)
    world = make_world(town, route, walkers=WalkerConfig(count=1, crossing_chance=0.0, jaywalk_rate=0.0,
                                                         cross_speed=0.5, speed_range=(0.5, 0.5)))
    for c in route.crossings:
        world.lights.fix(c.node, "green")
    p = world.walkers
    s_ped = 40.0
    x, y = route.point_at(s_ped)
    h = route.heading_at(s_ped)
    left = np.array([-math.sin(h), math.cos(h)])
    start = np.array([x, y]) - left * 5.0        # from the right kerb across both lanes
    p.mode[0], p.cx[0], p.cy[0], p.c[0] = _CROSS, start[0], start[1], 0.0
    p.nx[0], p.ny[0], p.width[0] = left[0], left[1], 10.0
    world.ego = world.ego.__class__(**{**world.ego.__dict__, "speed": 7.0})
    pilot = Autopilot()
    gaps, stopped = [], 0
    for _ in range(400):
        world.step(pilot(world))
        gaps.append(math.dist(p.positions()[0], (world.ego.x, world.ego.y)))
        stopped += world.ego.speed < 0.05
    assert world.infractions.collisions == 0 and stopped > 20
    assert min(gaps) > 2.5                       # it waited clear of the pedestrian, then drove on
    assert world.route_s > s_ped + 10.0


def test_more_pedestrians_than_sidewalks_is_a_config_error(town) -> None:
    with pytest.raises(ConfigError, match=r"pedestrians=100000 do not fit: the sidewalks of the town hold at most \d+"):
        Pedestrians(town, WalkerConfig(count=100000), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="pedestrian option area must be 'town' or 'route', got 'park'"):
        WalkerConfig(area="park")
