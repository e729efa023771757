"""Tests for models/pid.py: closed loop around a kinematic bicycle model, equality with CARLA's controller
(km/h gains), limits, reset, input checks."""

from __future__ import annotations

import ast
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest

import models.pid
from models.pid import KMH_PER_MS, PIDConfig, PIDController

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


def _drive(path: str, y0: float, v0: float, target_speed: float, seconds: float,
           hold: str = "all") -> tuple[np.ndarray, np.ndarray]:
    """Close the loop: waypoints 5 m and 10 m ahead on the path, in the ego frame → PID → bicycle model.

    Returns the cross-track error (m) and speed (m/s) at every step.
    """
    pid = PIDController(PIDConfig(hold=hold))
    dt = pid.cfg.dt
    x, y, yaw, v = 0.0, y0, 0.0, v0  # m, m, rad, m/s
    errors, speeds = [], []
    for _ in range(int(seconds / dt)):
        s = _closest_s(path, x, y)
        c, sn = math.cos(yaw), math.sin(yaw)
        ahead = [_path_point(path, s + d) - (x, y) for d in (5.0, 10.0)]
        # world → ego frame (x forward, y left)
        waypoints = np.array([[c * q[0] + sn * q[1], -sn * q[0] + c * q[1]] for q in ahead])
        steer, throttle, brake = pid.step(waypoints, v, target_speed, (x, y, yaw))
        wheel = -steer * MAX_WHEEL_ANGLE  # CARLA steer > 0 turns right, i.e. a negative yaw rate
        accel = 4.0 * throttle - 8.0 * brake - 0.05 * v  # m/s², with a little drag
        x, y = x + v * c * dt, y + v * sn * dt
        yaw += v / WHEELBASE * math.tan(wheel) * dt
        v = max(0.0, v + accel * dt)
        errors.append(_cross_track(path, x, y))
        speeds.append(v)
    return np.array(errors), np.array(speeds)


@pytest.mark.parametrize("hold", ["all", "none"])
def test_tracks_a_straight_line_from_an_offset(hold: str) -> None:
    errors, _ = _drive("line", y0=1.5, v0=5.0, target_speed=6.0, seconds=15.0, hold=hold)
    assert errors[:20].max() > 1.0  # it did start off the line
    assert errors[-100:].max() < 0.05  # m, converged onto it


@pytest.mark.parametrize("hold, bound", [("all", 0.3), ("none", 0.5)])
def test_tracks_a_curve(hold: str, bound: float) -> None:
    errors, _ = _drive("curve", y0=0.0, v0=6.0, target_speed=6.0, seconds=15.0, hold=hold)  # 90 m of R 30 m
    assert errors.max() < bound  # m; aiming ahead cuts the corner a little, held waypoints less
    straight_errors, _ = _drive("line", y0=0.0, v0=6.0, target_speed=6.0, seconds=3.0, hold=hold)
    assert straight_errors.max() < 1e-6  # and a straight path needs no correction at all


def test_held_waypoints_stay_in_the_world_until_passed() -> None:
    pid = PIDController(PIDConfig(hold="all", reach_m=1.5))
    first = np.array([[5.0, 1.0], [10.0, 2.0]])
    assert pid.held_aim(first, (0.0, 0.0, 0.0)).tolist() == [5.0, 1.0]
    # 2 m on, heading north-east: the held point is the same world point (5, 1) seen from the new pose
    aim = pid.held_aim(np.array([[5.0, -3.0], [10.0, -6.0]]), (2.0, 0.0, math.pi / 4))
    c = math.cos(math.pi / 4)
    assert aim == pytest.approx([c * 3.0 + c * 1.0, -c * 3.0 + c * 1.0])
    assert pid.held_aim(first, (4.0, 1.0, 0.0)).tolist() == pytest.approx([6.0, 1.0])   # the near one passed: far
    retarget = pid.held_aim(first, (9.0, 2.0, 0.0))                                    # both passed: the new ones
    assert retarget.tolist() == pytest.approx([5.0, 1.0])
    far = PIDController(PIDConfig(hold="far"))
    assert far.held_aim(first, (0.0, 0.0, 0.0)).tolist() == [10.0, 2.0]
    with pytest.raises(ValueError, match=r"hold 'all' needs the car's finite world pose \(x, y, yaw\), got None"):
        pid.step(first, 1.0, 1.0)


def test_settles_on_the_target_speed() -> None:
    _, speeds = _drive("line", y0=0.0, v0=0.0, target_speed=8.0, seconds=20.0)
    tail = speeds[-40:]  # the last 2 s
    # CARLA's windowed I term leaves a proportional offset: the drag at 8 m/s needs throttle 0.05·8/4 = 0.1, and
    # u = K_P e + K_I·(10 e·dt) = (3.6 + 0.18·0.5) e, so e = 0.1 / 3.69 m/s (0.1 km/h, as in CARLA)
    assert tail.mean() == pytest.approx(8.0 - 0.1 / 3.69, abs=2e-3)
    assert tail.std() < 1e-3  # settled, not oscillating
    assert speeds.max() < 8.0  # approaches from below: no overshoot
    assert np.argmax(speeds > 7.9) * PIDConfig().dt < 3.5  # s; full throttle (0.75 → 3 m/s²) takes 2.7 s


# ---- equality with CARLA's controller ----------------------------------------------------------------------
# CARLA's agents (PythonAPI/carla/agents/navigation: LocalPlanner's gains, dt = 1/20, controller.py's PIDs)
CARLA_LATERAL = (1.95, 0.05, 0.2)  # K_P, K_I, K_D on the heading error in rad
CARLA_LONGITUDINAL = (1.0, 0.05, 0.0)  # K_P, K_I, K_D on the speed error in km/h (get_speed returns km/h)
CARLA_DT, CARLA_MAX_THROTTLE, CARLA_MAX_BRAKE, CARLA_MAX_STEER = 0.05, 0.75, 0.3, 0.8


class _CarlaPID:
    """CARLA's ``_pid_control``: a 10-error deque; D and I only once it holds two errors; clipped to [-1, 1]."""

    def __init__(self, k_p: float, k_i: float, k_d: float, dt: float = CARLA_DT) -> None:
        self.k_p, self.k_i, self.k_d, self.dt = k_p, k_i, k_d, dt
        self.buffer: deque[float] = deque(maxlen=10)

    def __call__(self, error: float) -> float:
        self.buffer.append(error)
        if len(self.buffer) >= 2:
            de = (self.buffer[-1] - self.buffer[-2]) / self.dt
            ie = sum(self.buffer) * self.dt
        else:
            de = ie = 0.0
        return float(np.clip(self.k_p * error + self.k_d * de + self.k_i * ie, -1.0, 1.0))


def _carla_longitudinal(acceleration: float) -> tuple[float, float]:
    """VehiclePIDController.run_step: the PID output split into (throttle, brake)."""
    if acceleration >= 0.0:
        return min(acceleration, CARLA_MAX_THROTTLE), 0.0
    return 0.0, min(abs(acceleration), CARLA_MAX_BRAKE)


def _speed_plant(v: float, throttle: float, brake: float, dt: float) -> float:
    """A simple longitudinal vehicle: 4 m/s² at full throttle, 8 m/s² at full brake, a little drag."""
    return max(0.0, v + (4.0 * throttle - 8.0 * brake - 0.05 * v) * dt)


def _step_response(control) -> np.ndarray:
    """(throttle, brake) per step for 0 → 8 m/s for 8 s, then 8 → 3 m/s for 6 s; ``control(v, target)`` in m/s."""
    v, out = 0.0, []
    for target in [8.0] * 160 + [3.0] * 120:
        throttle, brake = control(v, target)
        out.append((throttle, brake))
        v = _speed_plant(v, throttle, brake, CARLA_DT)
    return np.array(out)


def _ours(cfg: PIDConfig):
    pid, ahead = PIDController(cfg), np.array([[5.0, 0.0], [10.0, 0.0]])
    return lambda v, target: pid.step(ahead, v, target, (0.0, 0.0, 0.0))[1:]


def _carlas():
    pid = _CarlaPID(*CARLA_LONGITUDINAL)
    return lambda v, target: _carla_longitudinal(pid(target * 3.6 - v * 3.6))  # get_speed: km/h


def test_step_response_equals_carlas_controller_in_kmh() -> None:
    ours = _step_response(_ours(PIDConfig()))
    carla = _step_response(_carlas())
    np.testing.assert_allclose(ours, carla, rtol=0, atol=1e-9)
    throttle, brake = carla[:, 0], carla[:, 1]
    # the comparison covers the unsaturated range and the brake, not only the limits
    assert ((throttle > 0.01) & (throttle < CARLA_MAX_THROTTLE - 0.01)).sum() > 100
    assert ((brake > 0.01) & (brake < CARLA_MAX_BRAKE)).sum() >= 1 and brake.max() == CARLA_MAX_BRAKE


def test_carlas_gains_applied_to_m_per_s_would_be_3_6_times_too_weak() -> None:
    weak = PIDConfig(longitudinal_kp=1.0, longitudinal_ki=0.05, longitudinal_kd=0.0)  # the old, unconverted defaults
    difference = np.abs(_step_response(_ours(weak)) - _step_response(_carlas())).max()
    assert difference > 0.05


def test_steer_equals_carlas_lateral_controller() -> None:
    # CARLA's error: the angle between the forward vector and the vector to the waypoint (acos, rad), negative when
    # the cross product's z is negative; in CARLA's left-handed frame (y right) that is a waypoint to the left
    lateral, past, expected = _CarlaPID(*CARLA_LATERAL), 0.0, []
    pid, got = PIDController(PIDConfig(hold="none")), []         # CARLA's: this step's waypoint
    for k in range(60):
        x, y_left = 6.0, 4.0 * math.sin(0.25 * k)  # an aim point swinging left and right, ego frame
        w = np.array([x, -y_left, 0.0])  # CARLA's frame: y to the right
        v = np.array([1.0, 0.0, 0.0])  # the forward vector
        angle = math.acos(np.clip(w @ v / (np.linalg.norm(w) * np.linalg.norm(v)), -1.0, 1.0))
        if np.cross(v, w)[2] < 0:
            angle = -angle
        steer = float(np.clip(lateral(angle), past - 0.1, past + 0.1))  # VehiclePIDController: rate, then limit
        past = min(CARLA_MAX_STEER, steer) if steer >= 0 else max(-CARLA_MAX_STEER, steer)
        expected.append(past)
        got.append(pid.step(np.array([[x, y_left]]), 5.0, 5.0)[0])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    assert min(expected) < -0.3 and max(expected) > 0.3  # both directions, beyond the first rate-limited steps


def test_stop_target_brakes_to_standstill() -> None:
    _, speeds = _drive("line", y0=0.0, v0=8.0, target_speed=0.0, seconds=10.0)
    assert speeds[-1] == 0.0


@pytest.mark.parametrize("dt", [0.05, 0.1])
def test_limits_and_steer_rate(dt: float) -> None:
    cfg = PIDConfig(hold="none", dt=dt)
    pid = PIDController(cfg)
    hard_left = np.array([[0.5, 5.0], [0.5, 10.0]])  # almost 90° to the left
    steers = []
    for _ in range(20):
        steer, throttle, brake = pid.step(hard_left, speed=0.0, target_speed=30.0)
        steers.append(steer)
        assert 0.0 <= throttle <= cfg.max_throttle and brake == 0.0
    per_step = cfg.max_steer_rate * dt  # the rate is per second: 0.1 per step at CARLA's 20 Hz, 0.2 at 10 Hz
    assert steers[0] == pytest.approx(-per_step)  # negative: a left turn in CARLA's convention
    assert np.all(np.abs(np.diff(steers)) <= per_step + 1e-12)
    assert min(steers) == pytest.approx(-cfg.max_steer)
    assert throttle == cfg.max_throttle
    _, throttle, brake = pid.step(hard_left, speed=30.0, target_speed=5.0)  # far too fast
    assert throttle == 0.0 and brake == cfg.max_brake


def test_reset_forgets_history() -> None:
    pid = PIDController()
    wp = np.array([[5.0, 2.0], [10.0, 4.0]])
    first = pid.step(wp, 3.0, 5.0, (0.0, 0.0, 0.0))
    for i in range(5):
        pid.step(wp, 3.0, 5.0, (0.5 * i, 0.0, 0.0))
    assert pid.step(wp, 3.0, 5.0, (3.0, 0.0, 0.0)) != first
    pid.reset()
    assert pid.step(wp, 3.0, 5.0, (0.0, 0.0, 0.0)) == first


def test_aim_point_is_the_first_far_enough_waypoint() -> None:
    pid = PIDController(PIDConfig(aim_distance=4.0))
    assert pid.aim_point(np.array([[2.0, 0.0], [5.0, 1.0], [10.0, 0.0]])).tolist() == [5.0, 1.0]
    assert pid.aim_point(np.array([[1.0, 0.0], [2.0, 0.5]])).tolist() == [2.0, 0.5]  # none far enough: the farthest


def test_bad_inputs_are_named() -> None:
    pid = PIDController(PIDConfig(hold="none"))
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
        ({"hold": "sometimes"}, "PIDConfig.hold must be one of all, far, none, got 'sometimes'"),
        ({"max_steer_rate": 0.0}, "PIDConfig.max_steer_rate must be a finite number ≥ 0, got 0.0|must be > 0"),
    ],
)
def test_config_errors_name_the_option(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PIDConfig(**kwargs)


def test_defaults_are_carlas_autopilot_and_round_trip() -> None:
    cfg = PIDConfig()
    assert (cfg.lateral_kp, cfg.lateral_ki, cfg.lateral_kd) == CARLA_LATERAL  # rad in both
    longitudinal = (cfg.longitudinal_kp, cfg.longitudinal_ki, cfg.longitudinal_kd)
    assert longitudinal == pytest.approx(tuple(KMH_PER_MS * k for k in CARLA_LONGITUDINAL))  # per km/h → per m/s
    assert longitudinal == (3.6, 0.18, 0.0)
    assert (cfg.dt, cfg.integral_window, cfg.max_throttle, cfg.max_brake, cfg.max_steer) == (0.05, 10, 0.75, 0.3, 0.8)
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
