"""Tests of datakit/targets.py: waypoints on hand-built paths, classes, ego state, config, properties."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import ConfigError, SchemaError
from datakit.ingest.targets import (
    TargetsConfig,
    branch_of,
    branch_waypoints,
    compute_targets,
    future_waypoints,
    lead_class_of,
    light_of,
    path_waypoints,
    speed_ahead,
)
from datakit.schema import BRANCH_OF_ROAD_OPTION, ROAD_OPTION, F, T

DT = 0.1


def rec(frame: int, x: float, y: float, yaw_deg: float = 0.0, t: float | None = None, speed: float = 1.0,
        command: int = 4, **extra: Any) -> dict[str, Any]:
    m = {F.FRAME: frame, F.TIMESTAMP: frame * DT if t is None else t, F.LOCATION: [x, y, 0.0],
         F.ROTATION: {"roll": 0.0, "pitch": 0.0, "yaw": yaw_deg}, F.SPEED: speed,
         F.CONTROL: {"steer": 0.0, "throttle": 0.0, "brake": 0.0}, F.COMMAND: command}
    m.update(extra)
    return m


def episode(points: list[tuple[float, float]], yaws: list[float] | None = None, **extra: Any) -> list[dict[str, Any]]:
    yaws = yaws if yaws is not None else [0.0] * len(points)
    return [rec(i, x, y, yaw, **extra) for i, ((x, y), yaw) in enumerate(zip(points, yaws))]


def waypoints(targets: list[dict[str, Any]]) -> list[tuple[list[list[float]], list[bool]]]:
    return [(t[T.WAYPOINTS], t[T.WAYPOINTS_VALID]) for t in targets]


# ---- waypoints ----------------------------------------------------------------------------------

def test_straight_path_exact_and_masked_at_the_end() -> None:
    out = compute_targets(episode([(float(i), 0.0) for i in range(15)]), DT)   # 1 m per frame, 14 m long
    assert waypoints(out)[:5] == [([[5.0, 0.0], [10.0, 0.0]], [True, True])] * 5
    assert waypoints(out)[4] == ([[5.0, 0.0], [10.0, 0.0]], [True, True])     # exactly 10 m left: still valid
    assert waypoints(out)[5] == ([[5.0, 0.0], [0.0, 0.0]], [True, False])
    assert waypoints(out)[9] == ([[5.0, 0.0], [0.0, 0.0]], [True, False])
    assert waypoints(out)[10:] == [([[0.0, 0.0], [0.0, 0.0]], [False, False])] * 5
    assert len(out) == 15                                                     # masked, not dropped


def test_interpolates_inside_segments_and_rotates_into_the_ego_frame() -> None:
    # Heading north (yaw 90°) in 3 m steps: 5 m lies inside the second segment.
    pts = [(2.0, 3.0 * i) for i in range(6)]
    (wp, ok), = waypoints(compute_targets(episode(pts, [90.0] * 6), DT)[:1])
    assert ok == [True, True]
    np.testing.assert_allclose(wp, [[5.0, 0.0], [10.0, 0.0]], atol=1e-12)


def test_curved_path_l_shape() -> None:
    # East 3 m, then a left turn and north: at frame 0 (heading east) 5 m along is (3, 2), 10 m is (3, 7).
    pts = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)] + [(3.0, float(k)) for k in range(1, 9)]
    out = compute_targets(episode(pts), DT)
    np.testing.assert_allclose(out[0][T.WAYPOINTS], [[3.0, 2.0], [3.0, 7.0]], atol=1e-12)
    # frame 3, at the corner and already turned (yaw 90°): the path is straight ahead
    out = compute_targets(episode(pts, [0.0] * 3 + [90.0] * 9), DT)
    np.testing.assert_allclose(out[3][T.WAYPOINTS], [[5.0, 0.0], [0.0, 0.0]], atol=1e-12)
    assert out[3][T.WAYPOINTS_VALID] == [True, False]                            # only 8 m follow


def test_stationary_vehicle_waiting_then_driving() -> None:
    # Waits 5 frames at the origin (red light), then drives east 2 m per frame.
    pts = [(0.0, 0.0)] * 5 + [(2.0 * k, 0.0) for k in range(1, 10)]
    out = compute_targets(episode(pts), DT)
    for i in range(5):
        assert out[i][T.WAYPOINTS] == [[5.0, 0.0], [10.0, 0.0]] and out[i][T.WAYPOINTS_VALID] == [True, True]
    assert all(math.isfinite(v) for t in out for wp in t[T.WAYPOINTS] for v in wp)


def test_fully_stationary_and_single_frame_episodes() -> None:
    out = compute_targets(episode([(4.0, 4.0)] * 6), DT)
    assert waypoints(out) == [([[0.0, 0.0], [0.0, 0.0]], [False, False])] * 6
    assert all(math.isfinite(v) for t in out for v in t[T.EGO_STATE])
    one = compute_targets(episode([(1.0, 2.0)]), DT)
    assert waypoints(one) == [([[0.0, 0.0], [0.0, 0.0]], [False, False])]
    assert compute_targets([], DT) == []


def test_short_path_masks_only_the_far_waypoint() -> None:
    out = compute_targets(episode([(0.0, 0.0), (3.0, 0.0), (7.0, 0.0)]), DT)   # 7 m of future path
    assert waypoints(out)[0] == ([[5.0, 0.0], [0.0, 0.0]], [True, False])


def test_time_mode() -> None:
    cfg = TargetsConfig(mode="time", waypoint_times=(0.5, 1.0))
    out = compute_targets(episode([(1.0 * i, 0.0) for i in range(15)], speed=10.0), DT, cfg)  # 10 m/s
    np.testing.assert_allclose(out[0][T.WAYPOINTS], [[5.0, 0.0], [10.0, 0.0]], atol=1e-9)
    assert out[4][T.WAYPOINTS_VALID] == [True, True]      # t = 0.4 s, episode ends at 1.4 s
    assert out[5][T.WAYPOINTS_VALID] == [True, False]
    # between frames: 0.25 s ahead of frame 0 lies half-way between frames 2 and 3
    cfg = TargetsConfig(mode="time", waypoint_times=(0.25,))
    np.testing.assert_allclose(compute_targets(episode([(1.0 * i, 0.0) for i in range(5)]), DT, cfg)[0][T.WAYPOINTS],
                               [[2.5, 0.0]], atol=1e-9)


def test_timestamp_gap_cuts_the_future_path() -> None:
    # Frames 5.. were quarantined: the next valid frame comes 2 s later (> 5 frame periods).
    ms = [rec(i, 2.0 * i, 0.0) for i in range(5)] + [rec(i, 2.0 * i, 0.0, t=2.0 + i * DT) for i in range(5, 12)]
    out = compute_targets(ms, DT)
    assert out[0][T.WAYPOINTS_VALID] == [True, False]     # 8 m before the gap: far waypoint not interpolated
    assert out[0][T.WAYPOINTS] == [[5.0, 0.0], [0.0, 0.0]]
    assert out[5][T.WAYPOINTS_VALID] == [True, True]      # after the gap the path is whole again
    assert compute_targets(ms, DT, TargetsConfig(max_gap_frames=100.0))[0][T.WAYPOINTS_VALID] == [True, True]


# ---- speed ahead ----------------------------------------------------------------------------------

def test_speed_ahead_is_the_speed_one_second_later() -> None:
    # accelerating 0 → 2.9 m/s over 30 frames at 10 Hz: speed(t) = t
    ms = [rec(i, 0.05 * i * i * DT, 0.0, speed=i * DT) for i in range(30)]
    out = compute_targets(ms, DT)
    assert out[0][T.SPEED_AHEAD] == pytest.approx(1.0) and out[19][T.SPEED_AHEAD] == pytest.approx(2.9)
    assert all(T.SPEED_AHEAD not in o for o in out[20:])          # the episode ends within the second
    half = compute_targets(ms, DT, TargetsConfig(speed_ahead_s=0.25))
    assert half[3][T.SPEED_AHEAD] == pytest.approx(0.55)           # interpolated between frames 5 and 6


def test_speed_ahead_stops_at_a_gap_and_waits_at_a_stop() -> None:
    t = np.round(np.concatenate([np.arange(4) * 0.1, 2.0 + np.arange(14) * 0.1]), 6)   # a 1.7 s hole after 0.3 s
    speed = np.concatenate([np.zeros(4), np.full(7, 4.0), np.full(7, 6.0)])          # 4 m/s from 2.0 s, 6 from 2.7
    ahead, ok = speed_ahead(t, speed, 1.0, max_gap_s=0.5)
    assert ok.tolist() == [False] * 4 + [True] * 4 + [False] * 10      # the future beyond the hole is not guessed
    assert ahead[4] == pytest.approx(6.0) and ahead[0] == 0.0
    ahead, ok = speed_ahead(t, speed, 1.0)      # no gap limit: interpolated across it, 0.7 s into 1.7 s
    assert ok[0] and ahead[0] == pytest.approx(4.0 * 0.7 / 1.7) and ahead[3] == pytest.approx(4.0 * 1.0 / 1.7)
    assert speed_ahead(t, speed, 1.0, max_gap_s=0.5)[0][4:8].tolist() == pytest.approx([6.0] * 4)
    assert len(speed_ahead(np.zeros(0), np.zeros(0), 1.0)[0]) == 0


# ---- classes ------------------------------------------------------------------------------------

@pytest.mark.parametrize("distance, expected", [(0.0, 0), (9.99, 0), (10.0, 1), (19.5, 1), (20.0, 2), (30.0, 3),
                                                (39.9, 3), (40.0, 4), (99.0, 4), (150.0, 4), (None, 4)])
def test_lead_class_bins(distance: float | None, expected: int) -> None:
    assert lead_class_of({"distance": distance}) == expected


@pytest.mark.parametrize("state, expected", [("red", 0), ("yellow", 0), ("green", 1), ("none", 1)])
def test_light_binary(state: str, expected: int) -> None:
    assert light_of({"state": state, "affects_ego": True}) == expected


def test_branch_of_every_road_option_and_bad_command() -> None:
    assert {name: branch_of(v) for name, v in ROAD_OPTION.items()} == {
        "VOID": 0, "LEFT": 2, "RIGHT": 3, "STRAIGHT": 1, "LANEFOLLOW": 0, "CHANGELANELEFT": 0, "CHANGELANERIGHT": 0}
    with pytest.raises(SchemaError, match=r"command must be one of \[-1, 1, 2, 3, 4, 5, 6\], got 7"):
        branch_of(7)


def test_optional_sources_stay_absent() -> None:
    with_all = episode([(float(i), 0.0) for i in range(3)], lead_vehicle={"distance": 12.0},
                       traffic_light={"state": "yellow", "affects_ego": True}, command=1, speed=3.5)
    t = compute_targets(with_all, DT)[0]
    assert (t[T.LEAD_CLASS], t[T.LIGHT], t[T.BRANCH], t[T.SPEED]) == (1, 0, 2, 3.5)
    bare = compute_targets(episode([(float(i), 0.0) for i in range(3)]), DT)[0]
    assert T.LEAD_CLASS not in bare and T.LIGHT not in bare
    assert set(bare) == {T.WAYPOINTS, T.WAYPOINTS_VALID, T.WAYPOINTS_SOURCE, T.BRANCH, T.SPEED, T.EGO_STATE}
    assert bare[T.WAYPOINTS_SOURCE] == "driven"                       # no route logged: the driven path


# ---- ego state ----------------------------------------------------------------------------------

def test_ego_state_normalisation_without_sensors() -> None:
    # No IMU/GNSS: the EKF follows the logged pose and speed (10 m/s east, 1 m per 0.1 s).
    out = compute_targets(episode([(100.0 + i, 50.0) for i in range(20)], speed=10.0), DT)
    first, last = out[0][T.EGO_STATE], out[-1][T.EGO_STATE]
    assert len(first) == 6 and first[:2] == [0.0, 0.0]
    np.testing.assert_allclose(last, [0.19, 0.0, 1.0, 0.0, 1.0, 0.0], atol=5e-3)
    cfg = TargetsConfig(position_scale_m=10.0, velocity_scale_mps=5.0)
    np.testing.assert_allclose(compute_targets(episode([(100.0 + i, 50.0) for i in range(20)], speed=10.0), DT, cfg)
                               [-1][T.EGO_STATE][:3], [1.9, 0.0, 2.0], atol=5e-2)


# ---- config and input errors --------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "space"}, "TargetsConfig.mode must be one of"),
    ({"waypoint_distances": (10.0, 5.0)}, "TargetsConfig.waypoint_distances must be a non-empty, strictly increasing"),
    ({"waypoint_times": ()}, "TargetsConfig.waypoint_times must be"),
    ({"position_scale_m": 0.0}, "TargetsConfig.position_scale_m must be a finite number > 0, got 0.0"),
    ({"max_gap_frames": float("nan")}, "TargetsConfig.max_gap_frames must be"),
    ({"ekf": {"gnss_sigma_m": -1.0}}, "EKFConfig.gnss_sigma_m must be a finite number > 0, got -1.0"),
    ({"ekf": {"gps_sigma": 1.0}}, "TargetsConfig.ekf: "),
    ({"waypoint_distances": 5.0}, "TargetsConfig.waypoint_distances must be a tuple of numbers, got 5.0"),
])
def test_config_errors_name_the_option(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("(", r"\(")):
        TargetsConfig(**kwargs)


def test_config_round_trips_through_dict() -> None:
    cfg = TargetsConfig(mode="time", waypoint_times=(0.3, 0.9))
    assert TargetsConfig(**cfg.to_dict()) == cfg


def test_bad_input_errors() -> None:
    with pytest.raises(ConfigError, match="dt must be a finite number of seconds > 0, got 0"):
        compute_targets(episode([(0.0, 0.0)]), 0)
    broken = episode([(0.0, 0.0), (1.0, 0.0)])
    del broken[1][F.LOCATION]
    with pytest.raises(SchemaError, match=r"frame 1: timestamp, location, rotation.yaw and speed are required "
                                          r"by the targets, got KeyError\('location'\)"):
        compute_targets(broken, DT)


def test_vectorised_on_a_long_episode() -> None:
    n = 5000
    th = np.arange(n) * 0.01
    xy = np.stack([30 * np.sin(th), 30 - 30 * np.cos(th)], axis=1)
    wp, ok = future_waypoints(xy, th, np.arange(n) * DT, (5.0, 10.0))
    assert wp.shape == (n, 2, 2) and ok[: n - 40].all() and not ok[-1].any()
    # On a circle of radius 30 m the point s metres ahead is (R sin(s/R), R(1 − cos(s/R))) in the ego
    # frame; the polyline (0.3 m chords) matches to well under a millimetre.
    expected = [[30 * math.sin(s / 30), 30 * (1 - math.cos(s / 30))] for s in (5.0, 10.0)]
    np.testing.assert_allclose(wp[100], expected, atol=1e-3)


# ---- properties ---------------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(heading=st.floats(-360.0, 360.0), step=st.floats(0.05, 3.0), x0=st.floats(-1e3, 1e3), y0=st.floats(-1e3, 1e3),
       n=st.integers(2, 60))
def test_straight_path_at_constant_heading(heading: float, step: float, x0: float, y0: float, n: int) -> None:
    c, s = math.cos(math.radians(heading)), math.sin(math.radians(heading))
    pts = [(x0 + c * step * i, y0 + s * step * i) for i in range(n)]
    for i, t in enumerate(compute_targets(episode(pts, [heading] * n), DT)):
        left = step * (n - 1 - i)
        for k, h in enumerate((5.0, 10.0)):
            if left >= h + 1e-6:
                assert t[T.WAYPOINTS_VALID][k]
                np.testing.assert_allclose(t[T.WAYPOINTS][k], [h, 0.0], atol=1e-6)
            elif left < h - 1e-6:
                assert not t[T.WAYPOINTS_VALID][k] and t[T.WAYPOINTS][k] == [0.0, 0.0]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), angle=st.floats(-math.pi, math.pi), pivot=st.tuples(st.floats(-50, 50),
                                                                                         st.floats(-50, 50)),
       mode=st.sampled_from(["distance", "time"]))
def test_rotation_and_translation_invariance(seed: int, angle: float, pivot: tuple[float, float], mode: str) -> None:
    rng = np.random.default_rng(seed)
    n = 40
    steps = rng.uniform(0.0, 1.5, n - 1) * (rng.random(n - 1) > 0.2)     # some stationary frames
    yaw = np.cumsum(rng.normal(0, 0.2, n))
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(steps[:, None] * np.stack([np.cos(yaw[1:]), np.sin(yaw[1:])], 1), 0)])
    t = np.arange(n) * DT
    hs = (5.0, 10.0) if mode == "distance" else (0.5, 1.0)
    wp, ok = future_waypoints(xy, yaw, t, hs, mode)
    c, s = math.cos(angle), math.sin(angle)
    rot = (xy - pivot) @ np.array([[c, s], [-s, c]]) + pivot               # rotate every point by `angle`
    wp2, ok2 = future_waypoints(rot, yaw + angle, t, hs, mode)
    assert (ok == ok2).all()
    np.testing.assert_allclose(wp2, wp, atol=1e-6)
    assert np.isfinite(wp).all()


def test_branch_map_is_total_over_road_options() -> None:
    assert set(ROAD_OPTION.values()) == set(BRANCH_OF_ROAD_OPTION)


# ---- lane-centre (route) waypoints and every branch ---------------------------------------------------

def _lane(y: float = 0.0, start: float = 2.0, n: int = 20) -> list[list[float]]:
    """A route as synth logs it: points 2 m apart along y = ``y`` heading east, starting ``start`` m ahead."""
    return [[start + 2.0 * i, y, 0.0] for i in range(n)]


def test_route_labels_bring_a_drifted_car_back_where_driven_labels_keep_the_drift() -> None:
    """The recovery label (CIL; the authors' planner waypoints): the lane centre, not the driven path."""
    offsets = 0.8 * np.sin(np.linspace(0.0, 3.0, 40))                   # a car weaving around y = 0 (steer noise)
    pts = [(1.0 * i, float(o)) for i, o in enumerate(offsets)]
    routes = [_lane(0.0, start=x + 2.0) for x, _ in pts]
    eps = [rec(i, x, y, route=r) for i, ((x, y), r) in enumerate(zip(pts, routes))]
    lane = compute_targets(eps, DT)
    driven = compute_targets(eps, DT, TargetsConfig(mode="distance"))
    assert all(t[T.WAYPOINTS_SOURCE] == "route" for t in lane) and all(t[T.WAYPOINTS_SOURCE] == "driven"
                                                                       for t in driven)
    y_lane = np.array([t[T.WAYPOINTS][0][1] for t in lane[:25]])         # w5 lateral, ego frame (yaw 0)
    y_driven = np.array([t[T.WAYPOINTS][0][1] for t in driven[:25]])
    np.testing.assert_allclose(y_lane, -offsets[:25], atol=1e-9)         # exactly back onto the centre line
    slope = np.polyfit(offsets[:25], y_driven, 1)[0]
    assert slope > -0.5                                                   # the driven path holds the drift


@settings(max_examples=60, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-40.0, 40.0), st.floats(-5.0, 1.5), st.floats(0.5, 4.0))
def test_path_waypoints_on_a_straight_lane_are_exact(offset: float, yaw_deg: float, start: float,
                                                    spacing: float) -> None:
    path = np.array([[start + spacing * i, 0.0] for i in range(int(40 / spacing) + 2)])
    wp, ok = path_waypoints(np.array([0.0, offset]), math.radians(yaw_deg), path, (5.0, 10.0))
    assert ok.all()
    world = np.array([[5.0, 0.0], [10.0, 0.0]]) - (0.0, offset)          # the foot of the car is x = 0
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    expected = np.stack([c * world[:, 0] + s * world[:, 1], -s * world[:, 0] + c * world[:, 1]], axis=1)
    np.testing.assert_allclose(wp, expected, atol=1e-9)


def test_path_waypoints_mask_what_the_path_does_not_reach() -> None:
    wp, ok = path_waypoints(np.zeros(2), 0.0, np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [6.0, 0.0]]), (5.0, 10.0))
    assert ok.tolist() == [True, False] and wp[1].tolist() == [0.0, 0.0]
    assert path_waypoints(np.zeros(2), 0.0, None, (5.0,))[1].tolist() == [False]
    assert path_waypoints(np.zeros(2), 0.0, np.array([[1.0, 1.0]]), (5.0,))[1].tolist() == [False]


def test_every_branch_gets_its_own_manoeuvre() -> None:
    """LBC's teacher: each branch supervised with its manoeuvre's lane centre where the junction allows it."""
    straight, left = _lane(0.0), [[2.0, 0.0, 0.0], [4.0, 0.0, 0.0]] + [[4.0, 2.0 * i, 0.0] for i in range(1, 12)]
    p = np.zeros(2)
    wps, ok = branch_waypoints(p, 0.0, 0, straight, {"straight": straight, "left": left}, (5.0, 10.0))
    assert ok.tolist() == [[True, True], [True, True], [True, True], [False, False]]   # no right turn there
    np.testing.assert_allclose(wps[2], [[4.0, 1.0], [4.0, 6.0]], atol=1e-9)            # left: 4 m on, then north
    np.testing.assert_allclose(wps[0], wps[1])                                          # follow = the route
    wps, ok = branch_waypoints(p, 0.0, 2, left, {"left": left}, (5.0, 10.0))            # in the junction: its own
    assert ok.tolist() == [[False, False], [False, False], [True, True], [False, False]]
    wps, ok = branch_waypoints(p, 0.0, 0, straight, {}, (5.0, 10.0))                    # no junction within reach
    assert ok.all() and all(np.allclose(wps[b], wps[0]) for b in range(4))
    wps, ok = branch_waypoints(p, 0.0, 3, straight, None, (5.0, 10.0))                  # a source without options
    assert ok.tolist() == [[False, False], [False, False], [False, False], [True, True]]


def test_compute_targets_writes_the_branch_targets_and_the_on_policy_speed() -> None:
    eps = [rec(i, float(i), 0.0, route=_lane(0.0, start=i + 2.0), route_options={}, speed=2.0,
               target_speed=6.5, **({"driver": "policy"} if i < 3 else {})) for i in range(30)]
    out = compute_targets(eps, DT)
    assert np.array(out[0][T.BRANCH_WAYPOINTS]).shape == (4, 2, 2) and all(all(v) for v in out[0][
        T.BRANCH_WAYPOINTS_VALID])
    assert [t[T.SPEED_AHEAD] for t in out[:4]] == [6.5, 6.5, 6.5, 2.0]   # the expert's aim, where the policy drove
    bare = compute_targets(episode([(float(i), 0.0) for i in range(3)]), DT)[0]
    assert T.BRANCH_WAYPOINTS not in bare                                 # no route: nothing to supervise them with
