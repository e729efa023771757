"""Tests of datakit/kalman.py: the IMU + GNSS EKF on synthetic trajectories, fallbacks, heading wrap."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import ConfigError, SchemaError
from datakit.ingest.kalman import EARTH_RADIUS_M, EKFConfig, filter_episode, geodetic_to_local, wrap_angle
from datakit.schema import F

GEO = {"lat": 48.1, "lon": 11.5, "alt": 500.0}
DT = 0.05
GNSS_SIGMA = 1.0


def to_geodetic(x: float, y: float, ref: dict[str, float] = GEO) -> tuple[float, float]:
    """The projection of docs/raw-log-format.md (world metres → WGS84 degrees)."""
    lat = ref["lat"] + y / EARTH_RADIUS_M * 180.0 / math.pi
    lon = ref["lon"] + x / (EARTH_RADIUS_M * math.cos(math.radians(ref["lat"]))) * 180.0 / math.pi
    return lat, lon


def trajectory(kind: str, n: int, seed: int = 0, imu: bool = True, gnss: bool = True,
               speed: float = 8.0, radius: float = 25.0) -> tuple[list[dict[str, Any]], np.ndarray]:
    """A noisy-sensor episode along a straight line or a circle; returns (measurements, true [x, y, yaw])."""
    rng = np.random.default_rng(seed)
    ms, truth = [], []
    for k in range(n):
        t = k * DT
        if kind == "circle":
            w = speed / radius
            th = w * t
            x, y, yaw, yaw_rate, lat_acc = radius * math.sin(th), radius - radius * math.cos(th), th, w, speed * w
        else:
            yaw = math.radians(30.0)
            x, y, yaw_rate, lat_acc = speed * t * math.cos(yaw), speed * t * math.sin(yaw), 0.0, 0.0
        m: dict[str, Any] = {F.FRAME: k, F.TIMESTAMP: t, F.LOCATION: [x, y, 0.0],
                             F.ROTATION: {"roll": 0.0, "pitch": 0.0, "yaw": math.degrees(wrap_angle(yaw))},
                             F.SPEED: speed, F.CONTROL: {"steer": 0.0, "throttle": 0.3, "brake": 0.0}, F.COMMAND: 4}
        if imu:
            m[F.IMU] = {"accelerometer": [rng.normal(0, 0.2), lat_acc + rng.normal(0, 0.2), 9.81],
                        "gyroscope": [0.0, 0.0, yaw_rate + rng.normal(0, 0.02)],
                        "compass": (math.pi / 2 - yaw + rng.normal(0, 0.05)) % (2 * math.pi)}
        if gnss:
            lat, lon = to_geodetic(x + rng.normal(0, GNSS_SIGMA), y + rng.normal(0, GNSS_SIGMA))
            m[F.GNSS] = {"lat": lat, "lon": lon, "alt": 500.0}
        ms.append(m)
        truth.append((x, y, wrap_angle(yaw)))
    return ms, np.array(truth)


def gnss_xy(ms: list[dict[str, Any]]) -> np.ndarray:
    return geodetic_to_local(np.array([m[F.GNSS]["lat"] for m in ms]), np.array([m[F.GNSS]["lon"] for m in ms]),
                             GEO["lat"], GEO["lon"])


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(axis=1).mean()))


@pytest.mark.parametrize("kind", ["straight", "circle"])
def test_filtered_position_beats_raw_gnss(kind: str) -> None:
    ms, truth = trajectory(kind, 400)
    out = filter_episode(ms, GEO)
    assert out.shape == (400, 4) and np.isfinite(out).all()
    raw, filt = rmse(gnss_xy(ms)[50:], truth[50:, :2]), rmse(out[50:, :2], truth[50:, :2])
    assert raw > 1.0                          # the GNSS noise really is there
    assert filt < 0.5 * raw, (filt, raw)
    np.testing.assert_allclose(out[50:, 3], 8.0, atol=0.5)   # speed observed through GNSS + accel only


def test_heading_wraps_across_pi() -> None:
    # Three counter-clockwise laps of the circle: the heading jumps from +π to −π once per lap.
    n = int(3 * 2 * math.pi * 25.0 / 8.0 / DT)
    ms, truth = trajectory("circle", n)
    out = filter_episode(ms, GEO)
    assert (out[:, 2] >= -math.pi).all() and (out[:, 2] < math.pi).all()
    err = np.abs(wrap_angle(out[:, 2] - truth[:, 2]))
    assert err.max() < 0.1, err.max()
    crossings = np.sum(np.abs(np.diff(out[:, 2])) > math.pi)
    assert crossings == 3


def test_without_geo_reference_first_fix_is_origin() -> None:
    ms, truth = trajectory("straight", 200)
    with_ref, without = filter_episode(ms, GEO), filter_episode(ms, None)
    first_fix = gnss_xy(ms)[0]
    np.testing.assert_allclose(without[:, :2] + first_fix, with_ref[:, :2], atol=1e-6)
    np.testing.assert_allclose(without[:, 2:], with_ref[:, 2:], atol=1e-9)


def test_fallbacks_without_imu_or_gnss_follow_the_logged_pose() -> None:
    for imu, gnss in ((False, True), (True, False), (False, False)):
        ms, truth = trajectory("circle", 300, imu=imu, gnss=gnss)
        out = filter_episode(ms, GEO)
        assert np.isfinite(out).all()
        tol = 0.6 if gnss else 0.15            # logged location is a far better measurement than GNSS
        assert rmse(out[20:, :2], truth[20:, :2]) < tol, (imu, gnss)
        assert np.abs(wrap_angle(out[20:, 2] - truth[20:, 2])).max() < 0.15, (imu, gnss)


def test_mixed_frames_and_timestamp_gaps() -> None:
    ms, truth = trajectory("circle", 300)
    for k in range(100, 140):                   # a GNSS outage and an IMU dropout
        del ms[k][F.GNSS]
    for k in range(200, 210):
        del ms[k][F.IMU]
    keep = [m for i, m in enumerate(ms) if not 150 <= i < 170]   # quarantined frames leave a 1 s gap
    keep_truth = np.array([p for i, p in enumerate(truth) if not 150 <= i < 170])
    out = filter_episode(keep, GEO)
    assert rmse(out[20:, :2], keep_truth[20:, :2]) < 0.6


def test_non_increasing_timestamps_and_missing_fields() -> None:
    ms, _ = trajectory("straight", 5)
    ms[3][F.TIMESTAMP] = ms[2][F.TIMESTAMP]
    with pytest.raises(SchemaError, match="frame 3: timestamps must strictly increase"):
        filter_episode(ms, GEO)
    ms, _ = trajectory("straight", 5)
    del ms[2][F.SPEED]
    with pytest.raises(SchemaError, match=r"frame 2: timestamp, location, rotation.yaw and speed are required "
                                          r"by the EKF, got KeyError\('speed'\)"):
        filter_episode(ms, GEO)
    assert filter_episode([], GEO).shape == (0, 4)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="EKFConfig.compass_sigma_rad must be a finite number > 0, got 0"):
        EKFConfig(compass_sigma_rad=0)
    # A filter that trusts GNSS absolutely reproduces the raw fixes.
    ms, _ = trajectory("straight", 50)
    out = filter_episode(ms, GEO, EKFConfig(gnss_sigma_m=1e-6))
    np.testing.assert_allclose(out[:, :2], gnss_xy(ms), atol=1e-4)


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-5000, 5000), y=st.floats(-5000, 5000), lat0=st.floats(-70, 70), lon0=st.floats(-179, 179))
def test_geodetic_projection_round_trip(x: float, y: float, lat0: float, lon0: float) -> None:
    lat, lon = to_geodetic(x, y, {"lat": lat0, "lon": lon0})
    np.testing.assert_allclose(geodetic_to_local(np.array([lat]), np.array([lon]), lat0, lon0)[0], [x, y], atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(a=st.floats(-100.0, 100.0))
def test_wrap_angle_range(a: float) -> None:
    w = wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9) and math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_on_the_synthetic_town(tmp_path: Any) -> None:
    """The synthetic town's IMU/GNSS conventions (docs/raw-log-format.md) agree with the filter's."""
    import json

    from datakit.synth import SynthConfig, synthesize

    synthesize(SynthConfig(out=tmp_path, episodes=1, frames=80, size=16, seed=5))
    ep = next(p for p in tmp_path.iterdir() if p.is_dir())
    meta = json.loads((ep / "episode.json").read_text())
    ms = [json.loads(f.read_text()) for f in sorted((ep / "measurements").glob("*.json"))]
    out = filter_episode(ms, meta["geo_reference"])
    truth = np.array([m[F.LOCATION][:2] for m in ms])
    fixes = geodetic_to_local(np.array([m[F.GNSS]["lat"] for m in ms]), np.array([m[F.GNSS]["lon"] for m in ms]),
                              meta["geo_reference"]["lat"], meta["geo_reference"]["lon"])
    assert rmse(out[10:, :2], truth[10:]) < 0.8 * rmse(fixes[10:], truth[10:])
    yaw = np.radians([m[F.ROTATION]["yaw"] for m in ms])
    assert np.abs(wrap_angle(out[:, 2] - yaw)).max() < 0.1


@pytest.mark.parametrize("geo", [GEO, None])
@pytest.mark.parametrize("imu, gnss", [(True, True), (False, True), (True, False), (False, False)])
def test_online_filter_equals_the_episode_filter(geo, imu: bool, gnss: bool) -> None:
    """A closed-loop agent runs EgoFilter frame by frame: exactly the numbers ingest computed."""
    from datakit.ingest.kalman import EgoFilter

    ms, _ = trajectory("circle", 120, imu=imu, gnss=gnss)
    filt = EgoFilter(geo_reference=geo)
    online = np.stack([filt.update(m) for m in ms])
    np.testing.assert_array_equal(online, filter_episode(ms, geo))
