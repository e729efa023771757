"""The traffic's pool: where vehicles stand at the start, which ones go, and where new ones appear.

The pool keeps ``TrafficConfig.vehicles`` vehicles around the ego. At the start they stand on free
spots along its route (:func:`placement_slots`, ``spacing_m`` of lane each): *lead* (ahead in its
lane), *oncoming* (the opposite lane) and *cross* (roads into its junctions from the side). Later,
a vehicle farther than ``spawn_min_m`` from the ego that no longer matters to it is removed and a
new one placed, also farther than ``spawn_min_m`` — beyond the 90 m the renderer draws vehicles
to, so nothing pops into or out of a camera. When the lane ahead of the ego is empty, the farthest
vehicle out of view gives its place to a new, slower lead, so there is always traffic to catch up with.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from datakit.synth.lanes import LaneGraph, lane_graph
from datakit.synth.route import Crossing, Route
from datakit.synth.town import Town

if TYPE_CHECKING:
    from datakit.synth.traffic import EgoState, Traffic, TrafficConfig, Vehicle

__all__ = ["Pool", "placement_slots", "vehicle_capacity", "cross_arms"]


class Pool:
    """The placement decisions of one :class:`~datakit.synth.traffic.Traffic` (it owns its vehicles).

    Args:
        traffic: the traffic whose vehicles this pool places and removes.
    """

    def __init__(self, traffic: Traffic) -> None:
        self.tr = traffic                                   # its vehicles, add() and route_s() change
        self.cfg, self.rng, self.route = traffic.cfg, traffic.rng, traffic.route
        self.town, self.graph, self.pieces = traffic.town, traffic.graph, traffic.pieces
        self.reverse, self.reverse_at = traffic.reverse, traffic.reverse_at
        self._next_try = 0.0   # s, world time of the next placement attempt
        self._last_exit: dict[int, float] = {}   # node → m, the route's last exit from a crossing of it
        for c in self.route.crossings:
            self._last_exit[c.node] = max(self._last_exit.get(c.node, -math.inf), c.s_exit)

    def place_initial(self, count: int, start_s: float) -> None:
        """Place up to ``count`` vehicles (as many as :func:`vehicle_capacity` allows; the pool tops up later)."""
        slots = placement_slots(self.graph, self.route, start_s, self.cfg.spacing_m)
        roles = ("lead", "oncoming", "cross")
        weights = dict(zip(roles, (self.cfg.lead_weight, self.cfg.oncoming_weight, self.cfg.cross_weight)))
        leads = _lead_cap(self.route, start_s, self.cfg.lead_every_m)
        for _ in range(count):
            if leads <= 0:
                slots["lead"] = []
            live = [r for r in roles if slots[r] and weights[r] > 0] or [r for r in roles if slots[r]]
            if not live:
                return
            w = np.array([max(weights[r], 1e-6) for r in live])
            role = live[int(self.rng.choice(len(live), p=w / w.sum()))]
            pid, u, target = slots[role].pop(int(self.rng.integers(len(slots[role]))))
            if role == "lead":
                leads -= 1
                plan = list(self.route.piece_ids[self.route.piece_ids.index(pid):])
            elif role == "oncoming":
                plan = list(self.reverse[self.reverse_at[pid]:])
            else:
                plan = [pid]
            self.tr.add(plan, u, -1.0, target=target)

    def maintain(self, t: float, ego: EgoState) -> None:
        """Remove vehicles that no longer matter (out of view) and place one new vehicle per step when short.

        When the pool is full but nothing is ahead in the ego's lane, the farthest vehicle out of view
        that is not ahead in its lane gives its place to a new lead vehicle: there should always be
        traffic to catch up with.
        """
        far = self.cfg.spawn_min_m
        self.tr.vehicles[:] = [v for v in self.tr.vehicles
                               if math.hypot(v.x - ego.x, v.y - ego.y) <= far or self._relevant(v, ego)]
        if t < self._next_try:
            return
        if len(self.tr.vehicles) >= self.cfg.vehicles:
            self._next_try = t + self.cfg.respawn_s     # a full pool is looked at once per respawn_s
            if self.cfg.vehicles == 0 or self._leads_ahead(ego, 200.0) or self.cfg.lead_weight == 0:
                return
            spare = [v for v in self.tr.vehicles if math.hypot(v.x - ego.x, v.y - ego.y) > far
                     and not ((s := self.tr.route_s(v, ego.route_s)) is not None and s > ego.route_s)]
            spot = self._spot("lead", ego) if spare else None
            if spot is None:
                return
            drop = max(spare, key=lambda v: (math.hypot(v.x - ego.x, v.y - ego.y), v.id))
            self.tr.vehicles.remove(drop)
            self.tr.add(*spot)
            return
        roles = ("lead", "oncoming", "cross")
        w = np.array([self.cfg.lead_weight, self.cfg.oncoming_weight, self.cfg.cross_weight])
        first = int(self.rng.choice(3, p=w / w.sum()))
        for role in (roles[first], *(r for r in roles if r != roles[first])):
            spot = self._spot(role, ego)
            if spot is not None:
                self.tr.add(*spot)
                return
        self._next_try = t + self.cfg.respawn_s

    def _relevant(self, v: Vehicle, ego: EgoState) -> bool:
        """Still matters to the ego: ahead in its lane, oncoming ahead, or heading for one of its next junctions."""
        s = self.tr.route_s(v, ego.route_s)
        if s is not None and ego.route_s < s < ego.route_s + 400.0:
            return True
        i = self.reverse_at.get(v.plan[0])
        if i is not None:
            j = len(self.reverse) - 1 - i
            s_twin = self.route.piece_s[min(j + 1, len(self.route.piece_s) - 1)] - v.u
            if s_twin > ego.route_s:
                return True
        if v.target >= 0:
            heading = any(self.pieces[pid].is_connector and self.pieces[pid].node == v.target for pid in v.plan[:3])
            return heading and self._last_exit.get(v.target, -math.inf) > ego.route_s   # a crossing there is ahead
        return False

    def _leads_ahead(self, ego: EgoState, within: float) -> int:
        """Vehicles ahead in the ego's lane within ``within`` m of route."""
        return sum(1 for v in self.tr.vehicles if (s := self.tr.route_s(v, ego.route_s)) is not None
                   and ego.route_s < s < ego.route_s + within)

    def _free(self, pid: int, u: float) -> bool:
        """No vehicle within ``spacing_m`` of (piece, u), counting the pieces just before and after."""
        sp = self.cfg.spacing_m
        for w in self.tr.vehicles:
            if w.plan[0] == pid and abs(w.u - u) < sp:
                return False
            if w.prev == pid and w.u < sp or (len(w.plan) > 1 and w.plan[1] == pid and u < sp):
                return False
        return True

    def _out_of_view(self, pid: int, u: float, ego: EgoState) -> bool:
        x, y, _ = self.pieces[pid].pose(u)
        return math.hypot(x - ego.x, y - ego.y) > self.cfg.spawn_min_m

    def _spot(self, role: str, ego: EgoState) -> tuple[list[int], float, float, float | None, int] | None:
        """Where a new vehicle of ``role`` can appear out of view: ``add`` arguments, or None."""
        rng = self.rng
        if role == "lead" and self._leads_ahead(ego, 300.0) >= 300.0 / self.cfg.lead_every_m:
            return None
        if role in ("lead", "oncoming"):
            # the nearest free spot just out of view: the ego meets it soon (a lead is caught up with)
            jitter = float(rng.uniform(0.0, 8.0))
            for s in (ego.route_s + jitter + np.arange(self.cfg.spawn_min_m, 300.0, 4.0)).tolist():
                if s >= self.route.length - 10.0:
                    break
                j, u = self.route.piece_index(s)
                pid = self.route.piece_ids[j]
                p = self.pieces[pid]
                if p.is_connector or not 4.0 <= u <= p.length - 4.0:
                    continue
                if role == "oncoming":
                    i = len(self.reverse) - 1 - j
                    pid, u = self.reverse[i], p.length - u
                    plan = list(self.reverse[i:])
                else:
                    plan = list(self.route.piece_ids[j:])
                if self._out_of_view(pid, u, ego) and self._free(pid, u):
                    lo, hi = self.cfg.cruise_range
                    # a new lead drives the slower half of the speeds, so the ego catches up with it
                    cruise = float(rng.uniform(lo, (lo + hi) / 2)) if role == "lead" else None
                    return plan, u, -1.0, cruise, -1
            return None
        ahead = [c for c in self.route.crossings if c.junction and c.s_entry > ego.route_s + 15.0][:3]
        for c in [ahead[i] for i in rng.permutation(len(ahead))]:
            arms = self._cross_arms(c)
            for arm in [arms[i] for i in rng.permutation(len(arms))]:
                found = self._upstream(arm, c.node, ego)
                if found is not None:
                    return found[0], found[1], -1.0, None, c.node
        return None

    def _upstream(self, arm: int, node: int, ego: EgoState) -> tuple[list[int], float] | None:
        """A free spot out of view on the roads leading through ``arm`` into ``node`` (≤ 200 m of lane)."""
        plan = [self.graph.segments[(arm, node)]]
        back, here, after = 0.0, arm, node
        while back < 200.0:
            p = self.pieces[plan[0]]
            for u in np.arange(p.length - 6.0, 3.0, -6.0).tolist():
                if self._out_of_view(plan[0], u, ego) and self._free(plan[0], u):
                    return list(plan), u
            back += p.length
            options = [m for _, m in sorted(self.town.neighbors[here].items()) if m != after]
            prev = options[int(self.rng.integers(len(options)))]
            plan = [self.graph.segments[(prev, here)], self.graph.connectors[(prev, here, after)], *plan]
            back += self.pieces[plan[1]].length
            here, after = prev, here
        return None

    def _cross_arms(self, c: Crossing) -> list[int]:
        return cross_arms(self.town, self.graph, c)


def cross_arms(town: Town, graph: LaneGraph, c: Crossing) -> list[int]:
    """Neighbours of a route junction whose roads lead into it across the ego's path (not its way in or out)."""
    ego_in, _, ego_out = graph.pieces[c.piece].nodes
    return [m for _, m in sorted(town.neighbors[c.node].items()) if m not in (ego_in, ego_out)]


def placement_slots(graph: LaneGraph, route: Route, start_s: float,
                    spacing_m: float) -> dict[str, list[tuple[int, float, int]]]:
    """Where vehicles can stand at the start, ``spacing_m`` apart: role → [(piece id, u m, target node)].

    ``lead``: the ego's lane from 15 m ahead of its start; ``oncoming``: the opposite lane of the same
    roads; ``cross``: the roads leading into each junction of the route from the side.
    """
    pieces, out = graph.pieces, {"lead": [], "oncoming": [], "cross": []}
    used: set[int] = set()
    for j, pid in enumerate(route.piece_ids):
        p = pieces[pid]
        if p.is_connector or pid in used:
            continue
        used.add(pid)
        s0 = route.piece_s[j]
        for u in np.arange(4.0, p.length - 3.0, spacing_m).tolist():
            if s0 + u >= start_s + 15.0:
                out["lead"].append((pid, u, -1))
        twin = graph.segments[(p.nodes[1], p.nodes[0])]
        if twin not in used:
            used.add(twin)
            for u in np.arange(4.0, p.length - 3.0, spacing_m).tolist():
                if s0 + p.length - u >= start_s + 15.0:
                    out["oncoming"].append((twin, u, -1))
    for c in route.crossings:
        if not c.junction:
            continue
        for arm in cross_arms(graph.town, graph, c):
            pid = graph.segments[(arm, c.node)]
            if pid in used:
                continue
            used.add(pid)
            for u in np.arange(pieces[pid].length - 6.0, 3.0, -spacing_m).tolist():
                out["cross"].append((pid, u, c.node))
    return out


def _lead_cap(route: Route, start_s: float, lead_every_m: float) -> int:
    """Vehicles placed at the start ahead in the ego's lane, at most (one per ``lead_every_m``)."""
    return max(1, int((route.length - start_s) / lead_every_m))


def vehicle_capacity(town: Town, route: Route, start_s: float, cfg: TrafficConfig) -> int:
    """How many vehicles :class:`~datakit.synth.traffic.Traffic` can place at the start around ``route``."""
    slots = placement_slots(lane_graph(town), route, start_s, cfg.spacing_m)
    return (min(len(slots["lead"]), _lead_cap(route, start_s, cfg.lead_every_m)) + len(slots["oncoming"])
            + len(slots["cross"]))
