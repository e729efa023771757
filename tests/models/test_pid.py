"""Tests for models/pid.py: closed loop around a kinematic bicycle model, limits, reset, input checks."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

import models.pid
from models.pid import PIDConfig, PIDController

WHEELBASE = 2.5  # m
MAX_WHEEL_ANGLE = math.radians(70.0)  # rad at |steer| = 1 (CARLA's default vehicle)
RADIUS = 30.0  # m, the curve's radius (a left turn centred at (0, RADIUS))


def _closest_s(path: str, x: float, y: float) -> float:
    """Arc length of the path point closest to (x, y), m."""
    return x if path == "line" else RADIUS * math.atan2(x, RADIUS - y)


def _path_point(path: str, s: float) -> np.ndarray:
    if path == "line":
        return np.array([s, 0.0])
    a = s / RADIUS
    return np.array([RADIUS * math.sin(a), RADIUS * (1 - math.cos(a))])


def _cross_track(path: str, x: float, y: float) -> float:
    return abs(y) if path == "line" else abs(math.hypot(x, y - RADIUS) - RADIUS)


def _drive(path: str, y0: float, v0: float, target_speed: float, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Close the loop: waypoints 5 m and 10 m ahead on the path, in the ego frame → PID → bicycle model.

    Returns the cross-track error (m) and speed (m/s) at every step.
    """
    pid = PIDController(PIDConfig())
    dt = pid.cfg.dt
    x, y, yaw, v = 0.0, y0, 0.0, v0  # m, m, rad, m/s
    errors, speeds = [], []
    for _ in range(int(seconds / dt)):
        s = _closest_s(path, x, y)
        c, sn = math.cos(yaw), math.sin(yaw)
        ahead = [_path_point(path, s + d) - (x, y) for d in (5.0, 10.0)]
        # world → ego frame (x forward, y left)
        waypoints = np.array([[c * q[0] + sn * q[1], -sn * q[0] + c * q[1]] for q in ahead])
        steer, throttle, brake = pid.step(waypoints, v, target_speed)
        wheel = -steer * MAX_WHEEL_ANGLE  # CARLA steer > 0 turns right, i.e. a negative yaw rate
        accel = 4.0 * throttle - 8.0 * brake - 0.05 * v  # m/s², with a little drag
        x, y = x + v * c * dt, y + v * sn * dt
        yaw += v / WHEELBASE * math.tan(wheel) * dt
        v = max(0.0, v + accel * dt)
        errors.append(_cross_track(path, x, y))
        speeds.append(v)
    return np.array(errors), np.array(speeds)


def test_tracks_a_straight_line_from_an_offset() -> None:
    errors, _ = _drive("line", y0=1.5, v0=5.0, target_speed=6.0, seconds=15.0)
    assert errors[:20].max() > 1.0  # it did start off the line
    assert errors[-100:].max() < 0.05  # m, converged onto it


def test_tracks_a_curve() -> None:
    errors, _ = _drive("curve", y0=0.0, v0=6.0, target_speed=6.0, seconds=15.0)  # 90 m of a 30 m-radius turn
    assert errors.max() < 0.5  # m; aiming 5 m ahead cuts the corner a little
    straight_errors, _ = _drive("line", y0=0.0, v0=6.0, target_speed=6.0, seconds=3.0)
    assert straight_errors.max() < 1e-6  # and a straight path needs no correction at all


def test_settles_on_the_target_speed() -> None:
    _, speeds = _drive("line", y0=0.0, v0=0.0, target_speed=8.0, seconds=20.0)
    tail = speeds[-40:]  # the last 2 s
    assert abs(tail.mean() - 8.0) < 0.25  # m/s (CARLA's windowed I term leaves a small offset)
    assert tail.std() < 0.01  # settled, not oscillating
    assert speeds.max() < 8.5  # no big overshoot


def test_stop_target_brakes_to_standstill() -> None:
    _, speeds = _drive("line", y0=0.0, v0=8.0, target_speed=0.0, seconds=10.0)
    assert speeds[-1] == 0.0


def test_limits_and_steer_rate() -> None:
    cfg = PIDConfig()
    pid = PIDController(cfg)
    hard_left = np.array([[0.5, 5.0], [0.5, 10.0]])  # almost 90° to the left
    steers = []
    for _ in range(20):
        steer, throttle, brake = pid.step(hard_left, speed=0.0, target_speed=30.0)
        steers.append(steer)
        assert 0.0 <= throttle <= cfg.max_throttle and brake == 0.0
    assert steers[0] == pytest.approx(-cfg.max_steer_rate)  # negative: a left turn in CARLA's convention
    assert np.all(np.abs(np.diff(steers)) <= cfg.max_steer_rate + 1e-12)
    assert min(steers) == pytest.approx(-cfg.max_steer)
    assert throttle == cfg.max_throttle
    _, throttle, brake = pid.step(hard_left, speed=30.0, target_speed=5.0)  # far too fast
    assert throttle == 0.0 and brake == cfg.max_brake


def test_reset_forgets_history() -> None:
    pid = PIDController()
    wp = np.array([[5.0, 2.0], [10.0, 4.0]])
    first = pid.step(wp, 3.0, 5.0)
    for _ in range(5):
        pid.step(wp, 3.0, 5.0)
    assert pid.step(wp, 3.0, 5.0) != first
    pid.reset()
    assert pid.step(wp, 3.0, 5.0) == first


def test_aim_point_is_the_first_far_enough_waypoint() -> None:
    pid = PIDController(PIDConfig(aim_distance=4.0))
    assert pid.aim_point(np.array([[2.0, 0.0], [5.0, 1.0], [10.0, 0.0]])).tolist() == [5.0, 1.0]
    assert pid.aim_point(np.array([[1.0, 0.0], [2.0, 0.5]])).tolist() == [2.0, 0.5]  # none far enough: the farthest


def test_bad_inputs_are_named() -> None:
    pid = PIDController()
    with pytest.raises(ValueError, match=r"expected waypoints of shape \(K, 2\), got shape \(2, 3\)"):
        pid.step(np.zeros((2, 3)), 1.0, 1.0)
    with pytest.raises(ValueError, match="waypoints must be finite"):
        pid.step(np.array([[1.0, np.nan]]), 1.0, 1.0)
    with pytest.raises(ValueError, match="speeds must be finite, got speed=nan"):
        pid.step(np.ones((2, 2)), float("nan"), 1.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"dt": 0.0}, "PIDConfig.dt must be a positive period in s, got 0.0"),
        ({"lateral_kp": -1.0}, "PIDConfig.lateral_kp must be a finite number ≥ 0, got -1.0"),
        ({"longitudinal_ki": float("nan")}, "PIDConfig.longitudinal_ki must be a finite number ≥ 0, got nan"),
        ({"max_brake": 1.5}, r"PIDConfig.max_brake must be a limit in \(0, 1\], got 1.5"),
        ({"integral_window": 0}, "PIDConfig.integral_window must be a positive int, got 0"),
    ],
)
def test_config_errors_name_the_option(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PIDConfig(**kwargs)


def test_defaults_are_carlas_autopilot_and_round_trip() -> None:
    cfg = PIDConfig()
    assert (cfg.lateral_kp, cfg.lateral_ki, cfg.lateral_kd) == (1.95, 0.05, 0.2)
    assert (cfg.longitudinal_kp, cfg.longitudinal_ki, cfg.longitudinal_kd) == (1.0, 0.05, 0.0)
    assert PIDConfig.from_dict(cfg.to_dict()) == cfg


def test_module_does_not_import_torch() -> None:
    tree = ast.parse(Path(models.pid.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert "torch" not in imported and "numpy" in imported
