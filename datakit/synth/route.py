"""Routes through the town: the dense lane-centre path, its junction crossings, commands and stop lines.

A route is a node sequence; its path runs along the right-hand lane of each road and crosses each
node on a connector curve (cubic Bézier approximating a quarter circle for turns). Commands follow
CARLA's RoadOption: the turn at a junction (LEFT/RIGHT/STRAIGHT) is issued from
``command_lookahead`` metres before the junction until it is left; LANEFOLLOW elsewhere.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from datakit.schema import COMMAND_NAMES, ROAD_OPTION
from datakit.synth.lanes import PATH_STEP, lane_graph, turn_command
from datakit.synth.town import JUNCTION_HALF, Town

__all__ = ["Crossing", "Route", "random_route", "route_through", "trail", "PATH_STEP", "OPTIONS_REACH_M",
           "PLACE_BEFORE_M", "PLACE_AFTER_M"]

OPTIONS_REACH_M = 24.0     # m: a junction closer than this ahead gets the lane centre of each of its manoeuvres
PLACE_BEFORE_M = 5.0       # m before a node's square that Route.place_at counts as that node's
PLACE_AFTER_M = 10.0       # m after it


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
    piece: int = -1        # lane-graph id of the connector crossing the node


class Route:
    """The dense path of a node sequence and the queries the world and the autopilot need.

    The path is the concatenation of the lane pieces (``lanes.py``) of the node sequence, so a
    vehicle on one of those pieces is on the route: :meth:`offsets` maps a piece to the route
    arc length where it starts.

    Args:
        town: the town the route lies in.
        nodes: node sequence (consecutive nodes must be neighbours, no U-turns).
        command_lookahead: m before a junction from which its turn command is issued.
    """

    def __init__(self, town: Town, nodes: list[int], command_lookahead: float = 15.0) -> None:
        if len(nodes) < 2:
            raise ValueError("a route needs at least two nodes")
        self.town, self.nodes = town, list(nodes)
        for a, b in zip(nodes[:-1], nodes[1:]):
            if b not in town.neighbors[a].values():
                raise ValueError(f"route nodes {a} and {b} are not connected")
        for a, n, b in zip(nodes[:-2], nodes[1:-1], nodes[2:]):
            if a == b:
                raise ValueError(f"route makes a U-turn at node {n}")
        graph = lane_graph(town)
        self.piece_ids = graph.chain(self.nodes)
        parts = [graph.pieces[self.piece_ids[0]].xy] + [graph.pieces[i].xy[1:] for i in self.piece_ids[1:]]
        starts = np.cumsum([0] + [len(p) for p in parts])[:-1]
        starts[1:] -= 1                       # index of each piece's first point (shared with the previous end)
        self.xy = np.concatenate(parts)                                  # (N, 2) m
        steps = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(steps)])              # (N,) m arc length
        tangent = np.gradient(self.xy, axis=0)
        self.heading = np.arctan2(tangent[:, 1], tangent[:, 0])         # (N,) rad
        self.length = float(self.s[-1])
        self.piece_s = [float(self.s[i]) for i in starts]               # route s where each piece starts
        self._offsets: dict[int, list[float]] = {}
        for pid, s0 in zip(self.piece_ids, self.piece_s):
            self._offsets.setdefault(pid, []).append(s0)
        self.crossings = []
        for j in range(1, len(self.piece_ids), 2):
            p = graph.pieces[self.piece_ids[j]]
            cmd = p.command if p.junction else ROAD_OPTION["LANEFOLLOW"]
            self.crossings.append(Crossing(p.node, p.direction, self.piece_s[j], self.piece_s[j + 1], cmd,
                                           p.junction, p.exit_dir, p.id))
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

    # ---- pieces --------------------------------------------------------------------------
    def offsets(self, piece: int) -> list[float]:
        """Route arc lengths (m) at which lane piece ``piece`` starts (empty: not on the route)."""
        return self._offsets.get(piece, [])

    def piece_index(self, s: float) -> tuple[int, float]:
        """(index into ``piece_ids``, arc length along that piece) of route arc length ``s`` (clamped)."""
        j = max(0, min(bisect.bisect_right(self.piece_s, s) - 1, len(self.piece_ids) - 1))
        return j, max(0.0, s - self.piece_s[j])

    def piece_at(self, s: float) -> tuple[int, float]:
        """(lane piece id, arc length along it) of route arc length ``s`` (clamped to the route)."""
        j, u = self.piece_index(s)
        return self.piece_ids[j], u

    # ---- queries -------------------------------------------------------------------------
    def index_at(self, s: float) -> int:
        """Index of the dense path point at arc length ``s`` (clamped to the route)."""
        return min(max(int(np.searchsorted(self.s, s)), 0), len(self.s) - 1)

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

    def options(self, s: float, reach: float = OPTIONS_REACH_M, spacing: float = 2.0) -> dict[str, np.ndarray]:
        """The lane centre of every manoeuvre the next junction allows, as the measurement's ``route_options``.

        Every branch of the policy is supervised with the path of its own manoeuvre (LBC's teacher): for
        the first junction not yet left whose stop line lies within ``reach`` m ahead of ``s``, each exit
        but the U-turn gives the route up to the stop line, that exit's connector and the segment after,
        sampled like :meth:`waypoints` (``spacing`` apart, starting ``spacing`` ahead of ``s``). Inside
        the junction only the route's own manoeuvre remains (the car is committed). No junction within
        reach: ``{}`` (every manoeuvre is the lane ahead, the route).

        Returns:
            ``{"straight" | "left" | "right": (n, 2) world m}``.
        """
        c = next((c for c in self.crossings if c.junction and c.s_exit > s), None)
        if c is None or c.s_entry - s > reach:
            return {}
        count = int(round(reach / spacing))
        if s >= c.s_entry:
            return {COMMAND_NAMES[c.command].lower(): self.waypoints(s, count, spacing)}
        graph = lane_graph(self.town)
        j = self.piece_ids.index(c.piece)
        before = graph.pieces[self.piece_ids[j - 1]]                     # the segment into the junction
        a, node = before.nodes
        lead = self.xy[(self.s > s) & (self.s < c.s_entry)]             # the route up to the stop line
        out: dict[str, np.ndarray] = {}
        for d, b in sorted(self.town.neighbors[node].items()):
            if d == (c.approach + 2) % 4:
                continue                                                 # no U-turns
            path = np.concatenate([self.point_at(s)[None], lead, graph.connector(a, node, b).xy,
                                   graph.segment(node, b).xy[1:]])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
            at = np.minimum(spacing * np.arange(1, count + 1), arc[-1])
            name = COMMAND_NAMES[turn_command(c.approach, d)].lower()
            out[name] = np.stack([np.interp(at, arc, path[:, 0]), np.interp(at, arc, path[:, 1])], axis=1)
        return out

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

    def place_at(self, s: float) -> str:
        """Where arc length ``s`` lies, for telling where a run ended: ``"left turn"``, ``"right turn"`` or
        ``"straight over a junction"`` from ``PLACE_BEFORE_M`` before a junction square to ``PLACE_AFTER_M``
        past it (a car that runs wide leaves the road after the turn), ``"bend"`` likewise around a corner
        without a junction, else ``"road"``."""
        near = [c for c in self.crossings if c.s_entry - PLACE_BEFORE_M <= s <= c.s_exit + PLACE_AFTER_M]
        if not near:
            return "road"
        c = min(near, key=lambda c: 0.0 if c.s_entry <= s <= c.s_exit else min(abs(s - c.s_entry), abs(s - c.s_exit)))
        if c.junction:
            name = COMMAND_NAMES[c.command].lower()
            return f"{name} turn" if name in ("left", "right") else "straight over a junction"
        return "bend" if self.town.is_bend(c.node) else "road"

    def max_curvature(self, s0: float, s1: float) -> float:
        """Largest path curvature (1/m) on [s0, s1]."""
        i0, i1 = self.index_at(s0), self.index_at(s1) + 1
        return float(self.curvature[i0:i1].max()) if i1 > i0 else 0.0


def random_route(town: Town, rng: np.random.Generator, length_m: float, command_lookahead: float = 15.0,
                 turn_bias: float = 0.0, start: tuple[int, int] | None = None) -> Route:
    """Plan a route of at least ``length_m`` metres: a random walk over the road graph without U-turns.

    The walk starts on a random road and at each node picks among the exits other than going
    back: uniformly when ``turn_bias`` is 0, so left, right and straight manoeuvres all occur; a
    bias b weights going straight at a junction by 1 − b against 1 for each turn (more turns in
    the data, docs/synth.md ``--turn-bias``).

    Args:
        town: the town.
        rng: random generator (the route is a deterministic function of its state).
        length_m: minimum route length, m.
        command_lookahead: see :class:`Route`.
        turn_bias: in [0, 1), see above.
        start: (node, direction) of the first road instead of a random one (e.g. a road into a bend,
            :meth:`Town.bend_approaches`); the walk then draws only its exits from ``rng``.

    Returns:
        The planned route.
    """
    if start is None:
        a = int(rng.integers(len(town.nodes)))
        k = int(rng.choice(sorted(town.neighbors[a])))
    else:
        a, k = start
        if k not in town.neighbors[a]:
            raise ValueError(f"node {a} of {town.name} has no road in direction {k}")
    nodes = [a, town.neighbors[a][k]]
    total = float(np.linalg.norm(town.nodes[nodes[1]] - town.nodes[a]))
    while total < length_m + 2 * JUNCTION_HALF:
        here = nodes[-1]
        options = sorted(d for d in town.neighbors[here] if d != (k + 2) % 4)
        k = _choose_exit(rng, options, k, turn_bias if town.is_junction(here) else 0.0)
        nxt = town.neighbors[here][k]
        total += float(np.linalg.norm(town.nodes[nxt] - town.nodes[here]))
        nodes.append(nxt)
    return Route(town, nodes, command_lookahead)


def _choose_exit(rng: np.random.Generator, options: list[int], k: int, turn_bias: float) -> int:
    """One of the exit directions ``options`` when arriving travelling ``k`` (see random_route)."""
    if turn_bias <= 0.0 or k not in options or len(options) == 1:
        return int(rng.choice(options))  # uniform, the draw the unbiased walk has always made
    weights = np.array([1.0 - turn_bias if d == k else 1.0 for d in options])
    return int(options[int(rng.choice(len(options), p=weights / weights.sum()))])


def trail(town: Town, rng: np.random.Generator, length_m: float, attempts: int = 200) -> tuple[list[int] | None, float]:
    """A node sequence of at least ``length_m`` m that never drives a lane twice.

    Random walks without U-turns that never reuse a directed road; a walk that runs out of unused
    exits is abandoned and a new one started, up to ``attempts`` times.

    Returns:
        (the nodes, or None when no walk got that long; the longest walk's length in m).
    """
    graph = lane_graph(town)
    longest = 0.0
    for _ in range(attempts):
        a = int(rng.integers(len(town.nodes)))
        k = int(rng.choice(sorted(town.neighbors[a])))
        nodes = [a, town.neighbors[a][k]]
        used = {(a, nodes[1])}
        total = graph.segment(a, nodes[1]).length       # m of lane path, as Route measures it
        while total < length_m:
            here = nodes[-1]
            options = sorted(d for d, m in town.neighbors[here].items() if d != (k + 2) % 4 and (here, m) not in used)
            if not options:
                break
            k = int(rng.choice(options))
            nxt = town.neighbors[here][k]
            used.add((here, nxt))
            total += graph.connector(nodes[-2], here, nxt).length + graph.segment(here, nxt).length
            nodes.append(nxt)
        longest = max(longest, total)
        if total >= length_m:
            return nodes, longest
    return None, longest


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
