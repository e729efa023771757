"""The closed-loop evaluation set: held-out town and weather, seeded routes with traffic and pedestrians.

The paper drives each model 15 times in CARLA's Town02 (never seen in training) under a weather
never seen in training, among 20 vehicles and 20 pedestrians, on random routes of about 0.65 km.
:func:`eval_scenarios` is that protocol in the synthetic town: the layout ``EVAL_TOWN_NAME`` and the
weather ``EVAL_WEATHER`` (neither is ever produced by ``datakit synth``), ``routes`` routes drawn
from ``seed``, each a :class:`Scenario` that builds a fresh, deterministic :class:`World` and a
front-camera :class:`Renderer`::

    for sc in eval_scenarios(EvalScenarioConfig(routes=15, seed=0)):
        world, renderer = sc.world(), sc.renderer()
        while not world.done and world.frame < sc.max_frames:
            image = renderer.render(world)["rgb_front"]          # (64, 64, 3) BGR uint8
            world.step(policy(image, world.observation))
            if any(is_terminal(e) for e in world.event_log):      # the paper's episode end
                break
        lines = [e.to_dict() for e in world.event_log]           # events.jsonl
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from datakit.errors import ConfigError
from datakit.schema import CAMERAS
from datakit.synth.events import WorldEvent
from datakit.synth.pool import vehicle_capacity
from datakit.synth.render import EVAL_WEATHER, Renderer, front_camera, weather_named
from datakit.synth.route import Route, trail
from datakit.synth.town import EVAL_TOWN_NAME, Town, build_eval_town, build_town, town_name
from datakit.synth.traffic import TrafficConfig
from datakit.synth.vehicle import Control
from datakit.synth.walkers import WalkerConfig, pedestrian_capacity
from datakit.synth.world import World, WorldConfig

__all__ = ["EvalScenarioConfig", "Scenario", "eval_scenarios", "is_terminal", "drive", "town_by_name"]

_START_S = 2.0     # m: every run starts at rest 2 m into its route


@dataclass
class EvalScenarioConfig:
    """The evaluation set (paper §closed loop: 15 runs, Town02, unseen weather, 20 + 20 actors, ≈0.65 km)."""

    routes: int = 15                  # runs per model
    seed: int = 0                     # ≥ 0; with the route index it fixes route, lights, traffic, pedestrians
    route_length_m: float = 650.0     # m of lane, at least (a route ends at a road's end: up to ~60 m more)
    vehicles: int = 20                # vehicles alive around the ego at any time
    pedestrians: int = 20             # pedestrians on the sidewalks of the roads at the route
    size: int = 64                    # px, width = height of the front camera the renderer draws
    fps: float = 10.0                 # steps per s (dt = 1/fps s)
    weather: str = EVAL_WEATHER.name  # lighting preset (the held-out one unless you ask otherwise)
    town: str = EVAL_TOWN_NAME        # layout (the held-out one unless you ask otherwise)
    timeout_speed: float = 1.0        # m/s: a run may take route_length / this + 60 s (the paper drove 2.8 m/s)

    def __post_init__(self) -> None:
        checks = [("routes", self.routes >= 1, "≥ 1"), ("seed", self.seed >= 0, "≥ 0"),
                  ("route_length_m", math.isfinite(self.route_length_m) and self.route_length_m >= 100.0, "≥ 100 m"),
                  ("vehicles", self.vehicles >= 0, "≥ 0"), ("pedestrians", self.pedestrians >= 0, "≥ 0"),
                  ("size", 16 <= self.size <= 2048, "in 16..2048"),
                  ("fps", math.isfinite(self.fps) and self.fps > 0, "> 0"),
                  ("timeout_speed", self.timeout_speed > 0, "> 0 m/s")]
        for name, ok, expected in checks:
            if not ok:
                raise ConfigError(f"EvalScenarioConfig.{name} must be {expected}, got {getattr(self, name)!r}")
        try:
            weather_named(self.weather)
        except KeyError as e:
            raise ConfigError(f"EvalScenarioConfig.weather: {e.args[0]}") from e
        try:
            town_by_name(self.town)
        except ValueError as e:
            raise ConfigError(f"EvalScenarioConfig.town: {e}") from e


@dataclass(frozen=True)
class Scenario:
    """One evaluation run: everything needed to rebuild its world exactly."""

    index: int                        # position in the set
    town: str                         # layout name
    weather: str                      # preset name
    route: tuple[int, ...]            # node sequence
    route_length_m: float             # m
    seed: int                         # world seed (light phases, traffic, pedestrians, sensor noise)
    vehicles: int
    pedestrians: int
    dt: float                         # s per step
    size: int                         # px, front camera
    max_frames: int                   # steps after which the run has timed out

    def world(self) -> World:
        """A fresh world of this scenario (same scenario → same world, step for step, for the same controls)."""
        town = town_by_name(self.town)
        cfg = WorldConfig(dt=self.dt, traffic=TrafficConfig(vehicles=self.vehicles),
                          walkers=WalkerConfig(count=self.pedestrians, area="route"))
        return World(town, Route(town, list(self.route)), cfg, np.random.default_rng(self.seed), start_s=_START_S)

    def renderer(self, size: int | None = None) -> Renderer:
        """The front camera alone, no segmentation: ``render(world)[CAMERAS[0]]`` is (size, size, 3) BGR."""
        return Renderer(town_by_name(self.town), [front_camera(size or self.size)], weather_named(self.weather),
                        seg_camera=None)

    @property
    def camera(self) -> str:
        """Key of the front image in ``renderer().render(world)``."""
        return CAMERAS[0]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["route"] = list(self.route)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Scenario":
        return cls(**{**d, "route": tuple(d["route"])})


def town_by_name(name: str) -> Town:
    """The layout called ``name``: the held-out one or a training one (``SynthTownNN``)."""
    if name == EVAL_TOWN_NAME:
        return build_eval_town()
    if name.startswith("SynthTown") and name[9:].isdigit() and int(name[9:]) >= 1:
        index = int(name[9:]) - 1
        if town_name(index) == name:
            return build_town(index)
    raise ValueError(f"no town {name!r}; expected {EVAL_TOWN_NAME} or SynthTownNN")


def eval_scenarios(cfg: EvalScenarioConfig) -> list[Scenario]:
    """The evaluation set: ``cfg.routes`` scenarios, a deterministic function of ``cfg``.

    Raises:
        ConfigError: the town offers no route of ``route_length_m``, or a route's surroundings
            cannot hold ``vehicles`` or ``pedestrians``; the message names the option and the limit.
    """
    town = town_by_name(cfg.town)
    rng = np.random.default_rng([cfg.seed, 0xE7A1])
    dt = 1.0 / cfg.fps
    out = []
    for i in range(cfg.routes):
        nodes, longest = trail(town, rng, cfg.route_length_m)
        if nodes is None:
            raise ConfigError(f"EvalScenarioConfig.route_length_m={cfg.route_length_m:g} is longer than {cfg.town} "
                              f"offers: the longest route without driving a lane twice found was {longest:.0f} m")
        route = Route(town, nodes)
        cap = vehicle_capacity(town, route, _START_S, TrafficConfig(vehicles=cfg.vehicles))
        if cfg.vehicles > cap:
            raise ConfigError(f"EvalScenarioConfig.vehicles={cfg.vehicles} cannot be placed: route {i} "
                              f"({route.length:.0f} m) has room for at most {cap} vehicles (one per 12 m of lane)")
        cap = pedestrian_capacity(town, nodes)
        if cfg.pedestrians > cap:
            raise ConfigError(f"EvalScenarioConfig.pedestrians={cfg.pedestrians} cannot be placed: the sidewalks "
                              f"at route {i} hold at most {cap} pedestrians (one per 3 m)")
        seed = int(np.random.SeedSequence([cfg.seed, 0xE7A1, i]).generate_state(1)[0])
        max_frames = int(math.ceil((route.length / cfg.timeout_speed + 60.0) / dt))
        out.append(Scenario(i, cfg.town, cfg.weather, tuple(nodes), round(route.length, 3), seed, cfg.vehicles,
                            cfg.pedestrians, dt, cfg.size, max_frames))
    return out


def is_terminal(event: WorldEvent) -> bool:
    """The paper ends an episode on going off road or colliding with a vehicle or a static object."""
    return event.kind == "off_road" or (event.kind == "collision" and event.actor_type in ("vehicle", "static"))


def drive(world: World, controller: Callable[[World], Control], max_frames: int,
          stop_on_terminal: bool = True) -> World:
    """Step ``world`` with ``controller`` until the route is done, ``max_frames`` or a terminal event."""
    while not world.done and world.frame < max_frames:
        seen = len(world.event_log)
        world.step(controller(world))
        if stop_on_terminal and any(is_terminal(e) for e in world.event_log[seen:]):
            break
    return world
