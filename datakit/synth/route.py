"""Routes through the town: the dense lane-centre path, its junction crossings, commands and stop lines.

A route is a node sequence; its path runs along the right-hand lane of each road and crosses each
node on a connector curve (cubic Bézier approximating a quarter circle for turns). Commands follow
CARLA's RoadOption: the turn at a junction (LEFT/RIGHT/STRAIGHT) is issued from
``command_lookahead`` metres before the junction until it is left; LANEFOLLOW elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datakit.schema import ROAD_OPTION
from datakit.synth.town import DIRS, JUNCTION_HALF, LANE_WIDTH, Town

__all__ = ["Crossing", "Route", "random_route", "route_through"]

PATH_STEP = 0.25       # m between dense path points
_LANE_OFFSET = LANE_WIDTH / 2
_LEFT_HANDLE = 0.45    # Bézier handle of left turns (0.5523 would be a quarter circle)


@dataclass(frozen=True)
class Crossing:
    """One node the route crosses: arc-length interval on the route and what happens there."""

    node: int
    approach: int          # direction index of travel when entering (0 E, 1 N, 2 W, 3 S)
    s_entry: float         # m, route arc length at the junction square's edge (the stop line)
    s_exit: float          # m
    command: int           # RoadOption of the manoeuvre (LANEFOLLOW at non-junction nodes)
    junction: bool         # True when the node is a junction (traffic light, command)
    exit_dir: int = -1     # direction index of travel when leaving


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, radius: float,
            handle: float = 0.5523) -> np.ndarray:
    """Cubic Bézier from p0 (heading d0) to p3 (heading d3); handle 0.5523 ≈ a quarter circle of radius."""
    k = handle * radius
    p1, p2 = p0 + d0 * k, p3 - d3 * k
    n = max(int(np.ceil(radius * 1.6 / PATH_STEP)), 4)
    t = np.linspace(0.0, 1.0, n + 1)[1:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def _segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(int(np.ceil(np.linalg.norm(b - a) / PATH_STEP)), 1)
    t = np.linspace(0.0, 1.0, n + 1)[1:, None]
    return a + (b - a) * t


def _turn_command(d_in: int, d_out: int) -> int:
    if d_out == d_in:
        return ROAD_OPTION["STRAIGHT"]
    return ROAD_OPTION["LEFT"] if d_out == (d_in + 1) % 4 else ROAD_OPTION["RIGHT"]


class Route:
    """The dense path of a node sequence and the queries the world and the autopilot need.

    Args:
        town: the town the route lies in.
        nodes: node sequence (consecutive nodes must be neighbours, no U-turns).
        command_lookahead: m before a junction from which its turn command is issued.
    """

    def __init__(self, town: Town, nodes: list[int], command_lookahead: float = 15.0) -> None:
        if len(nodes) < 2:
            raise ValueError("a route needs at least two nodes")
        self.town, self.nodes = town, list(nodes)
        dirs = []
        for a, b in zip(nodes[:-1], nodes[1:]):
            ks = [k for k, m in town.neighbors[a].items() if m == b]
            if not ks:
                raise ValueError(f"route nodes {a} and {b} are not connected")
            dirs.append(ks[0])
        pts = []
        crossings: list[tuple[int, int, int, int, int, int]] = []  # node, approach, entry, exit idx, cmd, exit dir
        for i, k in enumerate(dirs):
            d, right = DIRS[k], -DIRS[(k + 1) % 4]
            a, b = town.nodes[nodes[i]], town.nodes[nodes[i + 1]]
            start = a + d * JUNCTION_HALF + right * _LANE_OFFSET
            end = b - d * JUNCTION_HALF + right * _LANE_OFFSET
            if not pts:
                pts.append(start[None])
            pts.append(_segment(start, end))
            if i + 1 < len(dirs):
                k2 = dirs[i + 1]
                if k2 == (k + 2) % 4:
                    raise ValueError(f"route makes a U-turn at node {nodes[i + 1]}")
                d2, right2 = DIRS[k2], -DIRS[(k2 + 1) % 4]
                exit_ = b + d2 * JUNCTION_HALF + right2 * _LANE_OFFSET
                entry_idx = sum(len(p) for p in pts) - 1
                if k2 == k:
                    pts.append(_segment(end, exit_))
                else:
                    left = k2 == (k + 1) % 4
                    radius = JUNCTION_HALF + (_LANE_OFFSET if left else -_LANE_OFFSET)
                    # left turns cut slightly inside the quarter circle: the car's outer front corner
                    # sweeps wide of its centre and would clip the far corner's curb
                    pts.append(_bezier(end, d, exit_, d2, radius, handle=_LEFT_HANDLE if left else 0.5523))
                node = nodes[i + 1]
                cmd = _turn_command(k, k2) if town.is_junction(node) else ROAD_OPTION["LANEFOLLOW"]
                crossings.append((node, k, entry_idx, sum(len(p) for p in pts) - 1, cmd, k2))
        self.xy = np.concatenate(pts)                                    # (N, 2) m
        steps = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(steps)])              # (N,) m arc length
        tangent = np.gradient(self.xy, axis=0)
        self.heading = np.arctan2(tangent[:, 1], tangent[:, 0])         # (N,) rad
        self.length = float(self.s[-1])
        self.crossings = [Crossing(n, k, float(self.s[e]), float(self.s[x]), c, town.is_junction(n), k2)
                          for n, k, e, x, c, k2 in crossings]
        self.command = np.full(len(self.xy), ROAD_OPTION["LANEFOLLOW"], dtype=np.int64)
        self.in_junction = np.zeros(len(self.xy), dtype=bool)
        for c in self.crossings:
            if c.junction:
                self.command[(self.s >= c.s_entry - command_lookahead) & (self.s <= c.s_exit)] = c.command
            self.in_junction[(self.s >= c.s_entry) & (self.s <= c.s_exit)] = True
        # curvature (1/m) for speed planning: heading change per metre, smoothed over ~2 m
        dh = np.diff(np.unwrap(self.heading), append=self.heading[-1])
        kernel = np.ones(9) / 9
        self.curvature = np.abs(np.convolve(dh / PATH_STEP, kernel, mode="same"))

    # ---- queries -------------------------------------------------------------------------
    def index_at(self, s: float) -> int:
        """Index of the dense path point at arc length ``s`` (clamped to the route)."""
        return int(np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1))

    def point_at(self, s: float) -> np.ndarray:
        """World (x, y) of arc length ``s`` (linear interpolation, clamped)."""
        return np.array([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])])

    def heading_at(self, s: float) -> float:
        """Path heading (rad, CCW from east) at arc length ``s``."""
        return float(self.heading[self.index_at(s)])

    def locate(self, xy: np.ndarray, hint: float | None = None, window: float = 30.0) -> tuple[float, float]:
        """Project a world point onto the route.

        Args:
            xy: world (x, y) in m.
            hint: arc length near which to search (the last known projection); None searches all.
            window: m searched behind/ahead of ``hint``.

        Returns:
            (s, lateral): arc length of the nearest path point (m) and the signed lateral offset
            (m, positive to the left of the path).
        """
        if hint is None:
            lo, hi = 0, len(self.s)
        else:
            lo = int(np.searchsorted(self.s, hint - window))
            hi = int(np.searchsorted(self.s, hint + window)) + 1
        seg = self.xy[lo:hi]
        i = lo + int(np.argmin(np.sum((seg - xy) ** 2, axis=1)))
        h = self.heading[i]
        rel = np.asarray(xy) - self.xy[i]
        along = rel[0] * np.cos(h) + rel[1] * np.sin(h)
        lateral = -rel[0] * np.sin(h) + rel[1] * np.cos(h)
        return float(np.clip(self.s[i] + along, 0.0, self.length)), float(lateral)

    def command_at(self, s: float) -> int:
        """RoadOption to report at arc length ``s``."""
        return int(self.command[self.index_at(s)])

    def waypoints(self, s: float, count: int = 20, spacing: float = 2.0) -> np.ndarray:
        """Upcoming route waypoints (count, 2) in world m, ``spacing`` apart starting ahead of ``s``."""
        ss = np.minimum(s + spacing * np.arange(1, count + 1), self.length)
        return np.stack([np.interp(ss, self.s, self.xy[:, 0]), np.interp(ss, self.s, self.xy[:, 1])], axis=1)

    def next_crossing(self, s: float, junction_only: bool = True) -> Crossing | None:
        """The first crossing whose entry lies ahead of ``s`` (None when there is none)."""
        for c in self.crossings:
            if c.s_entry >= s and (c.junction or not junction_only):
                return c
        return None

    def previous_crossing(self, s: float, junction_only: bool = True) -> Crossing | None:
        """The last crossing whose exit lies behind ``s`` (for traffic driving the route backwards)."""
        for c in reversed(self.crossings):
            if c.s_exit <= s and (c.junction or not junction_only):
                return c
        return None

    def crossing_at(self, s: float) -> Crossing | None:
        """The crossing whose interval contains ``s`` (None between nodes)."""
        for c in self.crossings:
            if c.s_entry <= s <= c.s_exit:
                return c
        return None

    def max_curvature(self, s0: float, s1: float) -> float:
        """Largest path curvature (1/m) on [s0, s1]."""
        i0, i1 = self.index_at(s0), self.index_at(s1) + 1
        return float(self.curvature[i0:i1].max()) if i1 > i0 else 0.0


def random_route(town: Town, rng: np.random.Generator, length_m: float, command_lookahead: float = 15.0) -> Route:
    """Plan a route of at least ``length_m`` metres: a random walk over the road graph without U-turns.

    The walk starts on a random road and at each node picks uniformly among the exits other than
    going back, so left, right and straight manoeuvres all occur.

    Args:
        town: the town.
        rng: random generator (the route is a deterministic function of its state).
        length_m: minimum route length, m.
        command_lookahead: see :class:`Route`.

    Returns:
        The planned route.
    """
    a = int(rng.integers(len(town.nodes)))
    k = int(rng.choice(sorted(town.neighbors[a])))
    nodes = [a, town.neighbors[a][k]]
    total = float(np.linalg.norm(town.nodes[nodes[1]] - town.nodes[a]))
    while total < length_m + 2 * JUNCTION_HALF:
        here = nodes[-1]
        options = sorted(d for d in town.neighbors[here] if d != (k + 2) % 4)
        k = int(rng.choice(options))
        nxt = town.neighbors[here][k]
        total += float(np.linalg.norm(town.nodes[nxt] - town.nodes[here]))
        nodes.append(nxt)
    return Route(town, nodes, command_lookahead)


def route_through(town: Town, start: int, turns: list[str], first_direction: int | None = None,
                  command_lookahead: float = 15.0) -> Route:
    """Build a route from ``start`` taking the given manoeuvres at successive nodes (for scenarios).

    Args:
        town: the town.
        start: first node.
        turns: one of ``"left"``, ``"right"``, ``"straight"`` per node after the first road.
        first_direction: direction index of the first road (default: the lowest available).
        command_lookahead: see :class:`Route`.

    Raises:
        ValueError: when a manoeuvre is impossible at a node.
    """
    k = first_direction if first_direction is not None else min(town.neighbors[start])
    if k not in town.neighbors[start]:
        raise ValueError(f"node {start} has no road in direction {k}")
    nodes = [start, town.neighbors[start][k]]
    offsets = {"straight": 0, "left": 1, "right": 3}
    for turn in turns:
        k = (k + offsets[turn]) % 4
        if k not in town.neighbors[nodes[-1]]:
            raise ValueError(f"cannot go {turn} at node {nodes[-1]}")
        nodes.append(town.neighbors[nodes[-1]][k])
    return Route(town, nodes, command_lookahead)
