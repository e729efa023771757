"""Kinematic bicycle model and control clamping."""

from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st

from datakit.synth.vehicle import Control, KinematicBicycle, VehicleParams


def test_control_clipped_clamps_ranges_and_nan() -> None:
    c = Control(steer=3.0, throttle=float("nan"), brake=-1.0).clipped()
    assert (c.steer, c.throttle, c.brake) == (1.0, 0.0, 0.0)


def test_straight_acceleration_and_braking_to_rest() -> None:
    model = KinematicBicycle()
    s = KinematicBicycle.at_rest(0.0, 0.0, 0.0)
    for _ in range(50):
        s = model.step(s, Control(throttle=1.0), 0.1)
    assert s.speed > 8.0 and abs(s.y) < 1e-9 and s.x > 15.0
    assert s.accel_body[0] > 0
    for _ in range(50):
        s = model.step(s, Control(brake=1.0), 0.1)
    assert s.speed == 0.0  # no reverse


def test_steady_turn_radius_matches_geometry() -> None:
    p = VehicleParams()
    model = KinematicBicycle(p)
    s = KinematicBicycle.at_rest(0.0, 0.0, 0.0, speed=5.0)
    for _ in range(30):  # let the steering actuator settle
        s = model.step(s, Control(steer=-0.5, throttle=0.2), 0.05)  # CARLA's sign: negative steers left
    delta = 0.5 * math.radians(p.max_steer_deg)
    beta = math.atan(p.cg_to_rear * math.tan(delta) / p.wheelbase)
    expected_rate = s.speed * math.sin(beta) / p.cg_to_rear
    assert abs(s.yaw_rate - expected_rate) < 0.02 * expected_rate
    assert abs(s.accel_body[1] - s.speed * s.yaw_rate) < 0.3  # centripetal: v·ψ̇ to the left


@given(st.lists(st.tuples(st.floats(-3, 3) | st.just(float("nan")), st.floats(-1, 2) | st.just(float("nan")),
                          st.floats(-1, 2) | st.just(float("nan"))), min_size=1, max_size=60))
@settings(max_examples=40, deadline=None)
def test_any_control_sequence_keeps_the_state_physical(controls) -> None:
    p = VehicleParams()
    model = KinematicBicycle(p)
    s = KinematicBicycle.at_rest(0.0, 0.0, 0.3, speed=4.0)
    for steer, throttle, brake in controls:
        s = model.step(s, Control(steer, throttle, brake), 0.1)
        values = (s.x, s.y, s.yaw, s.speed, s.wheel_angle, s.vx, s.vy, s.yaw_rate, *s.accel_body)
        assert all(math.isfinite(v) for v in values)
        assert s.speed >= 0 and abs(s.wheel_angle) <= math.radians(p.max_steer_deg) + 1e-9
        assert -math.pi <= s.yaw <= math.pi
        assert abs(math.hypot(s.vx, s.vy) - s.speed) < 1e-9


def test_steer_noise_is_bounded_triangular_and_off_at_zero_rate() -> None:
    import numpy as np

    from datakit.synth.autopilot import SteerNoise

    off = SteerNoise(0.0, np.random.default_rng(0))
    assert all(off(t * 0.1, 0.1) == 0.0 for t in range(100))
    noise = SteerNoise(0.5, np.random.default_rng(0), amplitude=0.3)
    values = [noise(t * 0.1, 0.1) for t in range(3000)]
    assert max(abs(v) for v in values) <= 0.3
    active = np.mean([v != 0.0 for v in values])
    assert 0.2 < active < 0.6  # ≈ rate × mean duration (1 s), minus overlaps
