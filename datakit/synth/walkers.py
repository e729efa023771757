"""Pedestrians: they walk to and fro along sidewalks and now and then cross the road.

Each pedestrian walks one side of one road (its *strip*, between the two nodes' corners) and turns
back at the strip's ends. At an end by a junction it sometimes crosses the road on the zebra
crossing instead, waiting at the kerb until the traffic of that road has red with enough of the red
left to get across, and until no moving vehicle is close; then it walks back on the other side.
Rarely a pedestrian crosses mid-block, and only when no vehicle is within ``jaywalk_gap_m``, so a
car that keeps to its speed can always stop. Pedestrians never react to vehicles once crossing:
vehicles yield to them (``traffic.py``, ``autopilot.py``).

State lives in numpy arrays (one row per pedestrian), so stepping dozens of them stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datakit.errors import ConfigError
from datakit.synth.lights import TrafficLights
from datakit.synth.town import CROSSWALK_FAR, CROSSWALK_NEAR, DIRS, JUNCTION_HALF, Town

__all__ = ["WalkerConfig", "Pedestrians", "PEDESTRIAN_ID_BASE", "PEDESTRIAN_RADIUS"]

PEDESTRIAN_ID_BASE = 100_000   # actor ids of pedestrians start here (vehicles count up from 1)
PEDESTRIAN_RADIUS = 0.3        # m, a pedestrian's footprint for collisions
_CROSSWALK_AT = (CROSSWALK_NEAR + CROSSWALK_FAR) / 2   # m from the node centre: where they cross
_SPACING_M = 3.0               # m of sidewalk per pedestrian when placing them (capacity)
_WALK, _WAIT, _CROSS = 0, 1, 2


@dataclass
class WalkerConfig:
    """How many pedestrians walk where, and how often they cross."""

    count: int = 80                  # pedestrians
    area: str = "town"               # "town": every road's sidewalks; "route": the roads at the ego's route
    crossing_chance: float = 0.35    # probability that one reaching a junction corner crosses there
    jaywalk_rate: float = 1 / 600.0  # 1/s per pedestrian: crossing mid-block (rarely)
    jaywalk_gap_m: float = 35.0      # m: no vehicle closer than this when one starts mid-block
    cross_speed: float = 1.3         # m/s, at least, on the road (people hurry across)
    speed_range: tuple[float, float] = (0.8, 1.6)   # m/s walking on the sidewalk

    def __post_init__(self) -> None:
        checks = [("count", self.count >= 0, "≥ 0"), ("area", self.area in ("town", "route"), "'town' or 'route'"),
                  ("crossing_chance", 0.0 <= self.crossing_chance <= 1.0, "in [0, 1]"),
                  ("jaywalk_rate", 0.0 <= self.jaywalk_rate <= 1.0, "in [0, 1] per s"),
                  ("jaywalk_gap_m", self.jaywalk_gap_m >= 10.0, "≥ 10 m"),
                  ("cross_speed", self.cross_speed > 0.0, "> 0 m/s"),
                  ("speed_range", 0.0 < self.speed_range[0] <= self.speed_range[1], "0 < low ≤ high m/s")]
        for name, ok, expected in checks:
            if not ok:
                raise ConfigError(f"pedestrian option {name} must be {expected}, got {getattr(self, name)!r}")


def _strips(town: Town, roads: list[tuple[int, int]]) -> list[tuple[int, int, int, float, float]]:
    """(a, b, direction a→b, start m from a, length m) of the walkable part of each road's sidewalks."""
    out = []
    for a, b in roads:
        k = next(d for d, m in town.neighbors[a].items() if m == b)
        start = _CROSSWALK_AT if town.is_junction(a) else JUNCTION_HALF
        end = _CROSSWALK_AT if town.is_junction(b) else JUNCTION_HALF
        length = float(np.linalg.norm(town.nodes[b] - town.nodes[a])) - start - end
        if length > 2.0:
            out.append((a, b, k, start, length))
    return out


def sidewalk_roads(town: Town, route_nodes: list[int] | None) -> list[tuple[int, int]]:
    """Roads (a < b) whose sidewalks pedestrians use: all, or those touching a route node."""
    roads = [(a, b) for a, nb in enumerate(town.neighbors) for b in sorted(nb.values()) if a < b]
    if route_nodes is None:
        return roads
    near = set(route_nodes)
    return [(a, b) for a, b in roads if a in near or b in near]


def pedestrian_capacity(town: Town, route_nodes: list[int] | None) -> int:
    """How many pedestrians the sidewalks hold (one per ``_SPACING_M`` of each side)."""
    return int(sum(2 * s[4] // _SPACING_M for s in _strips(town, sidewalk_roads(town, route_nodes))))


class Pedestrians:
    """Every pedestrian of a world; :meth:`step` moves them, :meth:`poses` says where they are.

    Args:
        town: the town.
        cfg: counts and behaviour.
        rng: this subsystem's own random generator.
        route_nodes: the ego route's nodes (used when ``cfg.area`` is "route").

    Raises:
        ConfigError: more pedestrians than the sidewalks hold.
    """

    def __init__(self, town: Town, cfg: WalkerConfig, rng: np.random.Generator,
                 route_nodes: list[int] | None = None) -> None:
        self.town, self.cfg, self.rng = town, cfg, rng
        strips = _strips(town, sidewalk_roads(town, route_nodes if cfg.area == "route" else None))
        capacity = int(sum(2 * s[4] // _SPACING_M for s in strips))
        if cfg.count > capacity:
            raise ConfigError(f"pedestrians={cfg.count} do not fit: the sidewalks of the {cfg.area} hold at most "
                              f"{capacity} (one per {_SPACING_M:g} m)")
        n = cfg.count
        self.ids = np.arange(PEDESTRIAN_ID_BASE, PEDESTRIAN_ID_BASE + n)
        f = lambda: np.zeros(n)  # noqa: E731
        # strip geometry per pedestrian: origin (a-end, on its current side), unit along a→b, unit
        # towards the other side, strip length, width to cross; the nodes and direction of the road
        self.ox, self.oy, self.dx, self.dy, self.nx, self.ny, self.length, self.width = (f() for _ in range(8))
        self.node_a, self.node_b, self.k = (np.zeros(n, np.int64) for _ in range(3))
        self.u, self.sign, self.speed = f(), f(), f()
        self.mode = np.zeros(n, np.int64)
        self.cx, self.cy, self.c = f(), f(), f()      # crossing: start point and metres done
        self._crossing: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None   # cache of crossing()
        self._poses: np.ndarray | None = None     # cache of poses() (read-only): the world's contacts and the renderer
        lengths = np.array([s[4] for s in strips])
        for i in range(n):
            a, b, k, start, length = strips[int(rng.choice(len(strips), p=lengths / lengths.sum()))]
            side = 1.0 if rng.random() < 0.5 else -1.0
            lateral = float(rng.uniform(4.4, 5.4))    # sidewalk centre ± 0.5 m (road half 3.5, sidewalk 3)
            d, left = DIRS[k], DIRS[(k + 1) % 4]
            o = town.nodes[a] + d * start + left * side * lateral
            self.ox[i], self.oy[i], self.dx[i], self.dy[i] = o[0], o[1], d[0], d[1]
            self.nx[i], self.ny[i] = -left[0] * side, -left[1] * side
            self.length[i], self.width[i] = length, 2 * lateral
            self.node_a[i], self.node_b[i], self.k[i] = a, b, k
            self.u[i] = float(rng.uniform(0, length))
            self.sign[i] = 1.0 if rng.random() < 0.5 else -1.0
            self.speed[i] = float(rng.uniform(*cfg.speed_range))

    def __len__(self) -> int:
        return len(self.u)

    # ---- state ---------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """(P, 2) world x, y (read-only: a view of :meth:`poses`)."""
        return self.poses()[:, :2]

    def poses(self) -> np.ndarray:
        """(P, 3) world x, y, yaw (the way each one faces), computed once per step (read-only)."""
        if self._poses is None:
            walking = self.mode != _CROSS
            x = np.where(walking, self.ox + self.dx * self.u, self.cx + self.nx * self.c)
            y = np.where(walking, self.oy + self.dy * self.u, self.cy + self.ny * self.c)
            along = np.arctan2(self.dy, self.dx) + np.where(self.sign > 0, 0.0, np.pi)
            across = np.arctan2(self.ny, self.nx)
            self._poses = np.column_stack([x, y, np.where(self.mode == _WALK, along, across)])
            self._poses.setflags(write=False)
        return self._poses

    def crossing(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pedestrians on the road now: (indices (K,), positions (K, 2) m, velocities (K, 2) m/s)."""
        if self._crossing is None:   # asked for by the world, the traffic and the autopilot each step
            self._crossing = self._find_crossing()
        return self._crossing

    def _find_crossing(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        idx = np.flatnonzero(self.mode == _CROSS)
        xy = np.column_stack([self.cx[idx] + self.nx[idx] * self.c[idx], self.cy[idx] + self.ny[idx] * self.c[idx]])
        v = np.maximum(self.speed[idx], self.cfg.cross_speed)[:, None] * np.column_stack([self.nx[idx], self.ny[idx]])
        return idx, xy, v

    # ---- motion --------------------------------------------------------------------------
    def step(self, dt: float, t: float, lights: TrafficLights, vehicles: np.ndarray) -> None:
        """Advance every pedestrian by ``dt``.

        Args:
            dt: s.
            t: s, world time after the step (the lights' clock).
            lights: the town's lights (crossings wait for the road's red).
            vehicles: (V, 3) x, y m and speed m/s of every vehicle, the ego included.
        """
        self._crossing = self._poses = None
        if len(self) == 0:
            return
        walk = self.mode == _WALK
        np.add(self.u, self.sign * self.speed * dt, out=self.u, where=walk)
        for i in np.flatnonzero(walk & ((self.u <= 0.0) | (self.u >= self.length))).tolist():
            self._at_end(i)
        cross = self.mode == _CROSS
        np.add(self.c, np.maximum(self.speed, self.cfg.cross_speed) * dt, out=self.c, where=cross)
        for i in np.flatnonzero(cross & (self.c >= self.width)).tolist():
            self._arrive(i)
        for i in np.flatnonzero(self.mode == _WAIT).tolist():
            if self._may_cross_here(i, t, lights, vehicles):
                self._start_crossing(i)
        if self.cfg.jaywalk_rate > 0:
            draws = self.rng.random(len(self))
            for i in np.flatnonzero(draws < self.cfg.jaywalk_rate * dt).tolist():   # rare: then check the rest
                if not (self.mode[i] == _WALK and 4.0 < self.u[i] < self.length[i] - 4.0):
                    continue
                if self._clear(self.ox[i] + self.dx[i] * self.u[i], self.oy[i] + self.dy[i] * self.u[i],
                               vehicles, self.cfg.jaywalk_gap_m, moving_only=False):
                    self._start_crossing(i)

    def _at_end(self, i: int) -> None:
        """At a strip end: wait to cross when the end is a junction corner (sometimes), else turn back."""
        at_b = self.u[i] >= self.length[i]
        self.u[i] = self.length[i] if at_b else 0.0
        node = int(self.node_b[i] if at_b else self.node_a[i])
        if self.town.is_junction(node) and self.rng.random() < self.cfg.crossing_chance:
            self.mode[i] = _WAIT
        else:
            self.sign[i] = -self.sign[i]

    def _may_cross_here(self, i: int, t: float, lights: TrafficLights, vehicles: np.ndarray) -> bool:
        """At a junction corner: the road's traffic has red long enough, and no vehicle is coming."""
        at_b = self.u[i] >= self.length[i]
        node = int(self.node_b[i] if at_b else self.node_a[i])
        approach = int(self.k[i] if at_b else (self.k[i] + 2) % 4)   # traffic entering node on this road
        # both lanes of one road share an axis, so one light says whether either may move
        if lights.state(node, approach, t) != "red":
            return False
        needed = self.width[i] / max(self.speed[i], self.cfg.cross_speed) + 1.0
        if lights.remaining(node, approach, t) < needed:
            return False
        x, y = self.ox[i] + self.dx[i] * self.u[i], self.oy[i] + self.dy[i] * self.u[i]
        mx, my = x + self.nx[i] * self.width[i] / 2, y + self.ny[i] * self.width[i] / 2
        # turning traffic (the other axis's green) crosses here too: wait for it to pass
        return self._clear(mx, my, vehicles, 14.0, moving_only=True) and self._clear(mx, my, vehicles, 4.5)

    @staticmethod
    def _clear(x: float, y: float, vehicles: np.ndarray, radius: float, moving_only: bool = False) -> bool:
        if len(vehicles) == 0:
            return True
        near = np.hypot(vehicles[:, 0] - x, vehicles[:, 1] - y) < radius
        if moving_only:
            near &= vehicles[:, 2] > 0.5
        return not bool(near.any())

    def _start_crossing(self, i: int) -> None:
        self.mode[i] = _CROSS
        self.cx[i] = self.ox[i] + self.dx[i] * self.u[i]
        self.cy[i] = self.oy[i] + self.dy[i] * self.u[i]
        self.c[i] = 0.0

    def _arrive(self, i: int) -> None:
        """On the other side: that side's strip; from a corner walk back along the road."""
        w = self.width[i]
        self.ox[i] += self.nx[i] * w
        self.oy[i] += self.ny[i] * w
        self.nx[i], self.ny[i] = -self.nx[i], -self.ny[i]
        if self.u[i] <= 0.0 or self.u[i] >= self.length[i]:
            self.sign[i] = -1.0 if self.u[i] >= self.length[i] else 1.0
        self.mode[i] = _WALK

