"""Fixtures of the synthetic-town tests: one town, scenario routes and tiny synthesised runs."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.synth import NPC, Route, Town, TrafficConfig, WalkerConfig, World, WorldConfig, build_town, route_through


@pytest.fixture(scope="session")
def town() -> Town:
    return build_town(0)


def turn_route(town: Town, *turns: str) -> Route:
    """A route that starts on a road into a junction and makes the given manoeuvres."""
    for a in range(len(town.nodes)):
        for k, b in sorted(town.neighbors[a].items()):
            if town.is_junction(b):
                try:
                    return route_through(town, a, list(turns), first_direction=k)
                except ValueError:
                    continue
    raise AssertionError(f"town has no route {turns}")


def straight_route(town: Town) -> Route:
    """A route that goes straight through one junction (start road → junction → next road)."""
    return turn_route(town, "straight")


def quiet(**cfg) -> WorldConfig:
    """A world config without the traffic pool and pedestrians (tests place what they need)."""
    cfg.setdefault("traffic", TrafficConfig(vehicles=0))
    cfg.setdefault("walkers", WalkerConfig(count=0))
    return WorldConfig(**cfg)


def make_world(town: Town, route: Route, npcs: list[NPC] | None = None, seed: int = 0, **cfg) -> World:
    """A world on ``route`` with only the given vehicles (no pool, no pedestrians unless configured)."""
    return World(town, route, quiet(**cfg), np.random.default_rng(seed), npcs=npcs or [], start_s=2.0)
