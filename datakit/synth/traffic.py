"""Other vehicles: a pool that keeps traffic around the ego, ahead in its lane, oncoming, and across its junctions.

Vehicles drive on lane pieces (``lanes.py``) with an intelligent-driver model whose obstacles are
the vehicle ahead on their plan, red and yellow lights they can still stop for, the junction
when they must yield, crossing pedestrians and the ego when either stands in their path.

Junction right of way (for them and, through :meth:`Traffic.may_enter`, for the autopilot):

1. Nobody enters while a vehicle whose manoeuvre conflicts (``LaneGraph.conflicts``: crossing,
   merging, or diverging from one entry) is in the junction or committed to enter it. This is
   what clears a junction of late-yellow vehicles before the other axis moves.
2. Among vehicles that may go (green, or a light they can no longer stop for) a manoeuvre yields to
   a conflicting one of higher priority (straight, then right, then left; ties by approach) that is
   within ``12 m + yield_gap_s × speed`` of its stop line: a left turn waits for the oncoming.
3. Nobody enters without room on the exit road (no blocking the junction).

The pool: ``vehicles`` are alive at once. A vehicle farther than ``spawn_min_m`` from the ego that
no longer matters to it (not ahead on its route, not oncoming ahead, not heading for one of its
next junctions) is removed, and a new one is placed — ahead in the ego's lane, oncoming, or on a
road leading into one of the ego's next junctions — also farther than ``spawn_min_m``, beyond the
90 m the renderer draws vehicles to, so nothing pops into or out of a camera. Ids are never reused.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from datakit.errors import ConfigError
from datakit.schema import ROAD_OPTION
from datakit.synth.lanes import LaneGraph, Piece, lane_graph
from datakit.synth.lights import TrafficLights
from datakit.synth.pool import Pool
from datakit.synth.route import Route
from datakit.synth.town import Town

__all__ = ["TrafficConfig", "NPC", "Vehicle", "EgoState", "Traffic", "EGO_ID", "idm", "path_hit"]

EGO_ID = 0                     # actor id of the ego in junction bookkeeping (vehicles count up from 1)
_HARD_DECEL = 6.0              # m/s²: a vehicle that cannot stop before a line at this braking goes through
_DECISION_M = 45.0             # m before a stop line from which the right of way is checked
_CLAIM_S = 1.5                 # s: within this time of the stop line a vehicle that goes claims the junction
_CORRIDOR = 2.15               # m: centre line to obstacle centre within which the path is blocked
_EXIT_ROOM_M = 4.0             # m beyond a car's length that must be free on the exit road to enter
_RANK = {ROAD_OPTION["STRAIGHT"]: 0, ROAD_OPTION["RIGHT"]: 1, ROAD_OPTION["LEFT"]: 2, ROAD_OPTION["LANEFOLLOW"]: 0}


@dataclass
class TrafficConfig:
    """The vehicle pool around the ego."""

    vehicles: int = 10                  # vehicles alive at once (0: none besides explicit ones)
    spawn_min_m: float = 100.0          # m from the ego where vehicles appear and disappear (> 90 m drawn)
    lead_weight: float = 0.25           # relative share of new vehicles placed ahead in the ego's lane
    oncoming_weight: float = 0.4        # ... in the opposite lane ahead
    cross_weight: float = 0.35          # ... on roads into the ego's next junctions
    lead_every_m: float = 125.0         # m of the ego's route ahead per vehicle in its lane, at most: a
                                        # platoon of slower cars ahead would turn every light into a long queue
    spacing_m: float = 12.0             # m of lane per vehicle when placing them (capacity)
    cruise_range: tuple[float, float] = (4.5, 8.5)   # m/s, desired speeds drawn per vehicle
    varies_pace: bool = True            # now and then a new desired speed, sometimes a brief stop
    yield_gap_s: float = 3.0            # s: rule 2's time gap (docstring above)
    respawn_s: float = 1.0              # s between attempts when no spawn point is free

    def __post_init__(self) -> None:
        checks = [("vehicles", self.vehicles >= 0, "≥ 0"), ("lead_every_m", self.lead_every_m > 0, "> 0 m"),
                  ("spawn_min_m", self.spawn_min_m >= 90.0, "≥ 90 m (the renderer draws vehicles to 90 m)"),
                  ("spacing_m", self.spacing_m >= 8.0, "≥ 8 m"),
                  ("cruise_range", 0.0 < self.cruise_range[0] <= self.cruise_range[1], "0 < low ≤ high m/s"),
                  ("yield_gap_s", self.yield_gap_s >= 0.0, "≥ 0 s"), ("respawn_s", self.respawn_s > 0.0, "> 0 s")]
        weights = (self.lead_weight, self.oncoming_weight, self.cross_weight)
        checks.append(("lead_weight", min(weights) >= 0.0 and sum(weights) > 0.0,
                       "≥ 0 with a positive sum of weights"))
        for name, ok, expected in checks:
            if not ok:
                raise ConfigError(f"traffic option {name} must be {expected}, got {getattr(self, name)!r}")


@dataclass
class NPC:
    """A vehicle placed at the start on the ego's route (tests, scenarios): ahead in its lane, or oncoming."""

    s: float                         # m, route arc length of its centre
    cruise: float                    # m/s, desired speed
    speed: float = 0.0               # m/s
    color: tuple[int, int, int] = (40, 40, 160)  # BGR body colour
    length: float = 4.5              # m
    width: float = 1.9               # m
    height: float = 1.5              # m
    varies_pace: bool = True         # now and then picks a new cruise speed (incl. brief stops)
    oncoming: bool = False           # drives the route backwards in the opposite lane


@dataclass(eq=False)
class Vehicle:
    """One vehicle of the traffic: where it is on its plan of lane pieces and how it moves."""

    id: int                          # actor id (≥ 1, never reused)
    plan: list[int]                  # lane piece ids; plan[0] holds the vehicle's centre
    u: float                         # m, arc length of the centre along plan[0]
    cruise: float                    # m/s, desired speed
    speed: float = 0.0               # m/s
    color: tuple[int, int, int] = (40, 40, 160)  # BGR
    length: float = 4.5              # m
    width: float = 1.9               # m
    height: float = 1.5              # m
    braking: bool = False            # brake lights on (decelerating)
    varies_pace: bool = True
    stop_until: float = -1.0         # s, world time until which a brief stop lasts
    target: int = -1                 # cross traffic: the junction node of the ego's route it heads for
    entering: int = -1               # connector id it has claimed (rule 1) while still before the line
    prev: int = -1                   # the piece it left last (its rear may still be there)
    x: float = 0.0                   # m, world pose of the centre (updated every step)
    y: float = 0.0
    yaw: float = 0.0                 # rad


@dataclass
class EgoState:
    """What the traffic needs to know about the ego this step (built by the world)."""

    x: float
    y: float
    yaw: float
    speed: float                     # m/s
    route_s: float                   # m
    on_route: bool
    claims: tuple[int, int] | None = None         # (junction node, connector id or -1 = blocks all) it occupies
    approach: tuple[int, int, float] | None = None  # (node, connector, front-to-line m) of a junction it goes for


def idm(v: float, v0: float, obstacles: list[tuple[float, float]], amax: float = 2.0, b: float = 3.0,
        gap0: float = 2.5, headway: float = 1.2) -> float:
    """Intelligent-driver-model acceleration (m/s²) at speed ``v`` towards ``v0`` with (gap m, speed m/s) obstacles."""
    acc = amax * (1 - (v / max(v0, 0.1)) ** 4)
    for gap, v_lead in obstacles:
        s_star = gap0 + v * headway + v * (v - v_lead) / (2 * math.sqrt(amax * b))
        acc -= amax * (max(s_star, 0.0) / max(gap, 0.1)) ** 2
    return max(acc, -8.0)


def path_hit(path: np.ndarray, along: np.ndarray, centres: np.ndarray, reach: float) -> tuple[int, float]:
    """First obstacle centre within ``reach`` of the path: (its row, arc length of the path point), or (-1, inf)."""
    if len(centres) == 0 or len(path) == 0:
        return -1, math.inf
    d2 = ((path[:, None, :] - centres[None, :, :]) ** 2).sum(-1)            # (K, M)
    hit = d2 < reach * reach
    rows = np.flatnonzero(hit.any(axis=1))
    if len(rows) == 0:
        return -1, math.inf
    k = int(rows[0])
    return int(np.flatnonzero(hit[k])[0]), float(along[k])


class Traffic:
    """Every other vehicle of a world: how they drive (here) and where they come and go (``pool.py``).

    At the start as many vehicles are placed as fit (:func:`~datakit.synth.pool.vehicle_capacity`);
    the pool places the rest during the episode as room appears.
    :func:`~datakit.synth.scenario.eval_scenarios` refuses a scenario whose vehicles do not all fit.

    Args:
        town: the town.
        route: the ego's route.
        cfg: the traffic settings (pool size, speeds, right of way).
        lights: the town's lights.
        rng: this subsystem's own random generator.
        start_s: m, the ego's start on its route.
        specs: vehicles placed first on the route (they count towards ``cfg.vehicles``).
    """

    def __init__(self, town: Town, route: Route, cfg: TrafficConfig, lights: TrafficLights,
                 rng: np.random.Generator, start_s: float, specs: list[NPC] | None = None) -> None:
        self.town, self.route, self.cfg, self.lights, self.rng = town, route, cfg, lights, rng
        self.graph: LaneGraph = lane_graph(town)
        self.pieces: list[Piece] = self.graph.pieces
        self.reverse = self.graph.chain(route.nodes[::-1])                 # the opposite lane, as pieces
        self.reverse_at = {pid: i for i, pid in reversed(list(enumerate(self.reverse)))}  # piece → index
        self.vehicles: list[Vehicle] = []
        self._next_id = 1
        self.pool = Pool(self)
        self._occupancy: dict[int, list[Vehicle]] = {}
        self._inside: dict[int, list[tuple[int, int]]] = {}
        self._approaching: dict[int, list[tuple[int, int, float, float, tuple[int, int]]]] = {}
        for spec in specs or []:
            self._add_spec(spec)
        wanted = cfg.vehicles - len(self.vehicles)
        if wanted > 0:
            self.pool.place_initial(wanted, start_s)
        self._reindex()

    # ---- placement -----------------------------------------------------------------------
    def add(self, plan: list[int], u: float, speed: float, cruise: float | None = None, target: int = -1,
            **looks) -> Vehicle:
        """Place a vehicle on lane pieces ``plan`` at ``u`` m along ``plan[0]`` (scenarios, tests).

        Args:
            plan: lane piece ids to drive (extended at random when it runs short).
            u: m, arc length of its centre along ``plan[0]``.
            speed: m/s; negative draws 60-100 % of its desired speed.
            cruise: m/s desired speed (None: drawn from ``cruise_range``).
            target: junction node it heads for (cross traffic), else -1.
            **looks: other :class:`Vehicle` fields (colour, size, ``varies_pace``).
        """
        rng = self.rng
        tone = rng.integers(30, 230, 3)
        cruise = float(rng.uniform(*self.cfg.cruise_range)) if cruise is None else cruise
        speed = speed if speed >= 0 else cruise * float(rng.uniform(0.6, 1.0))
        v = Vehicle(self._next_id, plan, u, cruise, speed=speed,
                    color=(int(tone[0]), int(tone[1]), int(tone[2])), varies_pace=self.cfg.varies_pace, target=target)
        for k, val in looks.items():
            setattr(v, k, val)
        self._next_id += 1
        self._extend(v)
        self._pose(v)
        self.vehicles.append(v)
        return v

    def _add_spec(self, spec: NPC) -> None:
        looks = dict(color=spec.color, length=spec.length, width=spec.width, height=spec.height,
                     varies_pace=spec.varies_pace)
        j, u = self.route.piece_index(spec.s)
        if not spec.oncoming:
            self.add(list(self.route.piece_ids[j:]), u, spec.speed, spec.cruise, **looks)
            return
        i = len(self.reverse) - 1 - j                 # the same stretch of road, the other way
        twin = self.pieces[self.reverse[i]]
        self.add(list(self.reverse[i:]), max(0.0, twin.length - u), spec.speed, spec.cruise, **looks)

    # ---- queries -------------------------------------------------------------------------
    def route_s(self, v: Vehicle, near: float) -> float | None:
        """Route arc length of a vehicle on the ego's route (the placement nearest ``near``), else None."""
        offs = self.route.offsets(v.plan[0])
        if not offs:
            return None
        return min((o + v.u for o in offs), key=lambda s: abs(s - near))

    def lead(self, route_s: float, ego_half: float, max_gap: float) -> tuple[Vehicle | None, float | None]:
        """The nearest vehicle ahead in the ego's lane and the bumper-to-bumper gap (m), within ``max_gap``."""
        best, best_gap = None, math.inf
        for v in self.vehicles:
            for o in self.route.offsets(v.plan[0]):
                s = o + v.u
                gap = s - v.length / 2 - (route_s + ego_half)
                if s > route_s and gap <= max_gap and gap < best_gap:
                    best, best_gap = v, gap
        return (best, max(best_gap, 0.0)) if best is not None else (None, None)

    def positions(self) -> np.ndarray:
        """(V, 3) x, y m and speed m/s of every vehicle."""
        return np.array([(v.x, v.y, v.speed) for v in self.vehicles]).reshape(-1, 3)

    def may_enter(self, me: int, node: int, conn: int, approach: int, length: float = 4.6) -> bool:
        """Right of way (rules 1-3) for actor ``me`` entering junction ``node`` on connector ``conn``."""
        conflicts = self.graph.conflicts.get(conn, frozenset())
        for other, oc in self._inside.get(node, ()):
            if other != me and (oc < 0 or oc in conflicts):
                return False
        key = (_RANK.get(self.pieces[conn].command, 0), approach)
        for other, oc, dist, speed, okey in self._approaching.get(node, ()):
            # one approach's vehicles go in their lane's order, whatever their manoeuvres' ranks; a head
            # standing at its line is not coming (if it starts now, rule 1 makes it wait for us)
            if (other != me and okey[1] != approach and oc in conflicts and okey < key
                    and dist <= 12.0 + self.cfg.yield_gap_s * speed and (speed > 0.5 or dist > 6.0)):
                return False
        exit_piece = self.pieces[conn].successors[0]
        for w in self._occupancy.get(exit_piece, ()):
            # room for the whole car behind the last one, at a standstill gap, clear of the junction
            if w.u - w.length / 2 < length + _EXIT_ROOM_M and w.speed < 2.0 and w.id != me:
                return False
        return True

    def blockers(self, path: np.ndarray, along: np.ndarray, exclude: set[int]) -> tuple[float, float]:
        """Nearest vehicle (not in ``exclude``) standing in a path: (arc length m of the hit, its speed m/s)."""
        near = [v for v in self.vehicles if v.id not in exclude and len(path)
                and abs(v.x - path[0, 0]) + abs(v.y - path[0, 1]) < along[-1] + 10.0]
        if not near:
            return math.inf, 0.0
        centres = np.array([c for v in near for c in _circles(v.x, v.y, v.yaw)])
        row, s = path_hit(path, along, centres, _CORRIDOR)
        if row < 0:
            return math.inf, 0.0
        v = near[row // 3]
        return s - 1.0, v.speed

    # ---- step ----------------------------------------------------------------------------
    def step(self, dt: float, t: float, ego: EgoState, peds_xy: np.ndarray, peds_v: np.ndarray) -> None:
        """Advance every vehicle by ``dt`` (decisions on the state at the start of the step).

        Args:
            dt: s.
            t: s, world time at the start of the step.
            ego: the ego this step.
            peds_xy: (K, 2) m, pedestrians on the road.
            peds_v: (K, 2) m/s, their velocities.
        """
        self._junctions(ego, t)
        # where each pedestrian on the road is now and will be in 1.5 s: both block a path (only those
        # within 60 m of some vehicle can matter this step)
        peds: list[tuple[float, float]] = []
        if len(peds_xy) and self.vehicles:
            pts = np.concatenate([peds_xy, peds_xy + peds_v * 1.5])
            cars = np.array([(v.x, v.y) for v in self.vehicles])
            near = (np.abs(pts[:, None, :] - cars[None, :, :]).max(-1) < 60.0).any(axis=1)
            peds = [tuple(p) for p in pts[near].tolist()]
        accel = [self._accel(v, t, ego, peds) for v in self.vehicles]
        for v, acc in zip(self.vehicles, accel):
            v.braking = acc < -0.5
            v.speed = max(0.0, v.speed + acc * dt)
            self._advance(v, v.speed * dt)
        self.pool.maintain(t + dt, ego)
        self._reindex()

    def _reindex(self) -> None:
        occ: dict[int, list[Vehicle]] = {}
        for v in self.vehicles:
            occ.setdefault(v.plan[0], []).append(v)
        for lst in occ.values():
            lst.sort(key=lambda w: w.u)
        self._occupancy = occ

    def _junctions(self, ego: EgoState, t: float) -> None:
        """Who is in (or committed to) each junction, and who goes for one: rules 1 and 2's inputs."""
        inside: dict[int, list[tuple[int, int]]] = {}
        approaching: dict[int, list[tuple[int, int, float, float, tuple[int, int]]]] = {}
        for v in self.vehicles:
            p = self.pieces[v.plan[0]]
            if p.is_connector and p.junction:
                inside.setdefault(p.node, []).append((v.id, p.id))
            elif v.prev >= 0 and self.pieces[v.prev].is_connector and v.u < v.length / 2:
                q = self.pieces[v.prev]
                if q.junction:
                    inside.setdefault(q.node, []).append((v.id, q.id))
            if not p.is_connector and p.junction and len(v.plan) > 1:
                conn = v.plan[1]
                if v.entering == conn:
                    inside.setdefault(p.node, []).append((v.id, conn))
                dist = p.length - v.u - v.length / 2
                if dist < _DECISION_M and self._goes(p, dist, v.speed, t):
                    key = (_RANK.get(self.pieces[conn].command, 0), p.direction)
                    approaching.setdefault(p.node, []).append((v.id, conn, dist, v.speed, key))
        if ego.claims is not None:
            inside.setdefault(ego.claims[0], []).append((EGO_ID, ego.claims[1]))
        if ego.approach is not None:
            node, conn, dist = ego.approach
            key = (_RANK.get(self.pieces[conn].command, 0), self.pieces[conn].direction)
            approaching.setdefault(node, []).append((EGO_ID, conn, dist, ego.speed, key))
        # only the first vehicle of each approach can go next: yielding to one queued behind it would
        # wait for a car that itself waits (a deadlock), so rule 2 looks at the heads alone
        for node, entries in approaching.items():
            heads: dict[int, tuple[int, int, float, float, tuple[int, int]]] = {}
            for e in entries:
                if e[4][1] not in heads or e[2] < heads[e[4][1]][2]:
                    heads[e[4][1]] = e
            approaching[node] = list(heads.values())
        self._inside, self._approaching = inside, approaching

    def _goes(self, seg: Piece, dist: float, speed: float, t: float) -> bool:
        """True when the light lets a vehicle ``dist`` m before the line go (or it can no longer stop)."""
        state = self.lights.state(seg.node, seg.direction, t)
        return state == "green" or dist < speed * speed / (2 * _HARD_DECEL) - 0.5

    def _accel(self, v: Vehicle, t: float, ego: EgoState, peds: list[tuple[float, float]]) -> float:
        """IDM acceleration of one vehicle: leader, light and right of way, then ego and pedestrians in its path."""
        if v.varies_pace:
            self._vary_pace(v, t)
        obstacles: list[tuple[float, float]] = []
        horizon = max(40.0, v.speed * 4.0 + 15.0)
        ahead = -v.u                        # m from the centre back to the start of plan[j]
        curvature, leader = 0.0, False
        for j, pid in enumerate(v.plan):
            if ahead > horizon:
                break
            p = self.pieces[pid]
            if ahead < 15.0:
                curvature = max(curvature, p.max_curvature)
            for w in self._occupancy.get(pid, ()):
                if w is not v and (j > 0 or w.u > v.u):
                    obstacles.append((ahead + w.u - (w.length + v.length) / 2, w.speed))
                    leader = True
                    break
            if leader:
                break
            if not p.is_connector and p.junction and j + 1 < len(v.plan) and ahead + p.length > 0:
                dist = ahead + p.length - v.length / 2      # front bumper to the stop line
                if self._must_stop(v, p, v.plan[j + 1], dist, t):
                    obstacles.append((dist - 0.5, 0.0))
                    break
            ahead += p.length
        v0 = min(max(v.cruise, 0.1), math.sqrt(2.0 / max(curvature, 1e-3)))
        if v.speed > 0.05 or v0 > 0.1:
            obstacles += self._in_path(v, horizon, ego, peds)
        return idm(v.speed, v0, obstacles)

    def _must_stop(self, v: Vehicle, seg: Piece, conn: int, dist: float, t: float) -> bool:
        """At a stop line ``dist`` m ahead: stop for the light or to yield (claims the junction when going)."""
        can_stop = dist > v.speed * v.speed / (2 * _HARD_DECEL) - 0.5
        state = self.lights.state(seg.node, seg.direction, t)
        if state != "green" and can_stop:
            v.entering = -1     # a claim made on green but not used lapses with the light
            return True
        if dist > _DECISION_M:
            return False
        if v.entering != conn and not self.may_enter(v.id, seg.node, conn, seg.direction, v.length) and can_stop:
            return True
        if dist <= max(6.0, _CLAIM_S * v.speed) and v.entering != conn:
            v.entering = conn
            self._inside.setdefault(seg.node, []).append((v.id, conn))
        return False

    def _in_path(self, v: Vehicle, horizon: float, ego: EgoState,
                 peds: list[tuple[float, float]]) -> list[tuple[float, float]]:
        """The ego or a crossing pedestrian standing in the vehicle's path ahead, as IDM obstacles."""
        c, s, reach2 = math.cos(v.yaw), math.sin(v.yaw), (horizon + 5.0) ** 2
        x0, y0 = v.x, v.y
        # within reach and not behind (inlined: this runs for every vehicle and step)
        dx, dy = ego.x - x0, ego.y - y0
        ego_near = (dx * dx + dy * dy < reach2 and dx * c + dy * s > -4.0
                    and self._by_plan(v, horizon, ego.x, ego.y, _CORRIDOR + 1.5))
        close = []
        for p in peds:
            dx, dy = p[0] - x0, p[1] - y0
            if (dx * dx + dy * dy < reach2 and dx * c + dy * s > -4.0
                    and self._by_plan(v, horizon, p[0], p[1], _CORRIDOR)):
                close.append(p)
        if not ego_near and not close:
            return []
        piece = self.pieces[v.plan[0]]
        if not piece.is_connector and piece.length - v.u >= horizon:
            hit = lambda pts: _straight_hit(v.x, v.y, c, s, pts, horizon)  # noqa: E731 - the path is a line
        else:
            path, along = self._path_ahead(v, horizon)
            hit = lambda pts: path_hit(path, along, np.array(pts), _CORRIDOR)[1]  # noqa: E731
        out = []
        if ego_near:
            at = hit(_circles(ego.x, ego.y, ego.yaw))
            if math.isfinite(at):  # the ego's speed along this heading: following it is not braking for a wall
                out.append((at - v.length / 2 - 1.0, max(0.0, ego.speed * math.cos(ego.yaw - v.yaw))))
        if close:
            at = hit(close)
            if math.isfinite(at):
                out.append((at - v.length / 2 - 1.0, 0.0))
        return out

    def _by_plan(self, v: Vehicle, horizon: float, x: float, y: float, reach: float) -> bool:
        """True when (x, y) lies within ``reach`` of the bounding box of a piece of the plan ahead (cheap test)."""
        ahead = -v.u
        for pid in v.plan:
            if ahead > horizon:
                return False
            x0, y0, x1, y1 = self.pieces[pid].bbox
            if x0 - reach <= x <= x1 + reach and y0 - reach <= y <= y1 + reach:
                return True
            ahead += self.pieces[pid].length
        return False

    def _path_ahead(self, v: Vehicle, horizon: float) -> tuple[np.ndarray, np.ndarray]:
        """Points (K, 2) about 1 m apart on the vehicle's plan from its centre to ``horizon``, and their arc lengths."""
        parts, alongs, ahead = [], [], -v.u
        for pid in v.plan:
            if ahead > horizon:
                break
            p = self.pieces[pid]
            i0 = bisect.bisect_left(p._s, -ahead) if ahead < 0 else 0
            parts.append(p.xy[i0::4])
            alongs.append(p.s[i0::4] + ahead)
            ahead += p.length
        path, along = np.concatenate(parts), np.concatenate(alongs)
        keep = along <= horizon
        return path[keep], along[keep]

    def _vary_pace(self, v: Vehicle, t: float) -> None:
        """About every 25 s pick a new cruise speed; one change in five is a brief stop (2-6 s)."""
        if v.stop_until >= 0.0:
            if t >= v.stop_until:
                v.stop_until, v.cruise = -1.0, float(self.rng.uniform(*self.cfg.cruise_range))
            return
        p = self.pieces[v.plan[0]]
        if p.is_connector or p.length - v.u < 25.0:
            return  # never stop in or just before a junction
        if self.rng.random() < 0.004:
            if self.rng.random() < 0.2:
                v.cruise, v.stop_until = 0.0, t + float(self.rng.uniform(2.0, 6.0))
            else:
                v.cruise = float(self.rng.uniform(*self.cfg.cruise_range))

    def _advance(self, v: Vehicle, ds: float) -> None:
        v.u += ds
        while v.u > self.pieces[v.plan[0]].length and len(v.plan) > 1:
            v.u -= self.pieces[v.plan[0]].length
            v.prev = v.plan.pop(0)
            v.entering = -1
            self._extend(v)
        self._pose(v)

    def _extend(self, v: Vehicle) -> None:
        """Keep a few pieces planned: after the given plan, a random exit at every node (no U-turns)."""
        while len(v.plan) < 4:
            nxt = self.pieces[v.plan[-1]].successors
            v.plan.append(nxt[int(self.rng.integers(len(nxt)))] if len(nxt) > 1 else nxt[0])

    def _pose(self, v: Vehicle) -> None:
        v.x, v.y, v.yaw = self.pieces[v.plan[0]].pose(v.u)

def _straight_hit(x: float, y: float, c: float, s: float, centres: list[tuple[float, float]], horizon: float) -> float:
    """:func:`path_hit` for a straight path from (x, y) along (c, s): arc length where the corridor meets a centre."""
    best = math.inf
    for px, py in centres:
        dx, dy = px - x, py - y
        lat = -dx * s + dy * c
        if abs(lat) < _CORRIDOR:
            along = dx * c + dy * s - math.sqrt(_CORRIDOR * _CORRIDOR - lat * lat)
            if -_CORRIDOR <= along <= horizon:
                best = min(best, max(along, 0.0))
    return best


def _circles(x: float, y: float, yaw: float) -> list[tuple[float, float]]:
    """A car's footprint as three circles along its length (centre, ±1.5 m): cheap path tests."""
    c, s = math.cos(yaw), math.sin(yaw)
    return [(x + 1.5 * c, y + 1.5 * s), (x, y), (x - 1.5 * c, y - 1.5 * s)]

