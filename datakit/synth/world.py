"""The simulated world: ego kinematics, traffic lights, lead vehicles, sensors, events and route progress.

``World.step(control)`` advances the simulation by ``dt`` and returns an :class:`Observation`
(the measurement record of the new frame, without images); the autopilot or a trained policy
supplies the control. Events follow what driving benchmarks count: collision with a vehicle,
running a red light, leaving the drivable area, invading the opposite lane; ``progress`` and
``infractions`` expose route completion and infraction counts for closed-loop evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datakit.schema import F
from datakit.synth.route import Crossing, Route
from datakit.synth.town import DIRS, JUNCTION_HALF, LANE_WIDTH, Town
from datakit.synth.vehicle import Control, KinematicBicycle, VehicleParams, VehicleState

__all__ = ["WorldConfig", "TrafficLights", "NPC", "Events", "Infractions", "Observation", "World", "GEO_REFERENCE",
           "default_npcs"]

GRAVITY = 9.81              # m/s²
EARTH_RADIUS = 6378137.0    # m, as in docs/raw-log-format.md
GEO_REFERENCE = {"lat": 49.0, "lon": 8.4, "alt": 110.0}  # deg, deg, m: origin of the GNSS projection

# sub-field names of the measurement record (docs/raw-log-format.md)
_ROT = ("roll", "pitch", "yaw")
_CTRL = ("steer", "throttle", "brake")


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
    route_tolerance_m: float = 4.0   # m off the route beyond which progress stops counting
    oncoming_rate: float = 0.08      # 1/s, how often a vehicle is spawned in the opposite lane ahead
    pedestrians: int = 80            # pedestrians walking on the town's sidewalks
    accel_noise: float = 0.08        # m/s², IMU accelerometer white noise (1σ)
    gyro_noise: float = 0.003        # rad/s, IMU gyroscope white noise (1σ)
    compass_noise: float = 0.01      # rad, compass white noise (1σ)
    gnss_noise_m: float = 0.4        # m, GNSS horizontal white noise (1σ)
    gnss_alt_noise_m: float = 0.8    # m, GNSS vertical white noise (1σ)

    def __post_init__(self) -> None:
        from datakit.errors import ConfigError
        for name in ("dt", "light_green_s", "light_yellow_s", "light_range_m", "lead_range_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"WorldConfig.{name} must be > 0, got {getattr(self, name)!r}")


class TrafficLights:
    """Two-phase lights at every junction: the east-west approaches, then the north-south ones.

    Each junction has its own phase offset. ``fix(node, state)`` pins a junction's lights for
    every approach to one state (scenarios and tests).
    """

    def __init__(self, town: Town, cfg: WorldConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.period = 2 * (cfg.light_green_s + cfg.light_yellow_s + cfg.light_all_red_s)
        self.offset = {n: float(rng.uniform(0, self.period)) for n in town.junctions}
        self.fixed: dict[int, str] = {}

    def fix(self, node: int, state: str | None) -> None:
        """Pin junction ``node`` to ``state`` ("red", "yellow", "green"), or release it with None."""
        if state is None:
            self.fixed.pop(node, None)
        else:
            self.fixed[node] = state

    def state(self, node: int, approach: int, t: float) -> str:
        """State of the light facing traffic that enters ``node`` travelling in ``approach``."""
        if node in self.fixed:
            return self.fixed[node]
        c = self.cfg
        phase = (t + self.offset[node]) % self.period
        if approach % 2 == 1:  # north-south axis runs half a period later
            phase = (phase + self.period / 2) % self.period
        if phase < c.light_green_s:
            return "green"
        if phase < c.light_green_s + c.light_yellow_s:
            return "yellow"
        return "red"


@dataclass
class NPC:
    """A vehicle driving along the ego's route ahead of it (a potential lead vehicle)."""

    s: float                         # m, route arc length of its centre
    cruise: float                    # m/s, desired speed
    speed: float = 0.0               # m/s
    color: tuple[int, int, int] = (40, 40, 160)  # BGR body colour
    length: float = 4.5              # m
    width: float = 1.9               # m
    height: float = 1.5              # m
    braking: bool = False            # brake lights on (decelerating)
    varies_pace: bool = True         # now and then picks a new cruise speed (incl. brief stops)
    oncoming: bool = False           # drives the route backwards in the opposite lane (s decreases)
    stop_until: float = -1.0         # s, world time until which a brief stop lasts


@dataclass(frozen=True)
class Events:
    """What happened at this frame (``events`` of the measurement record)."""

    collision: bool = False
    lane_invasion: bool = False
    red_light: bool = False
    off_road: bool = False

    def to_dict(self) -> dict[str, bool]:
        return {"collision": self.collision, "lane_invasion": self.lane_invasion,
                "red_light": self.red_light, "off_road": self.off_road}


@dataclass
class Infractions:
    """Counts of infractions over the episode: each onset of a condition counts once."""

    collisions: int = 0
    red_lights: int = 0
    off_road: int = 0
    lane_invasions: int = 0

    def to_dict(self) -> dict[str, int]:
        return {"collisions": self.collisions, "red_lights": self.red_lights,
                "off_road": self.off_road, "lane_invasions": self.lane_invasions}


@dataclass
class Observation:
    """The world's state at one frame: everything of the measurement record except images."""

    frame: int
    timestamp: float                      # s
    ego: VehicleState
    control: Control                      # control applied *from* this frame (set by the caller)
    command: int                          # RoadOption
    route: np.ndarray                     # (20, 2) m, upcoming route waypoints, world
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
            F.ROUTE: [[r6(x), r6(y), 0.0] for x, y in self.route],
            F.TRAFFIC_LIGHT: {"state": self.light_state, "affects_ego": bool(self.light_affects_ego)},
            F.LEAD_VEHICLE: {"distance": None if self.lead_distance is None else r6(self.lead_distance)},
            F.EVENTS: self.events.to_dict(),
        }


def _idm(v: float, v0: float, obstacles: list[tuple[float, float]], amax: float = 2.0, b: float = 3.0,
         gap0: float = 2.5, headway: float = 1.2) -> float:
    """Intelligent-driver-model acceleration (m/s²) at speed ``v`` towards ``v0`` with (gap m, speed m/s) obstacles."""
    acc = amax * (1 - (v / v0) ** 4)
    for gap, v_lead in obstacles:
        s_star = gap0 + v * headway + v * (v - v_lead) / (2 * math.sqrt(amax * b))
        acc -= amax * (max(s_star, 0.0) / max(gap, 0.1)) ** 2
    return max(acc, -8.0)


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


class World:
    """One episode of the synthetic town.

    Args:
        town: the town.
        route: the route the ego is asked to follow; the ego starts on it at ``start_s``.
        cfg: simulation settings.
        rng: random generator for sensor noise, light phases and NPC behaviour.
        npcs: vehicles ahead on the route.
        start_s: m, arc length of the ego's start on the route.
        start_speed: m/s.
        params: ego vehicle parameters.
    """

    def __init__(self, town: Town, route: Route, cfg: WorldConfig, rng: np.random.Generator,
                 npcs: list[NPC] | None = None, start_s: float = 2.0, start_speed: float = 0.0,
                 params: VehicleParams | None = None) -> None:
        self.town, self.route, self.cfg, self.rng = town, route, cfg, rng
        self.lights = TrafficLights(town, cfg, rng)
        self.model = KinematicBicycle(params)
        self.params = self.model.p
        self.npcs = sorted(npcs or [], key=lambda n: n.s)
        x, y = route.point_at(start_s)
        self.ego = KinematicBicycle.at_rest(float(x), float(y), route.heading_at(start_s), start_speed)
        self.frame, self.time = 0, 0.0
        self.route_s, self.route_lateral = route.locate(np.array([x, y]))
        self.progress_m = self.route_s          # furthest arc length reached while on the route
        self.start_s = self.route_s
        self.distance_m = 0.0                   # odometer, m
        self.infractions = Infractions()
        self._peds = self._spawn_pedestrians()
        self._prev_events = Events()
        self._passed_stops: set[int] = set()    # crossing indices whose stop line the ego has passed
        self.observation = self._observe(Events())

    # ---- public ---------------------------------------------------------------------------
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
        """Closed-loop driving metrics so far: route completion, km driven, infractions and per km."""
        km = self.distance_m / 1000.0
        inf = self.infractions.to_dict()
        total = sum(inf.values())
        return {"route_completion": self.completion, "distance_km": km, **inf, "infractions": total,
                "infractions_per_km": total / km if km > 0 else 0.0}

    def light_ahead(self, s_front: float) -> tuple[Crossing | None, float, str]:
        """The next junction light on the route ahead of ``s_front``: (crossing, distance m, state)."""
        c = self.route.next_crossing(s_front)
        if c is None:
            return None, math.inf, "none"
        return c, c.s_entry - s_front, self.lights.state(c.node, c.approach, self.time)

    def step(self, control: Control) -> Observation:
        """Apply ``control`` for one ``dt``, move the NPCs, detect events and observe the new frame.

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
        self._step_npcs(dt)
        self.time += dt
        self.frame += 1
        self.route_s, self.route_lateral = self.route.locate(np.array([self.ego.x, self.ego.y]), hint=self.route_s)
        on_route = abs(self.route_lateral) < self.cfg.route_tolerance_m
        if on_route and self.route_s - self.progress_m < 10.0:  # no jumping ahead across the route
            self.progress_m = max(self.progress_m, self.route_s)
        events = self._events(s_front_before, on_route)
        self._count(events)
        self.observation = self._observe(events)
        return self.observation

    # ---- internals ------------------------------------------------------------------------
    def _step_npcs(self, dt: float) -> None:
        """Intelligent-driver model along the route: red lights and the vehicle ahead are obstacles."""
        leads = [n for n in self.npcs if not n.oncoming]
        oncoming = sorted((n for n in self.npcs if n.oncoming), key=lambda n: -n.s)
        for group, sign in ((leads, 1.0), (oncoming, -1.0)):
            for i, n in enumerate(group):
                if n.varies_pace:
                    self._vary_pace(n, dt)
                obstacles = []
                front = n.s + sign * n.length / 2
                dist, state = self._light_for(front, sign)
                if state in ("red", "yellow") and dist > 0.5 * n.speed ** 2 / 6.0 - 0.5:
                    obstacles.append((dist, 0.0))
                if i + 1 < len(group):
                    ahead = group[i + 1]
                    obstacles.append((sign * (ahead.s - front) - ahead.length / 2, ahead.speed))
                acc = _idm(n.speed, min(max(n.cruise, 0.1), math.sqrt(2.0 / max(
                    self.route.max_curvature(min(n.s, n.s + sign * 15.0), max(n.s, n.s + sign * 15.0)), 1e-3))),
                    obstacles)
                n.braking = acc < -0.5
                n.speed = max(0.0, n.speed + acc * dt)
                n.s += sign * n.speed * dt
        self.npcs = [n for n in self.npcs if (n.s < self.route.length - 1.0 if not n.oncoming
                                              else n.s > max(1.0, self.route_s - 60.0))]
        self.npcs.sort(key=lambda n: n.s)
        self._spawn_oncoming(dt)

    def _vary_pace(self, n: NPC, dt: float) -> None:
        """About every 25 s pick a new cruise speed; one change in five is a brief stop (2-6 s)."""
        if n.stop_until >= 0.0:
            if self.time >= n.stop_until:
                n.stop_until, n.cruise = -1.0, float(self.rng.uniform(4.5, 8.5))
            return
        if self.rng.random() < 0.004 * dt / 0.1:
            if self.rng.random() < 0.2:
                n.cruise, n.stop_until = 0.0, self.time + float(self.rng.uniform(2.0, 6.0))
            else:
                n.cruise = float(self.rng.uniform(4.5, 8.5))

    def _light_for(self, front: float, sign: float) -> tuple[float, str]:
        """Distance to and state of the next light for traffic at ``front`` driving with ``sign``."""
        if sign > 0:
            c, dist, state = self.light_ahead(front)
            return dist, state
        c = self.route.previous_crossing(front)
        if c is None:
            return math.inf, "none"
        return front - c.s_exit, self.lights.state(c.node, (c.exit_dir + 2) % 4, self.time)

    def _spawn_oncoming(self, dt: float) -> None:
        if self.rng.random() >= self.cfg.oncoming_rate * dt:
            return
        s = self.route_s + float(self.rng.uniform(70.0, 140.0))
        if s > self.route.length - 5.0 or any(n.oncoming and abs(n.s - s) < 15.0 for n in self.npcs):
            return
        tone = self.rng.integers(30, 230, 3)
        cruise = float(self.rng.uniform(5.0, 9.0))
        self.npcs.append(NPC(s=s, cruise=cruise, speed=cruise, color=(int(tone[0]), int(tone[1]), int(tone[2])),
                             oncoming=True))
        self.npcs.sort(key=lambda n: n.s)

    def npc_pose(self, n: NPC) -> tuple[float, float, float]:
        """World (x, y, yaw) of an NPC (oncoming ones one lane to the left, facing backwards)."""
        x, y = self.route.point_at(n.s)
        h = self.route.heading_at(n.s)
        if n.oncoming:
            return float(x - math.sin(h) * LANE_WIDTH), float(y + math.cos(h) * LANE_WIDTH), h + math.pi
        return float(x), float(y), h

    def pedestrian_poses(self) -> np.ndarray:
        """(P, 3) world x, y, yaw of the pedestrians now: each walks to and fro along one sidewalk."""
        p = self._peds
        if len(p) == 0:
            return np.zeros((0, 3))
        u = np.abs((p[:, 5] + p[:, 6] * self.time) % (2 * p[:, 4]) - p[:, 4])   # ping-pong over [0, L]
        forward = ((p[:, 5] + p[:, 6] * self.time) % (2 * p[:, 4])) < p[:, 4]
        x = p[:, 0] + p[:, 2] * (p[:, 4] - u)
        y = p[:, 1] + p[:, 3] * (p[:, 4] - u)
        yaw = np.arctan2(p[:, 3], p[:, 2]) + np.where(forward, np.pi, 0.0)
        return np.column_stack([x, y, yaw])

    def _spawn_pedestrians(self) -> np.ndarray:
        """Per pedestrian: start x, y, direction dx, dy, walk length, phase, speed (m, m/s)."""
        rows = []
        town, rng = self.town, self.rng
        roads = [(a, k, b) for a, nb in enumerate(town.neighbors) for k, b in sorted(nb.items()) if a < b]
        for _ in range(self.cfg.pedestrians if roads else 0):
            a, k, b = roads[int(rng.integers(len(roads)))]
            d, left = DIRS[k], DIRS[(k + 1) % 4]
            side = 1.0 if rng.random() < 0.5 else -1.0
            start = town.nodes[a] + d * JUNCTION_HALF + left * side * (LANE_WIDTH + 1.4 + rng.uniform(-0.5, 0.5))
            length = float(np.linalg.norm(town.nodes[b] - town.nodes[a])) - 2 * JUNCTION_HALF
            rows.append([*start, *d, max(length, 1.0), rng.uniform(0, 2 * length), rng.uniform(0.8, 1.6)])
        return np.array(rows).reshape(-1, 7)

    def _events(self, s_front_before: float, on_route: bool) -> Events:
        p, e = self.params, self.ego
        ego_box = (e.x, e.y, e.yaw, p.length, p.width)
        collision = False
        for n in self.npcs:
            x, y, yaw = self.npc_pose(n)
            if math.hypot(x - e.x, y - e.y) < 8.0 and _obb_overlap(ego_box, (x, y, yaw, n.length, n.width)):
                collision = True
        c, s = math.cos(e.yaw), math.sin(e.yaw)
        corners = np.array([(e.x + c * dx - s * dy, e.y + s * dx + c * dy)
                            for dx in (p.length / 2, -p.length / 2) for dy in (p.width / 2, -p.width / 2)])
        off_road = not bool(self.town.is_drivable(corners).all())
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
        return Events(collision, lane_invasion, red_light, off_road)

    def _count(self, ev: Events) -> None:
        prev, inf = self._prev_events, self.infractions
        inf.collisions += ev.collision and not prev.collision
        inf.off_road += ev.off_road and not prev.off_road
        inf.lane_invasions += ev.lane_invasion and not prev.lane_invasion
        inf.red_lights += ev.red_light
        self._prev_events = ev

    def lead(self) -> tuple[NPC | None, float | None]:
        """The nearest NPC ahead on the route within range, and the bumper-to-bumper gap (m)."""
        if abs(self.route_lateral) >= self.cfg.route_tolerance_m:
            return None, None
        half = self.params.length / 2
        for n in self.npcs:
            if n.oncoming:
                continue
            gap = n.s - n.length / 2 - (self.route_s + half)
            if n.s > self.route_s and gap <= self.cfg.lead_range_m:
                return n, max(gap, 0.0)
        return None, None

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
        accel = (ax + rng.normal(0, cfg.accel_noise), ay + rng.normal(0, cfg.accel_noise),
                 GRAVITY + rng.normal(0, cfg.accel_noise))
        gyro = (rng.normal(0, cfg.gyro_noise), rng.normal(0, cfg.gyro_noise), e.yaw_rate + rng.normal(0, cfg.gyro_noise))
        compass = (math.pi / 2 - e.yaw + rng.normal(0, cfg.compass_noise)) % (2 * math.pi)
        gx, gy = e.x + rng.normal(0, cfg.gnss_noise_m), e.y + rng.normal(0, cfg.gnss_noise_m)
        lat0 = GEO_REFERENCE["lat"]
        lat = lat0 + math.degrees(gy / EARTH_RADIUS)
        lon = GEO_REFERENCE["lon"] + math.degrees(gx / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        alt = GEO_REFERENCE["alt"] + rng.normal(0, cfg.gnss_alt_noise_m)
        return Observation(
            frame=self.frame, timestamp=self.time, ego=e, control=Control(),
            command=self.route.command_at(self.route_s), route=self.route.waypoints(self.route_s),
            light_state=light_state, light_affects_ego=bool(affects),
            light_node=crossing.node if visible and crossing is not None else None,
            lead_distance=gap, events=events, imu_accel=accel, imu_gyro=gyro, compass=compass,
            gnss=(lat, lon, alt), route_s=self.route_s, route_lateral=self.route_lateral)


def default_npcs(route: Route, rng: np.random.Generator, start_s: float) -> list[NPC]:
    """0-2 vehicles ahead of the ego on its route, mostly slower than it so it catches up and follows."""
    count = int(rng.choice([0, 1, 1, 2]))
    out, s = [], start_s
    for _ in range(count):
        s += float(rng.uniform(12.0, 45.0))
        if s > route.length - 20:
            break
        cruise = float(rng.uniform(4.5, 8.5))
        tone = rng.integers(30, 230, 3)
        out.append(NPC(s=s, cruise=cruise, speed=cruise * float(rng.uniform(0.5, 1.0)),
                       color=(int(tone[0]), int(tone[1]), int(tone[2]))))
    return out

