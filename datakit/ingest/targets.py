"""Derived training targets of one episode: ego-frame waypoints, lead class, light, branch, EKF ego state.

Ingest calls :func:`compute_targets` once per episode, after validation, on the episode's valid
measurement records in frame order; the result is the ``targets`` dict of every sample JSON
(``schema.T``). Conventions and constants are documented in ``docs/targets.md``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from datakit.errors import ConfigError, SchemaError
from datakit.ingest.kalman import EKFConfig, filter_episode, pose_arrays
from datakit.schema import BRANCH_OF_ROAD_OPTION, LEAD_BINS_M, NUM_LEAD_CLASSES, F, T

__all__ = [
    "TargetsConfig",
    "WAYPOINT_MODES",
    "OPTION_BRANCHES",
    "compute_targets",
    "future_waypoints",
    "path_waypoints",
    "route_waypoints",
    "branch_waypoints",
    "speed_ahead",
    "lead_class_of",
    "light_of",
    "branch_of",
    "normalise_ego_state",
]

WAYPOINT_MODES = ("route", "distance", "time")
#: The manoeuvre names of ``route_options`` (raw 1.2) and the APN branch each one supervises.
OPTION_BRANCHES: dict[str, int] = {"straight": 1, "left": 2, "right": 3}
_FOLLOW = 0
_RED_STATES = ("red", "yellow")   # 0 = red/yellow, 1 = green (paper) or no light (the authors' code)
_LENGTH_TOL_M = 1e-9              # round-off slack when the future path is exactly as long as asked


@dataclass
class TargetsConfig:
    """How the derived targets are computed (``docs/targets.md``)."""

    mode: str = "route"                # "route": arc lengths (m) along the route's lane centre (the planner's
    #                                    waypoints, `route`), the driven path where a frame has none;
    #                                    "distance": arc lengths along the driven path; "time": s ahead on it
    waypoint_distances: tuple[float, ...] = (5.0, 10.0)  # m along the future path (mode "distance"), near → far
    waypoint_times: tuple[float, ...] = (0.5, 1.0)       # s ahead (mode "time"), near → far
    max_gap_frames: float = 5.0        # frame periods (dt); a timestamp gap longer than this (quarantined frames)
                                       # cuts the future path: waypoints beyond it are masked, not interpolated
    position_scale_m: float = 100.0    # m, ego_state px, py = (position − episode start) / this
    velocity_scale_mps: float = 10.0   # m/s, ego_state vx, vy = velocity / this
    speed_ahead_s: float = 1.0         # s, speed_ahead = the logged speed this long after the frame
    ekf: EKFConfig = field(default_factory=EKFConfig)  # noise parameters of the ego-state filter

    def __post_init__(self) -> None:
        if isinstance(self.ekf, dict):
            try:
                self.ekf = EKFConfig(**self.ekf)
            except TypeError as e:
                raise ConfigError(f"TargetsConfig.ekf: {e} (options: {sorted(EKFConfig().to_dict())})") from e
        for name in ("waypoint_distances", "waypoint_times"):
            value = getattr(self, name)
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"TargetsConfig.{name} must be a tuple of numbers, got {value!r}")
            setattr(self, name, tuple(value))
        if self.mode not in WAYPOINT_MODES:
            raise ConfigError(f"TargetsConfig.mode must be one of {WAYPOINT_MODES}, got {self.mode!r}")
        for name in ("waypoint_distances", "waypoint_times"):
            hs = getattr(self, name)
            if (not hs or not all(isinstance(h, (int, float)) and math.isfinite(h) and h > 0 for h in hs)
                    or any(b <= a for a, b in zip(hs, hs[1:]))):
                raise ConfigError(f"TargetsConfig.{name} must be a non-empty, strictly increasing tuple of "
                                  f"finite numbers > 0, got {hs!r}")
        for name in ("max_gap_frames", "position_scale_m", "velocity_scale_mps", "speed_ahead_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"TargetsConfig.{name} must be a finite number > 0, got {value!r}")

    @property
    def horizons(self) -> tuple[float, ...]:
        """The waypoint horizons of the active mode (m or s)."""
        return self.waypoint_times if self.mode == "time" else self.waypoint_distances

    def to_dict(self) -> dict[str, Any]:
        """The config as a JSON-ready dict (part of the resolved ingest config)."""
        d = asdict(self)
        d["waypoint_distances"] = list(self.waypoint_distances)
        d["waypoint_times"] = list(self.waypoint_times)
        return d


# ---- per-frame classes --------------------------------------------------------------------------

def lead_class_of(lead_vehicle: dict[str, Any]) -> int:
    """Lead-distance class: the paper's bins [0,10) [10,20) [20,30) [30,40) [40,100] m.

    Distances beyond 100 m also fall into the farthest bin, and so does "no lead vehicle"
    (``distance: null``): our choice, the paper does not say (docs/targets.md).
    """
    distance = lead_vehicle.get("distance")
    if distance is None:
        return NUM_LEAD_CLASSES - 1
    return int(np.searchsorted(LEAD_BINS_M, float(distance), side="right"))


def light_of(traffic_light: dict[str, Any]) -> int:
    """Traffic-light binary: 0 red/yellow, 1 green or no light (the paper names red/yellow and green; the
    authors' code puts "no light" with green) — from the light state as logged."""
    return 0 if traffic_light.get("state") in _RED_STATES else 1


def branch_of(command: int) -> int:
    """APN branch index of a CARLA RoadOption (``schema.BRANCH_OF_ROAD_OPTION``).

    Raises:
        SchemaError: the command is not a RoadOption value.
    """
    try:
        return BRANCH_OF_ROAD_OPTION[int(command)]
    except (KeyError, TypeError, ValueError) as e:
        raise SchemaError(f"{F.COMMAND} must be one of {sorted(BRANCH_OF_ROAD_OPTION)}, got {command!r}") from e


# ---- waypoints ----------------------------------------------------------------------------------

def _path_ends(t: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Index of the last frame reachable from each frame without crossing a timestamp gap > max_gap_s."""
    n = len(t)
    gap = np.diff(t) > max_gap_s                      # (N-1,) gap between k and k+1
    run = np.concatenate([[0], np.cumsum(gap)])       # (N,) id of the contiguous run of each frame
    return np.searchsorted(run, run, side="right") - 1 if n else np.zeros(0, dtype=np.int64)


def future_waypoints(xy: np.ndarray, yaw_rad: np.ndarray, t: np.ndarray, horizons: Sequence[float],
                     mode: str = "distance", max_gap_s: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame waypoints along each frame's future driven path, vectorised over the episode.

    In mode ``"distance"`` the waypoint for horizon h is the point at arc length h (m) along the
    polyline of future positions, linearly interpolated inside the segment that reaches it;
    zero-length segments (a stationary vehicle) add no length, so a vehicle waiting at a light
    gets the waypoints of the path it drives once it moves again. In mode ``"time"`` it is the
    position at ``t + h`` (s), interpolated between frames.

    Args:
        xy: (N, 2) world positions in m (x east, y north).
        yaw_rad: (N,) heading in rad, counter-clockwise from +x.
        t: (N,) timestamps in s, strictly increasing.
        horizons: K horizons, in m (distance) or s (time).
        mode: ``"distance"`` or ``"time"``.
        max_gap_s: the future path ends at the first timestamp gap longer than this.

    Returns:
        ``(waypoints (N, K, 2) m in the ego frame (x forward, y left), valid (N, K) bool)``;
        waypoints whose future path is too short are 0.0 and invalid.
    """
    n, hs = len(xy), np.asarray(horizons, dtype=np.float64)          # (K,)
    if n == 0:
        return np.zeros((0, len(hs), 2)), np.zeros((0, len(hs)), dtype=bool)
    end = _path_ends(t, max_gap_s)                                     # (N,)
    if mode == "distance":
        seg = np.hypot(*np.diff(xy, axis=0).T)                        # (N-1,) segment lengths
        axis = np.concatenate([[0.0], np.cumsum(seg)])               # (N,) arc length s
    elif mode == "time":
        axis = t - t[0]
    else:
        raise ConfigError(f"waypoint mode must be one of {WAYPOINT_MODES}, got {mode!r}")
    target = axis[:, None] + hs[None, :]                             # (N, K)
    reach = axis[end][:, None]                                       # (N, 1) how far each future path goes
    valid = target <= reach + _LENGTH_TOL_M                          # (N, K)
    target = np.minimum(target, reach)
    # First index whose axis value reaches the target: the segment (j-1, j) has positive length.
    j = np.clip(np.searchsorted(axis, target, side="left"), 1, n - 1)  # (N, K)
    lo, hi = axis[j - 1], axis[j]
    frac = np.where(hi > lo, (target - lo) / np.where(hi > lo, hi - lo, 1.0), 1.0)[..., None]  # (N, K, 1)
    world = xy[j - 1] + frac * (xy[j] - xy[j - 1])                  # (N, K, 2)
    d = world - xy[:, None, :]                                       # (N, K, 2)
    c, s = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]        # (N, 1)
    ego = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)  # (N, K, 2)
    ego[~valid] = 0.0
    return ego, valid


def speed_ahead(t: np.ndarray, speed: np.ndarray, horizon_s: float, max_gap_s: float = math.inf
                ) -> tuple[np.ndarray, np.ndarray]:
    """The logged speed ``horizon_s`` after each frame, linearly interpolated in time.

    This is the policy's target speed (the APN speed head; the closed-loop PID needs one because
    waypoints at fixed path distances carry no speed): what the expert did a second later, so a
    stopped car ahead of a green light is asked to pull away and one approaching a red to slow.

    Args:
        t: (N,) timestamps in s, strictly increasing.
        speed: (N,) logged speeds in m/s.
        horizon_s: how far ahead, s.
        max_gap_s: the future ends at the first timestamp gap longer than this.

    Returns:
        ``(speed_ahead (N,) m/s, valid (N,) bool)``; invalid where the episode (or its contiguous
        run of frames) ends before ``t + horizon_s``; those values are 0.0.
    """
    n = len(t)
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    end = _path_ends(t, max_gap_s)                                     # (N,) last reachable frame
    target = t + horizon_s                                             # (N,)
    valid = target <= t[end] + 1e-9
    ahead = np.interp(np.minimum(target, t[end]), t, speed)           # (N,) t increasing: exact within a run
    return np.where(valid, ahead, 0.0), valid


def _project(p: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, float] | None:
    """``path`` (M, 2) extended back to the foot of ``p`` on its first segment, and ``p``'s arc length on it.

    The planner's waypoints start ahead of the car (synth: 2 m, CARLA's local planner: the next
    waypoint), so the first segment's line is extended backwards until it passes the car: the arc length
    of the car's projection is then ≥ 0 and the horizons count from where the car is along the lane.
    None when the path has fewer than two distinct points.
    """
    keep = np.concatenate([[True], np.hypot(*np.diff(path, axis=0).T) > 1e-9])
    path = path[keep]                                                   # (M', 2) no zero-length segments
    if len(path) < 2:
        return None
    t0 = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])        # (2,) first segment's direction
    behind = float(np.dot(p - path[0], t0))
    if behind < -1e-6:                       # (a car as good as on the first point needs no extension)
        path = np.concatenate([[path[0] + behind * t0], path])
    seg = np.diff(path, axis=0)                                          # (M-1, 2)
    length = np.hypot(seg[:, 0], seg[:, 1])                              # (M-1,)
    u = np.clip(np.einsum("ij,ij->i", p - path[:-1], seg) / length ** 2, 0.0, 1.0)   # (M-1,) along each segment
    foot = path[:-1] + u[:, None] * seg                                  # (M-1, 2)
    i = int(np.argmin(np.hypot(*(foot - p).T)))
    axis = np.concatenate([[0.0], np.cumsum(length)])                   # (M,) arc length
    return path, float(axis[i] + u[i] * length[i])


def path_waypoints(p: np.ndarray, yaw_rad: float, path: np.ndarray | None, horizons: Sequence[float]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points ``horizons`` m along a lane-centre ``path`` past the car's projection on it.

    This is the recovery label of CIL and the authors' (the planner's lane-centre waypoints): a car
    that drifted 1 m left of its lane gets waypoints that bring it back, where the driven path would
    hold the drift.

    Args:
        p: (2,) the car's world position, m.
        yaw_rad: its heading, rad, counter-clockwise from +x.
        path: (M, 2) world points of the lane centre ahead, in driving order (e.g. ``route``), or None.
        horizons: K arc lengths, m.

    Returns:
        ``(waypoints (K, 2) m, ego frame x forward y left; valid (K,) bool)``: invalid (0.0) where the path
        ends before the horizon, or everywhere without a path.
    """
    hs = np.asarray(horizons, dtype=np.float64)                          # (K,)
    found = None if path is None or len(path) < 2 else _project(np.asarray(p, np.float64),
                                                                  np.asarray(path, np.float64)[:, :2])
    if found is None:
        return np.zeros((len(hs), 2)), np.zeros(len(hs), dtype=bool)
    line, s0 = found
    axis = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    target = s0 + hs                                                     # (K,)
    valid = target <= axis[-1] + _LENGTH_TOL_M
    world = np.stack([np.interp(target, axis, line[:, 0]), np.interp(target, axis, line[:, 1])], axis=1)  # (K, 2)
    d = world - p
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    ego = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)   # (K, 2)
    ego[~valid] = 0.0
    return ego, valid


def route_waypoints(xy: np.ndarray, yaw_rad: np.ndarray, routes: Sequence[Any], horizons: Sequence[float]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`path_waypoints` of every frame along its own ``route`` (None where a frame has none).

    Returns:
        ``(waypoints (N, K, 2), valid (N, K))``.
    """
    out = [path_waypoints(xy[i], float(yaw_rad[i]), None if r is None else np.asarray(r, np.float64), horizons)
           for i, r in enumerate(routes)]
    k = len(horizons)
    if not out:
        return np.zeros((0, k, 2)), np.zeros((0, k), dtype=bool)
    return np.stack([w for w, _ in out]), np.stack([v for _, v in out])


def branch_waypoints(p: np.ndarray, yaw_rad: float, branch: int, route: Any, options: Any,
                     horizons: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The waypoints of every APN branch at one frame: each manoeuvre's own lane centre (LBC's teacher).

    - follow (0): the route, on frames whose command is to follow the lane; invalid elsewhere (the
      follow branch never drives a junction turn);
    - straight, left, right (1–3): the lane centre of that manoeuvre at the next junction
      (``route_options``, raw 1.2); an empty ``route_options`` means no junction within its reach, so
      every manoeuvre is the lane ahead (the route); a manoeuvre the junction does not allow is invalid;
    - the commanded branch is always the route (the frame's ``waypoints``).

    Without ``route_options`` (a source that does not log them) only the commanded branch is valid.

    Returns:
        ``(waypoints (4, K, 2) m ego frame, valid (4, K) bool)``.
    """
    k = len(horizons)
    wps, valid = np.zeros((4, k, 2)), np.zeros((4, k), dtype=bool)
    route_path = None if route is None else np.asarray(route, np.float64)

    def put(b: int, path: Any) -> None:
        wps[b], valid[b] = path_waypoints(p, yaw_rad, None if path is None else np.asarray(path, np.float64),
                                          horizons)

    if isinstance(options, dict):
        for name, b in OPTION_BRANCHES.items():
            if name in options:
                put(b, options[name])
            elif not options:
                put(b, route_path)
    put(branch, route_path)
    return wps, valid


# ---- ego state ----------------------------------------------------------------------------------

def normalise_ego_state(state: np.ndarray, cfg: TargetsConfig) -> np.ndarray:
    """KARNet sensor input from the EKF state: ``[px, py, vx, vy, cos yaw, sin yaw]``.

    ``px, py`` = (position − first filtered position of the episode) / ``position_scale_m``;
    ``vx, vy`` = world-frame velocity ``v (cos yaw, sin yaw)`` / ``velocity_scale_mps``.

    Args:
        state: (N, 4) ``[x, y, yaw, v]`` from :func:`datakit.ingest.kalman.filter_episode`.
        cfg: the normalisation constants.

    Returns:
        (N, 6) float64.
    """
    if len(state) == 0:
        return np.zeros((0, 6))
    pos = (state[:, :2] - state[:1, :2]) / cfg.position_scale_m      # (N, 2)
    c, s = np.cos(state[:, 2]), np.sin(state[:, 2])                  # (N,)
    vel = state[:, 3:4] * np.stack([c, s], axis=1) / cfg.velocity_scale_mps  # (N, 2)
    return np.concatenate([pos, vel, c[:, None], s[:, None]], axis=1)


# ---- the episode --------------------------------------------------------------------------------

def compute_targets(measurements: Sequence[dict[str, Any]], dt: float, cfg: TargetsConfig | None = None,
                    geo_reference: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Derive the ``targets`` dict of every frame of one episode.

    Args:
        measurements: the episode's valid raw measurement records, in frame order
            (``schemas/measurement.schema.json``; timestamps strictly increasing).
        dt: nominal frame period in s (``episode.json: dt`` or 1/fps); gaps longer than
            ``cfg.max_gap_frames · dt`` (left by quarantined frames) end the future path.
        cfg: targets config; defaults to ``TargetsConfig()``.
        geo_reference: ``episode.json: geo_reference`` for the GNSS projection of the EKF.

    Returns:
        One dict per input record with the keys of ``schema.T``: ``waypoints`` (K × [x, y] m,
        ego frame, 0.0 where invalid), ``waypoints_valid``, ``waypoints_source`` (``route``: the lane
        centre of the logged route; ``driven``: the future driven path), ``branch_waypoints`` and
        ``branch_waypoints_valid`` (4 × K, every APN branch; mode ``route`` on frames with a route),
        ``branch``, ``speed``, ``ego_state``,
        ``speed_ahead`` where the episode lasts ``cfg.speed_ahead_s`` longer, and ``lead_class`` /
        ``light`` only when the record has ``lead_vehicle`` / ``traffic_light`` (absent otherwise,
        never guessed).

    Raises:
        ConfigError: ``dt`` is not a positive finite number.
        SchemaError: a record lacks a required field or has an unknown command.
    """
    cfg = cfg or TargetsConfig()
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"compute_targets: dt must be a finite number of seconds > 0, got {dt!r}")
    n = len(measurements)
    if n == 0:
        return []
    t, xy, yaw, speed = pose_arrays(measurements, "the targets")
    yaw_rad = np.radians(yaw)
    driven_mode = "time" if cfg.mode == "time" else "distance"
    waypoints, valid = future_waypoints(xy, yaw_rad, t, cfg.horizons, driven_mode, max_gap_s=cfg.max_gap_frames * dt)
    routes = [m.get(F.ROUTE) for m in measurements] if cfg.mode == "route" else [None] * n
    on_route = np.array([r is not None and len(r) >= 2 for r in routes], dtype=bool)       # (N,)
    if on_route.any():                 # the lane centre where the frame logs its route, the driven path elsewhere
        lane, lane_valid = route_waypoints(xy, yaw_rad, routes, cfg.horizons)
        waypoints[on_route], valid[on_route] = lane[on_route], lane_valid[on_route]
    ego_state = normalise_ego_state(filter_episode(measurements, geo_reference, cfg.ekf), cfg)
    ahead, ahead_valid = speed_ahead(t, speed, cfg.speed_ahead_s, max_gap_s=cfg.max_gap_frames * dt)
    for i, m in enumerate(measurements):     # on-policy frames: the logged speeds are the policy's, not the expert's
        if m.get(F.DRIVER) is not None and m.get(F.TARGET_SPEED) is not None:
            ahead[i], ahead_valid[i] = float(m[F.TARGET_SPEED]), True

    wp_list, valid_list, ego_list, speed_list = waypoints.tolist(), valid.tolist(), ego_state.tolist(), speed.tolist()
    ahead_list, ahead_ok = ahead.tolist(), ahead_valid.tolist()
    out = []
    for i, m in enumerate(measurements):
        branch = branch_of(m.get(F.COMMAND))
        targets: dict[str, Any] = {
            T.WAYPOINTS: wp_list[i],
            T.WAYPOINTS_VALID: valid_list[i],
            T.WAYPOINTS_SOURCE: "route" if on_route[i] else "driven",
            T.BRANCH: branch,
            T.SPEED: speed_list[i],
            T.EGO_STATE: ego_list[i],
        }
        if on_route[i]:
            bw, bv = branch_waypoints(xy[i], float(yaw_rad[i]), branch, routes[i], m.get(F.ROUTE_OPTIONS),
                                      cfg.horizons)
            targets[T.BRANCH_WAYPOINTS], targets[T.BRANCH_WAYPOINTS_VALID] = bw.tolist(), bv.tolist()
        if ahead_ok[i]:
            targets[T.SPEED_AHEAD] = ahead_list[i]
        if m.get(F.LEAD_VEHICLE) is not None:
            targets[T.LEAD_CLASS] = lead_class_of(m[F.LEAD_VEHICLE])
        if m.get(F.TRAFFIC_LIGHT) is not None:
            targets[T.LIGHT] = light_of(m[F.TRAFFIC_LIGHT])
        out.append(targets)
    return out
