"""The town's lanes as pieces: one per directed road (a segment), one per manoeuvre across a node (a connector).

A *segment* ``(a, b)`` is the right-hand lane of the road from node ``a`` to node ``b``, running
between the two nodes' squares; its end is the stop line when ``b`` is a junction. A *connector*
``(a, n, b)`` crosses node ``n`` from the end of segment ``(a, n)`` to the start of segment
``(n, b)``: a straight line, or a cubic Bézier close to a quarter circle for a turn (no U-turns).

Routes (``route.py``) are concatenations of pieces and the traffic (``traffic.py``) drives on
pieces, so "is that vehicle in my lane" reduces to "is it on one of my pieces", and two vehicles
on one piece follow each other. Each junction knows which of its connectors conflict: their lane
centres come closer than ``CONFLICT_M``, so two cars on them could touch (crossing, merging into
one exit, or sharing an entry before they diverge).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from datakit.schema import ROAD_OPTION
from datakit.synth.town import DIRS, JUNCTION_HALF, LANE_WIDTH, Town

__all__ = ["PATH_STEP", "CONFLICT_M", "Piece", "LaneGraph", "lane_graph", "turn_command"]

PATH_STEP = 0.25       # m between dense path points
CONFLICT_M = 2.6       # m: connectors whose centre lines pass closer conflict (car width 1.9 m + margin)
_LANE_OFFSET = LANE_WIDTH / 2
_LEFT_HANDLE = 0.45    # Bézier handle of left turns (0.5523 would be a quarter circle)


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, radius: float,
            handle: float = 0.5523) -> np.ndarray:
    """Cubic Bézier from p0 (heading d0) to p3 (heading d3), p0 excluded; 0.5523 ≈ a quarter circle."""
    k = handle * radius
    p1, p2 = p0 + d0 * k, p3 - d3 * k
    n = max(int(np.ceil(radius * 1.6 / PATH_STEP)), 4)
    t = np.linspace(0.0, 1.0, n + 1)[1:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def _segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Points from a (excluded) to b, at most PATH_STEP apart."""
    n = max(int(np.ceil(np.linalg.norm(b - a) / PATH_STEP)), 1)
    t = np.linspace(0.0, 1.0, n + 1)[1:, None]
    return a + (b - a) * t


def turn_command(d_in: int, d_out: int) -> int:
    """RoadOption of entering a node travelling ``d_in`` and leaving it travelling ``d_out``."""
    if d_out == d_in:
        return ROAD_OPTION["STRAIGHT"]
    return ROAD_OPTION["LEFT"] if d_out == (d_in + 1) % 4 else ROAD_OPTION["RIGHT"]


@dataclass(eq=False)
class Piece:
    """One lane piece: its dense centre line and what lies at its end."""

    id: int
    nodes: tuple[int, ...]        # (a, b) segment, (a, n, b) connector
    xy: np.ndarray                # (N, 2) m, centre line, first point = the piece's start
    direction: int                # direction index of travel at the start (0 E, 1 N, 2 W, 3 S)
    exit_dir: int                 # direction index of travel at the end
    node: int                     # segment: the node it leads to; connector: the node it crosses
    junction: bool                # segment: ends at a junction's stop line; connector: crosses a junction
    is_connector: bool = field(init=False)     # a connector (three nodes), else a segment
    s: np.ndarray = field(init=False)          # (N,) m arc length from the start
    heading: np.ndarray = field(init=False)    # (N,) rad
    length: float = field(init=False)          # m
    max_curvature: float = field(init=False)   # 1/m, largest along the piece (speed planning)
    bbox: tuple[float, float, float, float] = field(init=False)  # x0, y0, x1, y1 m of the centre line
    successors: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.is_connector = len(self.nodes) == 3
        steps = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(steps)])
        tangent = np.gradient(self.xy, axis=0)
        self.heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        self.length = float(self.s[-1])
        dh = np.abs(np.diff(np.unwrap(self.heading)))
        self.max_curvature = float((dh / np.maximum(steps, 1e-9)).max()) if len(steps) else 0.0
        if len(self.nodes) == 2:
            self.max_curvature = 0.0  # a straight segment (gradient noise aside)
        lo, hi = self.xy.min(axis=0), self.xy.max(axis=0)
        self.bbox = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        # plain Python lists: scalar lookups per vehicle and step stay cheap
        self._s = self.s.tolist()
        self._x = self.xy[:, 0].tolist()
        self._y = self.xy[:, 1].tolist()
        self._h = self.heading.tolist()

    @property
    def command(self) -> int:
        """RoadOption of a connector's manoeuvre (LANEFOLLOW on segments and at non-junction nodes)."""
        if not self.is_connector or not self.junction:
            return ROAD_OPTION["LANEFOLLOW"]
        return turn_command(self.direction, self.exit_dir)

    def pose(self, u: float) -> tuple[float, float, float]:
        """World (x, y, heading) at arc length ``u`` (m, clamped to the piece)."""
        s = self._s
        if u <= 0.0:
            return self._x[0], self._y[0], self._h[0]
        if u >= s[-1]:
            return self._x[-1], self._y[-1], self._h[-1]
        i = bisect.bisect_right(s, u)
        f = (u - s[i - 1]) / (s[i] - s[i - 1])
        h0, h1 = self._h[i - 1], self._h[i]
        dh = math.remainder(h1 - h0, math.tau)
        return (self._x[i - 1] + f * (self._x[i] - self._x[i - 1]), self._y[i - 1] + f * (self._y[i] - self._y[i - 1]),
                h0 + f * dh)


class LaneGraph:
    """Every segment and connector of a town, their successors and the junctions' conflicts.

    Args:
        town: the town.
    """

    def __init__(self, town: Town) -> None:
        self.town = town
        self.pieces: list[Piece] = []
        self.segments: dict[tuple[int, int], int] = {}
        self.connectors: dict[tuple[int, int, int], int] = {}
        for a, nb in enumerate(town.neighbors):
            for k, b in sorted(nb.items()):
                self._add_segment(a, b, k)
        for n, nb in enumerate(town.neighbors):
            for k_in, a in sorted(nb.items()):          # entering n from neighbour a travels (k_in + 2) % 4
                for k_out, b in sorted(nb.items()):
                    if b != a:
                        self._add_connector(a, n, b, (k_in + 2) % 4, k_out)
        for p in self.pieces:
            if p.is_connector:
                p.successors = [self.segments[(p.nodes[1], p.nodes[2])]]
            else:
                a, b = p.nodes
                p.successors = [self.connectors[(a, b, c)] for k, c in sorted(town.neighbors[b].items()) if c != a]
        self.conflicts = self._conflicts()

    def _add(self, piece: Piece) -> int:
        self.pieces.append(piece)
        return piece.id

    def _add_segment(self, a: int, b: int, k: int) -> None:
        d, right = DIRS[k], -DIRS[(k + 1) % 4]
        start = self.town.nodes[a] + d * JUNCTION_HALF + right * _LANE_OFFSET
        end = self.town.nodes[b] - d * JUNCTION_HALF + right * _LANE_OFFSET
        xy = np.concatenate([start[None], _segment(start, end)])
        self.segments[(a, b)] = self._add(Piece(len(self.pieces), (a, b), xy, k, k, b, self.town.is_junction(b)))

    def _add_connector(self, a: int, n: int, b: int, k: int, k2: int) -> None:
        d, right = DIRS[k], -DIRS[(k + 1) % 4]
        d2, right2 = DIRS[k2], -DIRS[(k2 + 1) % 4]
        p = self.town.nodes[n]
        end = p - d * JUNCTION_HALF + right * _LANE_OFFSET
        exit_ = p + d2 * JUNCTION_HALF + right2 * _LANE_OFFSET
        if k2 == k:
            body = _segment(end, exit_)
        else:
            left = k2 == (k + 1) % 4
            radius = JUNCTION_HALF + (_LANE_OFFSET if left else -_LANE_OFFSET)
            # left turns cut slightly inside the quarter circle: the car's outer front corner
            # sweeps wide of its centre and would clip the far corner's curb
            body = _bezier(end, d, exit_, d2, radius, handle=_LEFT_HANDLE if left else 0.5523)
        xy = np.concatenate([end[None], body])
        self.connectors[(a, n, b)] = self._add(Piece(len(self.pieces), (a, n, b), xy, k, k2, n,
                                                     self.town.is_junction(n)))

    def _conflicts(self) -> dict[int, frozenset[int]]:
        """Connector id → the other connectors of its node whose centre lines pass within CONFLICT_M."""
        by_node: dict[int, list[Piece]] = {}
        for p in self.pieces:
            if p.is_connector:
                by_node.setdefault(p.node, []).append(p)
        out: dict[int, set[int]] = {p.id: set() for p in self.pieces if p.is_connector}
        for group in by_node.values():
            pts = [p.xy[:: 2] for p in group]   # ~0.5 m apart is fine for a 2.6 m threshold
            for i, pi in enumerate(group):
                for j in range(i + 1, len(group)):
                    d2 = ((pts[i][:, None, :] - pts[j][None, :, :]) ** 2).sum(-1).min()
                    if d2 < CONFLICT_M ** 2:
                        out[pi.id].add(group[j].id)
                        out[group[j].id].add(pi.id)
        return {k: frozenset(v) for k, v in out.items()}

    # ---- queries -------------------------------------------------------------------------
    def segment(self, a: int, b: int) -> Piece:
        """The segment from node ``a`` to neighbour ``b``."""
        return self.pieces[self.segments[(a, b)]]

    def connector(self, a: int, n: int, b: int) -> Piece:
        """The connector across node ``n`` from neighbour ``a`` to neighbour ``b``."""
        return self.pieces[self.connectors[(a, n, b)]]

    def chain(self, nodes: list[int]) -> list[int]:
        """Piece ids of a node sequence: segment, connector, segment, ... (consecutive nodes neighbours)."""
        ids = [self.segments[(nodes[0], nodes[1])]]
        for a, n, b in zip(nodes[:-2], nodes[1:-1], nodes[2:]):
            ids += [self.connectors[(a, n, b)], self.segments[(n, b)]]
        return ids


def lane_graph(town: Town) -> LaneGraph:
    """The lane graph of ``town``, built once per town (kept on the town, so it goes with it)."""
    if town._lanes is None:
        town._lanes = LaneGraph(town)
    return town._lanes  # type: ignore[return-value]
