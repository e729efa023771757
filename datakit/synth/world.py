"""The simulated world: ego kinematics, traffic lights, traffic, pedestrians, sensors, events and route progress.

``World.step(control)`` advances the simulation by ``dt`` and returns an :class:`Observation`
(the measurement record of the new frame, without images); the autopilot or a trained policy
supplies the control. Events follow what driving benchmarks count: collisions (typed: vehicle,
pedestrian, static), running a red light, leaving the drivable area, invading the opposite lane
and leaving the route. ``world.event_log`` holds each infraction once (collisions deduplicated as
CARLA's CollisionTest does, see ``events.py``); ``progress`` and ``infractions`` expose route
completion and counts for closed-loop evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from datakit.schema import F
from datakit.synth.events import CollisionFilter, Events, Infractions, WorldEvent
from datakit.synth.lights import LightTiming, TrafficLights
from datakit.synth.route import Crossing, Route
from datakit.synth.town import JUNCTION_HALF, LANE_WIDTH, Town
from datakit.synth.traffic import EGO_ID, NPC, EgoState, Traffic, TrafficConfig, Vehicle, path_hit
from datakit.synth.vehicle import Control, KinematicBicycle, VehicleParams, VehicleState
from datakit.synth.walkers import PEDESTRIAN_RADIUS, Pedestrians, WalkerConfig

__all__ = ["WorldConfig", "TrafficLights", "NPC", "Vehicle", "Events", "Infractions", "WorldEvent", "Observation",
           "World", "GEO_REFERENCE"]

GRAVITY = 9.81              # m/s²
EARTH_RADIUS = 6378137.0    # m, as in docs/raw-log-format.md
GEO_REFERENCE = {"lat": 49.0, "lon": 8.4, "alt": 110.0}  # deg, deg, m: origin of the GNSS projection

# sub-field names of the measurement record (docs/raw-log-format.md)
_ROT = ("roll", "pitch", "yaw")
_CTRL = ("steer", "throttle", "brake")
_ON_LANE_M = 2.5            # m from the lane centre within which the ego occupies its route's junction manoeuvre
_CORRIDOR = 2.15            # m, as traffic.py: path centre line to an obstacle's centre
# Off road = more than this share of the ego's footprint off the drivable area: the threshold of CARLA's
# CoRL 2017 driving benchmark (its ``intersection_offroad`` metric, threshold 0.3), which CARLA-based
# papers measure off-road with. A wheel over the curb in a tight corner is not off road.
OFF_ROAD_AREA = 0.3
# The footprint is sampled on this grid (along × across the ego, cell centres) to measure that share.
_FOOTPRINT_GRID = (8, 4)


@dataclass
class WorldConfig:
    """Simulation settings of one world (one episode)."""

    dt: float = 0.1                  # s per step (frame)
    light_green_s: float = 7.0       # s of green per approach axis
    light_yellow_s: float = 2.0      # s
    light_all_red_s: float = 1.0     # s, both axes red between phases
    light_range_m: float = 45.0      # m: a light is reported when its stop line is this close ahead
    light_trigger_m: float = 20.0    # m: affects_ego when the stop line is this close ahead
    lead_range_m: float = 100.0      # m: farther vehicles are not a lead vehicle (null)
    route_tolerance_m: float = 4.0   # m off the route beyond which progress stops (a route deviation)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)   # other vehicles
    walkers: WalkerConfig = field(default_factory=WalkerConfig)     # pedestrians
    accel_noise: float = 0.08        # m/s², IMU accelerometer white noise (1σ)
    gyro_noise: float = 0.003        # rad/s, IMU gyroscope white noise (1σ)
    compass_noise: float = 0.01      # rad, compass white noise (1σ)
    gnss_noise_m: float = 0.4        # m, GNSS horizontal white noise (1σ)
    gnss_alt_noise_m: float = 0.8    # m, GNSS vertical white noise (1σ)

    def __post_init__(self) -> None:
        from datakit.errors import ConfigError
        for name in ("dt", "light_green_s", "light_yellow_s", "light_range_m", "lead_range_m", "route_tolerance_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"WorldConfig.{name} must be > 0, got {getattr(self, name)!r}")

    @property
    def light_timing(self) -> LightTiming:
        return LightTiming(self.light_green_s, self.light_yellow_s, self.light_all_red_s)


@dataclass
class Observation:
    """The world's state at one frame: everything of the measurement record except images."""

    frame: int
    timestamp: float                      # s
    ego: VehicleState
    control: Control                      # control applied *from* this frame (set by the caller)
    command: int                          # RoadOption
    route: np.ndarray                     # (20, 2) m, upcoming route waypoints, world
    route_options: dict[str, np.ndarray]  # manoeuvre → (n, 2) m, world: each exit of the next junction (Route.options)
    light_state: str                      # red | yellow | green | none
    light_affects_ego: bool
    light_node: int | None                # junction of the reported light
    lead_distance: float | None           # m, bumper to bumper along the route; None = no lead
    events: Events
    imu_accel: tuple[float, float, float]  # m/s², body frame, incl. gravity, noisy
    imu_gyro: tuple[float, float, float]   # rad/s, noisy
    compass: float                         # rad, clockwise from north, noisy
    gnss: tuple[float, float, float]       # lat deg, lon deg, alt m, noisy
    route_s: float                         # m, ego arc length on the route
    route_lateral: float                   # m, signed offset from the lane centre (left +)

    def to_measurement(self) -> dict:
        """The measurement record (docs/raw-log-format.md, field names from ``schema.F``)."""
        e = self.ego
        r6 = lambda v: round(float(v), 6)  # noqa: E731 - fixed precision keeps files byte-stable
        return {
            F.FRAME: self.frame,
            F.TIMESTAMP: r6(self.timestamp),
            F.LOCATION: [r6(e.x), r6(e.y), 0.0],
            F.ROTATION: dict(zip(_ROT, (0.0, 0.0, r6(math.degrees(e.yaw))))),
            F.SPEED: r6(e.speed),
            F.VELOCITY: [r6(e.vx), r6(e.vy), 0.0],
            F.IMU: {"accelerometer": [r6(v) for v in self.imu_accel],
                    "gyroscope": [r6(v) for v in self.imu_gyro],
                    "compass": r6(self.compass)},
            F.GNSS: {"lat": round(self.gnss[0], 10), "lon": round(self.gnss[1], 10), "alt": r6(self.gnss[2])},
            F.CONTROL: dict(zip(_CTRL, (r6(self.control.steer), r6(self.control.throttle), r6(self.control.brake)))),
            F.COMMAND: int(self.command),
            F.ROUTE: _rounded_points(self.route),
            F.ROUTE_OPTIONS: {k: _rounded_points(v) for k, v in self.route_options.items()},
            F.TRAFFIC_LIGHT: {"state": self.light_state, "affects_ego": bool(self.light_affects_ego)},
            F.LEAD_VEHICLE: {"distance": None if self.lead_distance is None else r6(self.lead_distance)},
            F.EVENTS: self.events.to_dict(),
        }


def _rounded_points(xy: np.ndarray) -> list[list[float]]:
    """World points (n, 2) as the record's [x, y, 0.0] lists, rounded as ``to_measurement`` rounds (6 digits)."""
    return [[round(x, 6), round(y, 6), 0.0] for x, y in xy.tolist()]


def _obb_overlap(a: tuple[float, float, float, float, float], b: tuple[float, float, float, float, float]) -> bool:
    """Separating-axis test of two oriented rectangles (x, y, yaw, length, width)."""
    axes, corners = [], []
    for x, y, yaw, ln, wd in (a, b):
        c, s = math.cos(yaw), math.sin(yaw)
        axes += [(c, s), (-s, c)]
        corners.append([(x + c * dx - s * dy, y + s * dx + c * dy)
                        for dx, dy in ((ln / 2, wd / 2), (ln / 2, -wd / 2), (-ln / 2, -wd / 2), (-ln / 2, wd / 2))])
    for ax, ay in axes:
        pa = [px * ax + py * ay for px, py in corners[0]]
        pb = [px * ax + py * ay for px, py in corners[1]]
        if max(pa) < min(pb) or max(pb) < min(pa):
            return False
    return True


def _footprint_cells(p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame (forward, left) centres of the ``_FOOTPRINT_GRID`` cells of a vehicle's footprint, m."""
    n_lon, n_lat = _FOOTPRINT_GRID
    lon = (np.arange(n_lon) + 0.5) / n_lon * p.length - p.length / 2       # (n_lon,) m, cell centres
    lat = (np.arange(n_lat) + 0.5) / n_lat * p.width - p.width / 2         # (n_lat,) m
    dx, dy = np.meshgrid(lon, lat, indexing="ij")                           # (n_lon, n_lat) each
    return dx, dy


class World:
    """One episode of the synthetic town.

    Args:
        town: the town.
        route: the route the ego is asked to follow; the ego starts on it at ``start_s``.
        cfg: simulation settings (traffic and pedestrians included).
        rng: random generator; the lights, the traffic and the pedestrians each get their own
            stream drawn from it, the sensor noise uses it directly.
        npcs: vehicles placed first on the route (ahead, or oncoming); the pool
            (``cfg.traffic.vehicles``) fills up the rest.
        start_s: m, arc length of the ego's start on the route.
        start_speed: m/s.
        params: ego vehicle parameters.

    Raises:
        ConfigError: the requested pedestrians do not fit on the sidewalks.
    """

    def __init__(self, town: Town, route: Route, cfg: WorldConfig, rng: np.random.Generator,
                 npcs: list[NPC] | None = None, start_s: float = 2.0, start_speed: float = 0.0,
                 params: VehicleParams | None = None) -> None:
        self.town, self.route, self.cfg, self.rng = town, route, cfg, rng
        # separate streams: how often the traffic draws does not move the sensor noise, and back
        seeds = rng.integers(0, 2**63, size=3)
        self.lights = TrafficLights(town, cfg.light_timing, np.random.default_rng(seeds[0]))
        self.model = KinematicBicycle(params)
        self.params = self.model.p
        x, y = route.point_at(start_s)
        self.ego = KinematicBicycle.at_rest(float(x), float(y), route.heading_at(start_s), start_speed)
        self.frame, self.time = 0, 0.0
        self.route_s, self.route_lateral = route.locate(np.array([x, y]))
        self.progress_m = self.route_s          # furthest arc length reached while on the route
        self.start_s = self.route_s
        self.distance_m = 0.0                   # odometer, m
        self.traffic = Traffic(town, route, cfg.traffic, self.lights, np.random.default_rng(seeds[1]),
                               self.route_s, npcs)
        self.walkers = Pedestrians(town, cfg.walkers, np.random.default_rng(seeds[2]), route.nodes)
        self.event_log: list[WorldEvent] = []
        self.infractions = Infractions()
        self._collisions = CollisionFilter()
        self._prev = {"off_road": False, "lane_invasion": False, "route_deviation": False}
        self._passed_stops: set[int] = set()    # crossing indices whose stop line the ego has passed
        self._junction_xy = town.nodes[town.junctions] if town.junctions else np.zeros((0, 2))
        self._junction_ids = list(town.junctions)
        self._footprint = _footprint_cells(self.params)
        # 1σ of accelerometer x, y, z, gyroscope x, y, z, compass, GNSS x, y, altitude (the order of _observe)
        self._noise_scales = np.array([cfg.accel_noise] * 3 + [cfg.gyro_noise] * 3
                                      + [cfg.compass_noise, cfg.gnss_noise_m, cfg.gnss_noise_m, cfg.gnss_alt_noise_m])
        self.observation = self._observe(Events())

    # ---- public ---------------------------------------------------------------------------
    @property
    def npcs(self) -> list[Vehicle]:
        """The other vehicles now (``Vehicle``: pose ``x``, ``y``, ``yaw``, ``speed``, size, colour, id)."""
        return self.traffic.vehicles

    @property
    def goal_s(self) -> float:
        """Arc length of the ego's centre when its front bumper is 1 m before the route end."""
        return self.route.length - self.params.length / 2 - 1.0

    @property
    def completion(self) -> float:
        """Fraction of the route from the start point to the goal driven, in [0, 1]."""
        return min(1.0, max(0.0, (self.progress_m - self.start_s) / max(self.goal_s - self.start_s, 1e-9)))

    @property
    def done(self) -> bool:
        """True once the ego has reached the end of its route."""
        return self.progress_m >= self.goal_s

    def metrics(self) -> dict[str, float | int]:
        """Route completion, km driven, the event-log counts, and the paper's infractions per km.

        ``infractions`` counts what the paper's IN/km counts: collisions with vehicles or
        pedestrians, lane invasions and off-road events (not red lights, not static collisions).
        """
        km = self.distance_m / 1000.0
        inf = self.infractions
        total = inf.collisions_vehicle + inf.collisions_pedestrian + inf.lane_invasions + inf.off_road
        return {"route_completion": self.completion, "distance_km": km, **inf.to_dict(), "infractions": total,
                "infractions_per_km": total / km if km > 0 else 0.0}

    def light_ahead(self, s_front: float) -> tuple[Crossing | None, float, str]:
        """The next junction light on the route ahead of ``s_front``: (crossing, distance m, state)."""
        c = self.route.next_crossing(s_front)
        if c is None:
            return None, math.inf, "none"
        return c, c.s_entry - s_front, self.lights.state(c.node, c.approach, self.time)

    def lead(self) -> tuple[Vehicle | None, float | None]:
        """The nearest vehicle ahead in the ego's lane within range, and the bumper-to-bumper gap (m)."""
        if abs(self.route_lateral) >= self.cfg.route_tolerance_m:
            return None, None
        return self.traffic.lead(self.route_s, self.params.length / 2, self.cfg.lead_range_m)

    def npc_pose(self, n: Vehicle) -> tuple[float, float, float]:
        """World (x, y, yaw) of a vehicle."""
        return n.x, n.y, n.yaw

    def pedestrian_poses(self) -> np.ndarray:
        """(P, 3) world x, y, yaw of the pedestrians now."""
        return self.walkers.poses()

    def junction_wait(self) -> float | None:
        """Front-to-stop-line distance (m) when the ego must yield at the next junction, else None.

        The right of way of ``traffic.py`` (conflicting vehicles in the junction, priority to the
        oncoming for a left turn, room on the exit road) as it applies to the ego; lights are the
        caller's own business (see :meth:`light_ahead`).
        """
        s_front = self.route_s + self.params.length / 2
        c = self.route.next_crossing(s_front)
        if c is None or c.s_entry - s_front > 45.0:
            return None
        if self.traffic.may_enter(EGO_ID, c.node, c.piece, c.approach, self.params.length):
            return None
        return c.s_entry - s_front

    def obstacles_ahead(self, horizon: float) -> list[tuple[float, float]]:
        """Crossing pedestrians and vehicles (not in the ego's lane) on the route within ``horizon`` m.

        Returns:
            (gap m from the front bumper, speed m/s along the route) per obstacle, nearest first.
        """
        r, half = self.route, self.params.length / 2
        i0, i1 = r.index_at(self.route_s), r.index_at(self.route_s + horizon) + 1
        path, along = r.xy[i0:i1:4], r.s[i0:i1:4] - self.route_s
        out = []
        _, xy, v = self.walkers.crossing()
        if len(xy):
            row, s = path_hit(path, along, np.concatenate([xy, xy + v * 1.5]), _CORRIDOR)
            if row >= 0:
                out.append((s - half - 1.0, 0.0))
        in_lane = {w.id for w in self.traffic.vehicles if r.offsets(w.plan[0])}
        s, speed = self.traffic.blockers(path, along, in_lane)
        if math.isfinite(s):
            out.append((s - half, speed))
        return sorted(out)

    def step(self, control: Control) -> Observation:
        """Apply ``control`` for one ``dt``, move the traffic and pedestrians, detect events, observe.

        Args:
            control: driver inputs (clamped to their ranges).

        Returns:
            The observation of the new frame. The previous frame's observation gets ``control`` as
            the control applied from it; the new one holds zeros until the caller sets the control
            it applies next (the writer does, so each record carries the control applied at it).
        """
        dt = self.cfg.dt
        before = self.ego
        s_front_before = self.route_s + self.params.length / 2
        self.observation.control = control.clipped()
        self.ego = self.model.step(self.ego, control, dt)
        self.distance_m += math.hypot(self.ego.x - before.x, self.ego.y - before.y)
        self.route_s, self.route_lateral = self.route.locate(np.array([self.ego.x, self.ego.y]), hint=self.route_s)
        ego = self._ego_state()
        vehicles = np.array([(v.x, v.y, v.speed) for v in self.traffic.vehicles] + [(ego.x, ego.y, ego.speed)])
        self.walkers.step(dt, self.time + dt, self.lights, vehicles)
        _, peds_xy, peds_v = self.walkers.crossing()
        self.traffic.step(dt, self.time, ego, peds_xy, peds_v)
        self.time += dt
        self.frame += 1
        on_route = abs(self.route_lateral) < self.cfg.route_tolerance_m
        if on_route and self.route_s - self.progress_m < 10.0:  # no jumping ahead across the route
            self.progress_m = max(self.progress_m, self.route_s)
        events = self._events(s_front_before, on_route)
        self.observation = self._observe(events)
        return self.observation

    # ---- internals ------------------------------------------------------------------------
    def _ego_state(self) -> EgoState:
        """The ego as the traffic sees it: which junction manoeuvre it occupies or goes for."""
        e, half = self.ego, self.params.length / 2
        state = EgoState(e.x, e.y, e.yaw, e.speed, self.route_s, abs(self.route_lateral) < _ON_LANE_M)
        if not state.on_route:
            inside = np.flatnonzero((np.abs(self._junction_xy - (e.x, e.y)) < JUNCTION_HALF + 1.0).all(axis=1))
            if len(inside):  # off its lane in a junction: it could be anywhere, everyone waits
                state.claims = (self._junction_ids[int(inside[0])], -1)
            return state
        front, rear = self.route_s + half, self.route_s - half
        for c in self.route.crossings:
            if not c.junction or rear > c.s_exit:
                continue
            dist = c.s_entry - front
            if dist > 45.0:
                break
            goes = (self.lights.state(c.node, c.approach, self.time) == "green"
                    or dist < e.speed * e.speed / 12.0 - 0.5)   # cannot stop at 6 m/s² any more
            if dist <= 0.0 or (goes and e.speed > 0.3 and dist <= max(2.0, 1.5 * e.speed)):
                state.claims = (c.node, c.piece)
            elif goes:
                state.approach = (c.node, c.piece, dist)
            break
        return state

    def _contacts(self, off_road: bool) -> list[tuple[int | None, str]]:
        # off_road: some of the ego's footprint is off the drivable area (poles and buildings stand there)
        """(actor id or None, actor type) of everything the ego's box touches now."""
        p, e = self.params, self.ego
        box = (e.x, e.y, e.yaw, p.length, p.width)
        out: list[tuple[int | None, str]] = []
        for v in self.traffic.vehicles:
            near = abs(v.x - e.x) < 8.0 and abs(v.y - e.y) < 8.0
            if near and _obb_overlap(box, (v.x, v.y, v.yaw, v.length, v.width)):
                out.append((v.id, "vehicle"))
        xy = self.walkers.positions()
        if len(xy):
            c, s = math.cos(e.yaw), math.sin(e.yaw)
            rel = xy - (e.x, e.y)
            lon, lat = rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c
            # distance from the pedestrian's centre to the ego's rectangle < its radius
            dx = np.maximum(np.abs(lon) - p.length / 2, 0.0)
            dy = np.maximum(np.abs(lat) - p.width / 2, 0.0)
            for i in np.flatnonzero(dx * dx + dy * dy < PEDESTRIAN_RADIUS ** 2).tolist():
                out.append((int(self.walkers.ids[i]), "pedestrian"))
        if off_road:  # poles and buildings stand off the road: only then can the ego touch one
            b = self.town.static_boxes
            cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
            for i in np.flatnonzero((np.abs(cx - e.x) < 15.0) & (np.abs(cy - e.y) < 15.0)).tolist():
                x0, y0, x1, y1 = b[i]
                if _obb_overlap(box, ((x0 + x1) / 2, (y0 + y1) / 2, 0.0, x1 - x0, y1 - y0)):
                    out.append((None, "static"))
                    break
        return out

    def _events(self, s_front_before: float, on_route: bool) -> Events:
        p, e = self.params, self.ego
        c, s = math.cos(e.yaw), math.sin(e.yaw)
        dx, dy = self._footprint
        cells = np.stack([e.x + c * dx - s * dy, e.y + s * dx + c * dy], axis=-1)  # (n_lon, n_lat, 2) world m
        drivable = self.town.is_drivable(cells)
        on = int(np.count_nonzero(drivable))
        off_road = float(1.0 - on / drivable.size) > OFF_ROAD_AREA     # 1 − drivable.mean(), the same number
        touches_off_road = on < drivable.size
        in_junction = self.route.in_junction[self.route.index_at(self.route_s)]
        lane_invasion = (on_route and not in_junction
                         and abs(self.route_lateral) > LANE_WIDTH / 2 - p.width / 2 + 0.25)
        red_light = False
        s_front = self.route_s + p.length / 2
        if on_route:
            for i, cr in enumerate(self.route.crossings):
                if cr.junction and i not in self._passed_stops and s_front_before < cr.s_entry <= s_front:
                    self._passed_stops.add(i)
                    red_light = red_light or self.lights.state(cr.node, cr.approach, self.time) == "red"
        contacts = self._contacts(touches_off_road)
        self._log_collisions(contacts)
        if red_light:
            self._log("red_light")
        for kind, now in (("off_road", off_road), ("lane_invasion", lane_invasion), ("route_deviation", not on_route)):
            if now and not self._prev[kind]:   # each onset of a condition is one infraction
                self._log(kind)
            self._prev[kind] = now
        kinds = [t for _, t in contacts]
        collision_type = next((t for t in ("pedestrian", "vehicle", "static") if t in kinds), None)
        return Events(bool(contacts), lane_invasion, red_light, off_road, collision_type)

    def _log_collisions(self, contacts: list[tuple[int | None, str]]) -> None:
        e = self.ego
        self._collisions.update(self.time, e.x, e.y)
        for actor_id, actor_type in contacts:
            if self._collisions.accept(self.time, e.x, e.y, e.speed, actor_id):
                self._log("collision", actor_id, actor_type)

    def _log(self, kind: str, actor_id: int | None = None, actor_type: str | None = None) -> None:
        event = WorldEvent(self.time, self.frame, self.ego.x, self.ego.y, kind, actor_id, actor_type)
        self.event_log.append(event)
        self.infractions.add(event)

    def _observe(self, events: Events) -> Observation:
        cfg, e, rng = self.cfg, self.ego, self.rng
        s_front = self.route_s + self.params.length / 2
        crossing, dist, state = self.light_ahead(s_front)
        on_route = abs(self.route_lateral) < cfg.route_tolerance_m
        visible = on_route and crossing is not None and dist <= cfg.light_range_m
        light_state = state if visible else "none"
        affects = visible and dist <= cfg.light_trigger_m
        _, gap = self.lead()
        ax, ay = e.accel_body
        # the sensors' noise in one draw: the same numbers, in the same order, as one draw per reading
        n = rng.normal(0.0, self._noise_scales).tolist()
        accel = (ax + n[0], ay + n[1], GRAVITY + n[2])
        gyro = (n[3], n[4], e.yaw_rate + n[5])
        compass = (math.pi / 2 - e.yaw + n[6]) % (2 * math.pi)
        gx, gy = e.x + n[7], e.y + n[8]
        lat0 = GEO_REFERENCE["lat"]
        lat = lat0 + math.degrees(gy / EARTH_RADIUS)
        lon = GEO_REFERENCE["lon"] + math.degrees(gx / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        alt = GEO_REFERENCE["alt"] + n[9]
        return Observation(
            frame=self.frame, timestamp=self.time, ego=e, control=Control(),
            command=self.route.command_at(self.route_s), route=self.route.waypoints(self.route_s),
            route_options=self.route.options(self.route_s),
            light_state=light_state, light_affects_ego=bool(affects),
            light_node=crossing.node if visible and crossing is not None else None,
            lead_distance=gap, events=events, imu_accel=accel, imu_gyro=gyro, compass=compass,
            gnss=(lat, lon, alt), route_s=self.route_s, route_lateral=self.route_lateral)
