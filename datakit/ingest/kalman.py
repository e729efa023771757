"""The extended Kalman filter over IMU + GNSS that gives KARNet its filtered ego state (x, y, yaw, v).

State ``s = [x, y, yaw, v]`` (m, m, rad counter-clockwise from +x/east, m/s along the heading) in a
local east-north frame (``docs/raw-log-format.md``). Each step between two frames:

* **predict** with a kinematic unicycle driven by the IMU of the previous frame (zero-order hold):
  ``x += v cos(yaw) dt``, ``y += v sin(yaw) dt``, ``yaw += gyro_z dt``, ``v += accel_x dt``; the
  process noise comes from the gyro and accelerometer noise densities;
* **update** with the GNSS fix (lat/lon projected to metres around the episode's ``geo_reference``,
  or around the first fix when there is none) and the compass heading ``yaw = π/2 − compass``.

Fallbacks, per frame, so a source that lacks a sensor is still filtered but never fabricated as if
measured (see ``docs/targets.md``):

* no ``imu``: constant-velocity predict (yaw rate 0, acceleration 0) with the larger process noise
  ``cv_*_sigma``, and the logged ``rotation.yaw`` and ``speed`` as heading/speed measurements
  (their own noise ``rotation_sigma_rad``, ``speed_sigma_mps``);
* no ``gnss``: the logged ``location`` as the position measurement (noise ``location_sigma_m``).

``dt`` is taken from the timestamps, so gaps left by quarantined frames are predicted across.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from datakit.errors import ConfigError, SchemaError
from datakit.schema import F

__all__ = ["EKFConfig", "EARTH_RADIUS_M", "EgoFilter", "geodetic_to_local", "wrap_angle", "pose_arrays",
           "filter_episode"]

EARTH_RADIUS_M = 6378137.0  # WGS84 equatorial radius, the projection of docs/raw-log-format.md

# State indices.
_X, _Y, _YAW, _V = 0, 1, 2, 3


@dataclass
class EKFConfig:
    """Noise parameters of the ego-state EKF (1σ values)."""

    gnss_sigma_m: float = 1.0          # m, horizontal GNSS position noise
    compass_sigma_rad: float = 0.05    # rad, compass heading noise
    accel_sigma_mps2: float = 0.3      # m/s², longitudinal accelerometer noise + model error (process)
    gyro_sigma_radps: float = 0.03     # rad/s, yaw-rate gyro noise + model error (process)
    cv_accel_sigma_mps2: float = 3.0   # m/s², unmodelled acceleration of the constant-velocity predict (no IMU)
    cv_yaw_rate_sigma_radps: float = 0.5  # rad/s, unmodelled yaw rate of the constant-velocity predict (no IMU)
    location_sigma_m: float = 0.1      # m, logged `location` used as position measurement (no GNSS)
    rotation_sigma_rad: float = 0.02   # rad, logged `rotation.yaw` used as heading measurement (no IMU)
    speed_sigma_mps: float = 0.2       # m/s, logged `speed` used as speed measurement (no IMU)
    init_speed_sigma_mps: float = 2.0  # m/s, prior on v around the first frame's logged speed
    position_jitter_m: float = 0.01    # m per step, small extra position process noise (keeps P well-conditioned)

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"EKFConfig.{name} must be a finite number > 0, got {value!r}")

    def to_dict(self) -> dict[str, float]:
        """The config as a JSON-ready dict (written into the resolved ingest config)."""
        return asdict(self)


def wrap_angle(a: Any) -> Any:
    """Wrap angles (rad, float or array) to [-π, π)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def geodetic_to_local(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """Project WGS84 degrees to local east/north metres around (lat0, lon0).

    The exact inverse of the tangent-plane projection of ``docs/raw-log-format.md``
    (``lat = lat0 + y / R · 180/π``, ``lon = lon0 + x / (R cos lat0) · 180/π``).

    Returns:
        (N, 2) array of [x east, y north] in m.
    """
    k = math.pi / 180.0 * EARTH_RADIUS_M
    x = (np.asarray(lon, dtype=np.float64) - lon0) * k * math.cos(math.radians(lat0))
    y = (np.asarray(lat, dtype=np.float64) - lat0) * k
    return np.stack([x, y], axis=-1)


@dataclass
class _Inputs:
    """Per-frame sensor arrays extracted once from the measurement dicts (NaN where absent)."""

    t: np.ndarray          # (N,) s
    has_imu: np.ndarray    # (N,) bool
    gyro_z: np.ndarray     # (N,) rad/s
    accel_x: np.ndarray    # (N,) m/s²
    compass_yaw: np.ndarray  # (N,) rad, yaw from the compass
    has_gnss: np.ndarray   # (N,) bool
    gnss_xy: np.ndarray    # (N, 2) m, local frame
    loc_xy: np.ndarray     # (N, 2) m, logged location, expressed in the same local frame
    rot_yaw: np.ndarray    # (N,) rad, logged rotation.yaw
    speed: np.ndarray      # (N,) m/s, logged speed


def pose_arrays(measurements: Sequence[dict[str, Any]],
                user: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The logged pose of every record as arrays: the fields both the EKF and the targets read.

    Args:
        measurements: raw measurement records in frame order.
        user: who needs them, for the error message (``"the EKF"``, ``"targets"``).

    Returns:
        ``(t (N,) s, location xy (N, 2) m, rotation.yaw (N,) deg, speed (N,) m/s)``.

    Raises:
        SchemaError: a record lacks one of those fields (names the frame and the fields).
    """
    n = len(measurements)
    t, xy, yaw, speed = np.empty(n), np.empty((n, 2)), np.empty(n), np.empty(n)
    for i, m in enumerate(measurements):
        try:
            t[i] = m[F.TIMESTAMP]
            xy[i] = m[F.LOCATION][:2]
            yaw[i] = m[F.ROTATION]["yaw"]
            speed[i] = m[F.SPEED]
        except (KeyError, TypeError, IndexError, ValueError) as e:
            raise SchemaError(f"frame {m.get(F.FRAME, i) if isinstance(m, dict) else i}: {F.TIMESTAMP}, "
                              f"{F.LOCATION}, {F.ROTATION}.yaw and {F.SPEED} are required by {user}, "
                              f"got {e!r}") from e
    return t, xy, yaw, speed


def _extract(measurements: Sequence[dict[str, Any]], geo_reference: dict[str, Any] | None) -> _Inputs:
    t, loc, rot_yaw, speed = pose_arrays(measurements, "the EKF")
    n = len(measurements)
    has_imu = np.zeros(n, dtype=bool)
    gyro_z = np.zeros(n)
    accel_x = np.zeros(n)
    compass = np.zeros(n)
    has_gnss = np.zeros(n, dtype=bool)
    lat = np.zeros(n)
    lon = np.zeros(n)
    for i, m in enumerate(measurements):
        imu = m.get(F.IMU)
        if imu is not None:
            has_imu[i] = True
            gyro_z[i] = imu["gyroscope"][2]
            accel_x[i] = imu["accelerometer"][0]
            compass[i] = imu["compass"]
        gnss = m.get(F.GNSS)
        if gnss is not None:
            has_gnss[i] = True
            lat[i] = gnss["lat"]
            lon[i] = gnss["lon"]
    gnss_xy = np.zeros((n, 2))
    if has_gnss.any():
        if geo_reference is not None:
            lat0, lon0 = float(geo_reference["lat"]), float(geo_reference["lon"])
            origin_shift = np.zeros(2)   # local frame == world frame (docs/raw-log-format.md)
        else:
            first = int(np.argmax(has_gnss))
            lat0, lon0 = float(lat[first]), float(lon[first])
            # The first fix is the origin; express logged locations (fallback measurements) in the
            # same frame by the world offset of that frame's logged location.
            origin_shift = loc[first].copy()
        gnss_xy[has_gnss] = geodetic_to_local(lat[has_gnss], lon[has_gnss], lat0, lon0)
        loc = loc - origin_shift
    return _Inputs(t=t, has_imu=has_imu, gyro_z=gyro_z, accel_x=accel_x,
                   compass_yaw=wrap_angle(np.pi / 2.0 - compass), has_gnss=has_gnss, gnss_xy=gnss_xy,
                   loc_xy=loc, rot_yaw=wrap_angle(np.radians(rot_yaw)), speed=speed)


# The filter runs on plain Python floats: for a 4-state filter NumPy's per-call overhead costs more
# than the arithmetic (≈3× slower per frame). s is a list [x, y, yaw, v], P a 4×4 list of rows.

def _predict(s: list[float], p: list[list[float]], dt: float, yaw_rate: float, accel: float,
             q: tuple[float, float, float, float]) -> None:
    """In place: s ← f(s), P ← F P Fᵀ + Q for the unicycle model (F = I except rows x, y)."""
    c, sn, v = math.cos(s[_YAW]), math.sin(s[_YAW]), s[_V]
    a02, a03, a12, a13 = -v * sn * dt, c * dt, v * c * dt, sn * dt   # ∂(x, y)/∂(yaw, v)
    s[_X] += v * c * dt
    s[_Y] += v * sn * dt
    s[_YAW] = wrap_angle(s[_YAW] + yaw_rate * dt)
    s[_V] += accel * dt
    p2, p3 = p[_YAW], p[_V]
    p[_X] = [p[_X][j] + a02 * p2[j] + a03 * p3[j] for j in range(4)]   # rows of F P
    p[_Y] = [p[_Y][j] + a12 * p2[j] + a13 * p3[j] for j in range(4)]
    for row in p:                                                      # columns of (F P) Fᵀ
        row[_X], row[_Y] = row[_X] + a02 * row[_YAW] + a03 * row[_V], row[_Y] + a12 * row[_YAW] + a13 * row[_V]
    for i in range(4):
        p[i][i] += q[i]


def _update(s: list[float], p: list[list[float]], i: int, z: float, r: float) -> None:
    """In place: update state component ``i`` with a direct scalar measurement z (variance r).

    Measurements with diagonal noise are processed one component at a time, which equals the joint
    update and needs no matrix inverse (H is a unit row, so ``P Hᵀ`` is column ``i`` of P).
    """
    innov = z - s[i]
    if i == _YAW:  # the heading innovation is an angle difference
        innov = wrap_angle(innov)
    ph = [row[i] for row in p]          # P Hᵀ
    denom = ph[i] + r
    gain = [x / denom for x in ph]
    for a in range(4):
        s[a] += gain[a] * innov
        ga, row = gain[a], p[a]
        for b in range(4):
            row[b] -= ga * ph[b]
    s[_YAW] = wrap_angle(s[_YAW])


class EgoFilter:
    """The ego-state EKF one frame at a time: what :func:`filter_episode` runs over an episode, and
    what a closed-loop agent runs online on the live IMU/GNSS (the same code, so the same numbers).

    Args:
        cfg: noise parameters; defaults to ``EKFConfig()``.
        geo_reference: the GNSS projection origin ({lat, lon} deg, ``episode.json: geo_reference``);
            None takes the first GNSS fix as origin (the logged locations are then expressed in that
            frame from that fix on; see :func:`filter_episode` for the batch rule before it).
    """

    def __init__(self, cfg: EKFConfig | None = None, geo_reference: dict[str, Any] | None = None) -> None:
        self.cfg = cfg or EKFConfig()
        self._origin = None if geo_reference is None else (float(geo_reference["lat"]), float(geo_reference["lon"]))
        self._shift = (0.0, 0.0)          # world → local offset of logged locations (first fix, no reference)
        self._s: list[float] | None = None
        self._p: list[list[float]] = []
        self._prev: tuple[float, bool, float, float] | None = None    # t, has_imu, gyro_z, accel_x of the last frame

    def update(self, m: dict[str, Any]) -> np.ndarray:
        """Fold in the measurement record of the next frame; returns the state ``[x, y, yaw, v]``.

        Raises:
            SchemaError: the record lacks a field the filter needs, or time does not increase.
        """
        t, loc, rot_yaw, speed = pose_arrays([m], "the EKF")
        imu, gnss = m.get(F.IMU), m.get(F.GNSS)
        xy = None
        if gnss is not None:
            lat, lon = float(gnss["lat"]), float(gnss["lon"])
            if self._origin is None:
                self._origin, self._shift = (lat, lon), (float(loc[0, 0]), float(loc[0, 1]))
            xy = geodetic_to_local(np.array([lat]), np.array([lon]), *self._origin)[0]
        row = _Frame(t=float(t[0]), has_imu=imu is not None,
                     gyro_z=float(imu["gyroscope"][2]) if imu is not None else 0.0,
                     accel_x=float(imu["accelerometer"][0]) if imu is not None else 0.0,
                     compass_yaw=float(wrap_angle(np.pi / 2.0 - float(imu["compass"]))) if imu is not None else 0.0,
                     gnss_xy=None if xy is None else (float(xy[0]), float(xy[1])),
                     loc_xy=(float(loc[0, 0]) - self._shift[0], float(loc[0, 1]) - self._shift[1]),
                     rot_yaw=float(wrap_angle(np.radians(rot_yaw[0]))), speed=float(speed[0]))
        return np.asarray(self.advance(row, frame=m.get(F.FRAME)))

    def advance(self, z: "_Frame", frame: Any = None) -> list[float]:
        """One step from already extracted inputs (``filter_episode`` extracts a whole episode at once)."""
        cfg = self.cfg
        if self._s is None:                 # first frame: the state from its own measurements
            pos, pos_var = ((z.gnss_xy, cfg.gnss_sigma_m ** 2) if z.gnss_xy is not None
                            else (z.loc_xy, cfg.location_sigma_m ** 2))
            yaw, yaw_var = ((z.compass_yaw, cfg.compass_sigma_rad ** 2) if z.has_imu
                            else (z.rot_yaw, cfg.rotation_sigma_rad ** 2))
            self._s = [float(pos[0]), float(pos[1]), float(yaw), float(z.speed)]
            self._p = [[0.0] * 4 for _ in range(4)]
            for i, var in enumerate((pos_var, pos_var, yaw_var, cfg.init_speed_sigma_mps ** 2)):
                self._p[i][i] = var
        else:
            t0, had_imu, gyro_z, accel_x = self._prev  # type: ignore[misc]
            dt = z.t - t0
            if not dt > 0:
                raise SchemaError(f"frame {frame}: timestamps must strictly increase for the EKF, got {t0} then {z.t}")
            s, p = self._s, self._p
            # predict with the previous frame's IMU reading held over the interval
            if had_imu:
                yaw_rate, accel, sig_w, sig_a = gyro_z, accel_x, cfg.gyro_sigma_radps, cfg.accel_sigma_mps2
            else:
                yaw_rate, accel, sig_w, sig_a = 0.0, 0.0, cfg.cv_yaw_rate_sigma_radps, cfg.cv_accel_sigma_mps2
            q_jitter = cfg.position_jitter_m ** 2
            _predict(s, p, dt, yaw_rate, accel, (q_jitter, q_jitter, (sig_w * dt) ** 2, (sig_a * dt) ** 2))
            # position: GNSS when present, else the logged location
            pos, r_pos = ((z.gnss_xy, cfg.gnss_sigma_m ** 2) if z.gnss_xy is not None
                          else (z.loc_xy, cfg.location_sigma_m ** 2))
            _update(s, p, _X, pos[0], r_pos)
            _update(s, p, _Y, pos[1], r_pos)
            # heading (and speed without IMU): compass when the IMU is present, else the logged pose
            if z.has_imu:
                _update(s, p, _YAW, z.compass_yaw, cfg.compass_sigma_rad ** 2)
            else:
                _update(s, p, _YAW, z.rot_yaw, cfg.rotation_sigma_rad ** 2)
                _update(s, p, _V, z.speed, cfg.speed_sigma_mps ** 2)
            for i in range(4):              # keep P symmetric against round-off
                for j in range(i):
                    p[i][j] = p[j][i] = 0.5 * (p[i][j] + p[j][i])
        self._prev = (z.t, z.has_imu, z.gyro_z, z.accel_x)
        return list(self._s)


class _Frame(NamedTuple):
    """One frame's filter inputs (plain floats: for a 4-state filter NumPy's per-call overhead costs
    more than the arithmetic)."""

    t: float                                   # s
    has_imu: bool
    gyro_z: float                              # rad/s
    accel_x: float                             # m/s²
    compass_yaw: float                         # rad, yaw from the compass
    gnss_xy: tuple[float, float] | None        # m, local frame; None without a fix
    loc_xy: tuple[float, float]                # m, logged location in the same local frame
    rot_yaw: float                             # rad, logged rotation.yaw
    speed: float                               # m/s, logged speed


def filter_episode(measurements: Sequence[dict[str, Any]], geo_reference: dict[str, Any] | None = None,
                   cfg: EKFConfig | None = None) -> np.ndarray:
    """Run the EKF over one episode's valid measurements, in frame order (:class:`EgoFilter` per frame).

    Args:
        measurements: raw measurement records (``schemas/measurement.schema.json``) with strictly
            increasing timestamps; ``imu`` and ``gnss`` are used when present (see module docstring
            for the per-frame fallbacks).
        geo_reference: ``episode.json: geo_reference`` ({lat, lon} deg), the origin of the GNSS
            projection; ``None`` takes the first fix as origin (positions then differ from the world
            frame by a constant offset, removed again from the fallback measurements — of every
            frame, including those before the first fix).
        cfg: noise parameters; defaults to ``EKFConfig()``.

    Returns:
        (N, 4) float64 array of filtered ``[x m, y m, yaw rad in [-π, π), v m/s]`` per frame.

    Raises:
        SchemaError: a record lacks a field the filter needs, or timestamps do not increase.
    """
    n = len(measurements)
    out = np.zeros((n, 4))
    if n == 0:
        return out
    z = _extract(measurements, geo_reference)
    filt = EgoFilter(cfg, geo_reference)
    gnss = z.gnss_xy.tolist()
    for k, (t, has_imu, gyro_z, accel_x, compass_yaw, has_gnss, loc, rot_yaw, speed) in enumerate(zip(
            z.t.tolist(), z.has_imu.tolist(), z.gyro_z.tolist(), z.accel_x.tolist(), z.compass_yaw.tolist(),
            z.has_gnss.tolist(), z.loc_xy.tolist(), z.rot_yaw.tolist(), z.speed.tolist())):
        row = _Frame(t, has_imu, gyro_z, accel_x, compass_yaw, tuple(gnss[k]) if has_gnss else None, tuple(loc),
                     rot_yaw, speed)
        out[k] = filt.advance(row, frame=measurements[k].get(F.FRAME, k))
    return out
