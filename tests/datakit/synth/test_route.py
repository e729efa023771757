"""Route queries the targets depend on: the lane centre of every manoeuvre of the next junction (route_options)."""

from __future__ import annotations

import numpy as np

from datakit.schema import COMMAND_NAMES, F
from datakit.synth.route import OPTIONS_REACH_M
from tests.datakit.synth.conftest import make_world, turn_route


def _junction(route):
    return next(c for c in route.crossings if c.junction)


def test_options_list_every_exit_of_the_next_junction_only_within_reach(town) -> None:
    route = turn_route(town, "right")
    c = _junction(route)
    exits = {COMMAND_NAMES[cmd].lower() for cmd in (1, 2, 3)}
    near = route.options(c.s_entry - 10.0)
    allowed = len(town.neighbors[c.node]) - 1                                  # every road but the one it came by
    assert len(near) == allowed and set(near) <= exits and "right" in near
    assert route.options(c.s_entry - OPTIONS_REACH_M - 1.0) == {}              # too far: the lane ahead is all
    inside = route.options(c.s_entry + 1.0)
    assert list(inside) == ["right"]                                           # committed: its own manoeuvre only
    # the route's own manoeuvre is the route itself, point for point
    np.testing.assert_allclose(near["right"], route.waypoints(c.s_entry - 10.0, len(near["right"])), atol=0.3)
    # and the manoeuvres agree until the stop line, then part
    for path in near.values():
        np.testing.assert_allclose(path[:4], near["right"][:4], atol=1e-9)    # 8 m of the 10 m to the line
    assert len({tuple(np.round(p[-1], 1)) for p in near.values()}) == allowed


def test_the_measurement_logs_them(town) -> None:
    route = turn_route(town, "left")
    world = make_world(town, route)
    rec = world.observation.to_measurement()
    assert isinstance(rec[F.ROUTE_OPTIONS], dict)
    for path in rec[F.ROUTE_OPTIONS].values():
        assert all(len(p) == 3 for p in path)


def test_place_at_names_the_manoeuvre_or_bend_around_each_node(town) -> None:
    from datakit.synth.route import PLACE_AFTER_M, PLACE_BEFORE_M, random_route

    right = turn_route(town, "right")
    c = next(c for c in right.crossings if c.junction)
    assert right.place_at((c.s_entry + c.s_exit) / 2) == "right turn"
    assert right.place_at(c.s_entry - PLACE_BEFORE_M + 0.5) == "right turn"
    assert right.place_at(c.s_exit + PLACE_AFTER_M - 0.5) == "right turn"
    assert right.place_at(c.s_entry - PLACE_BEFORE_M - 0.5) == "road"
    assert turn_route(town, "left").place_at(next(c for c in turn_route(town, "left").crossings
                                                   if c.junction).s_entry) == "left turn"
    (a, k) = town.bend_approaches()[0]
    bend = random_route(town, np.random.default_rng(0), 200.0, start=(a, k))
    b = bend.crossings[0]
    assert not b.junction and town.is_bend(b.node) and bend.place_at(b.s_exit) == "bend"
