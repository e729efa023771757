"""World.step: events, route progress, traffic lights, lead vehicles and sensors against the kinematics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from datakit.schema import ROAD_OPTION
from datakit.synth import NPC, Autopilot, Control, World, WorldConfig, random_route
from datakit.synth.town import LANE_WIDTH, ROAD_HALF
from datakit.synth.world import EARTH_RADIUS, GEO_REFERENCE, OFF_ROAD_AREA

from .conftest import make_world, quiet, straight_route, turn_route


def test_steering_off_the_road_is_detected(town) -> None:
    world = make_world(town, straight_route(town))
    events = [world.step(Control(steer=-1.0, throttle=0.6)).events for _ in range(60)]  # full left (CARLA sign)
    assert any(e.lane_invasion for e in events)
    assert any(e.off_road for e in events)
    assert world.infractions.off_road >= 1
    first_invasion = next(i for i, e in enumerate(events) if e.lane_invasion)
    first_off = next(i for i, e in enumerate(events) if e.off_road)
    assert first_invasion < first_off  # crossing the centre line comes before leaving the road


def test_off_road_is_more_than_a_third_of_the_footprint_off_the_road_not_a_wheel_on_the_curb(town) -> None:
    # CARLA's CoRL 2017 benchmark: off road when more than 30 % of the car is off the road
    def off_road_with_overhang(share: float) -> bool:
        world = make_world(town, straight_route(town))
        e, width = world.ego, world.params.width
        edge = ROAD_HALF - LANE_WIDTH / 2            # m from the lane centre to the road's right edge
        right = e.yaw - math.pi / 2
        shift = edge - width / 2 + share * width     # this share of the width hangs over the edge
        world.ego = replace(e, x=e.x + shift * math.cos(right), y=e.y + shift * math.sin(right))
        return world.step(Control(brake=1.0)).events.off_road

    assert not off_road_with_overhang(0.0)
    assert not off_road_with_overhang(OFF_ROAD_AREA - 0.15)       # a wheel over the curb
    assert off_road_with_overhang(OFF_ROAD_AREA + 0.15)
    assert off_road_with_overhang(0.9)


def test_driving_into_a_stopped_vehicle_is_a_collision(town) -> None:
    world = make_world(town, straight_route(town), npcs=[NPC(s=20.0, cruise=0.0, speed=0.0)])
    hit = None
    for t in range(80):
        obs = world.step(Control(throttle=1.0))
        if obs.events.collision:
            hit = t
            break
    assert hit is not None and world.infractions.collisions == 1
    assert obs.lead_distance == 0.0  # bumpers touch


def test_autopilot_stops_at_red_then_goes_at_green(town) -> None:
    route = straight_route(town)
    junction = route.crossings[0]
    world = make_world(town, route)
    world.lights.fix(junction.node, "red")
    pilot = Autopilot()
    for _ in range(250):
        obs = world.step(pilot(world))
    front = world.route_s + world.params.length / 2
    assert obs.light_state == "red" and obs.light_affects_ego
    assert world.ego.speed < 0.05
    assert junction.s_entry - 4.0 < front < junction.s_entry  # waiting just before the stop line
    world.lights.fix(junction.node, "green")
    for _ in range(100):
        obs = world.step(pilot(world))
    assert world.route_s > junction.s_exit
    assert world.infractions.red_lights == 0 and world.infractions.collisions == 0


def test_driving_through_red_counts_a_red_light(town) -> None:
    route = straight_route(town)
    world = make_world(town, route)
    world.lights.fix(route.crossings[0].node, "red")
    pilot = Autopilot()
    flags = []
    for _ in range(120):
        c = pilot(world)
        flags.append(world.step(Control(steer=c.steer, throttle=0.7)).events.red_light)
    assert sum(flags) == 1 and world.infractions.red_lights == 1


def test_autopilot_follows_a_slow_lead_vehicle(town) -> None:
    route = random_route(town, np.random.default_rng(2), 400)
    world = make_world(town, route, npcs=[NPC(s=30.0, cruise=3.0, speed=3.0, varies_pace=False)])
    for node in town.junctions:
        world.lights.fix(node, "green")
    pilot = Autopilot()
    gaps, speeds = [], []
    for _ in range(150):
        obs = world.step(pilot(world))
        gaps.append(obs.lead_distance)
        speeds.append(world.ego.speed)
    assert all(g is not None for g in gaps)
    assert min(gaps) > 2.0 and world.infractions.collisions == 0
    assert abs(np.mean(speeds[-30:]) - 3.0) < 0.5          # matched the lead's speed
    lead = world.npcs[0]
    expected = world.traffic.route_s(lead, world.route_s) - lead.length / 2 - (world.route_s + world.params.length / 2)
    assert abs(gaps[-1] - expected) < 1e-9


def test_lead_distance_is_null_beyond_range(town) -> None:
    route = random_route(town, np.random.default_rng(5), 400)
    world = make_world(town, route, npcs=[NPC(s=150.0, cruise=0.0)], lead_range_m=100.0)
    assert world.observation.lead_distance is None
    assert world.observation.to_measurement()["lead_vehicle"] == {"distance": None}


def test_all_four_commands_occur_and_precede_turns(town) -> None:
    seen: set[int] = set()
    for seed in range(6):
        rng = np.random.default_rng(seed)
        route = random_route(town, rng, 600)
        world = World(town, route, quiet(), rng)
        pilot = Autopilot()
        for _ in range(600):
            seen.add(world.step(pilot(world)).command)
        previous_exit = 0.0
        for c in route.crossings:
            if c.junction:  # the turn is announced before the junction is entered, lane follow before that
                assert route.command_at(c.s_entry - 8.0) == c.command
                if c.s_entry - 16.0 > previous_exit + 1.0:
                    assert route.command_at(c.s_entry - 16.0) == ROAD_OPTION["LANEFOLLOW"]
            previous_exit = c.s_exit
    assert {ROAD_OPTION[k] for k in ("LEFT", "RIGHT", "STRAIGHT", "LANEFOLLOW")} <= seen


def test_imu_gnss_compass_agree_with_kinematics(town) -> None:
    route = turn_route(town, "left", "right")
    cfg = WorldConfig()
    world = make_world(town, route, seed=3)
    for node in town.junctions:
        world.lights.fix(node, "green")
    pilot = Autopilot()
    obs = [world.observation]
    for _ in range(300):
        obs.append(world.step(pilot(world)))
    dt = cfg.dt
    yaw = np.unwrap([o.ego.yaw for o in obs])
    gyro = np.array([o.imu_gyro[2] for o in obs])
    integrated = np.sum(gyro[1:]) * dt
    assert abs(integrated - (yaw[-1] - yaw[0])) < 0.05 + 4 * cfg.gyro_noise * dt * math.sqrt(len(obs))
    assert np.abs(np.diff(yaw)).sum() > 1.0  # the run did turn
    speed = np.array([o.ego.speed for o in obs])
    accel_x = np.array([o.imu_accel[0] for o in obs])
    assert np.abs(accel_x[1:] - np.diff(speed) / dt).mean() < 0.15
    assert abs(np.mean([o.imu_accel[2] for o in obs]) - 9.81) < 0.02
    lat0 = math.radians(GEO_REFERENCE["lat"])
    x = np.array([math.radians(o.gnss[1] - GEO_REFERENCE["lon"]) * EARTH_RADIUS * math.cos(lat0) for o in obs])
    y = np.array([math.radians(o.gnss[0] - GEO_REFERENCE["lat"]) * EARTH_RADIUS for o in obs])
    err = np.hypot(x - [o.ego.x for o in obs], y - [o.ego.y for o in obs])
    assert 0.2 * cfg.gnss_noise_m < np.sqrt(np.mean(err ** 2)) / math.sqrt(2) < 2 * cfg.gnss_noise_m
    compass_err = [((o.compass - (math.pi / 2 - o.ego.yaw)) + math.pi) % (2 * math.pi) - math.pi for o in obs]
    assert np.abs(compass_err).max() < 5 * cfg.compass_noise
    assert all(0 <= o.compass < 2 * math.pi for o in obs)


def test_route_progress_and_completion(town) -> None:
    route = straight_route(town)
    world = make_world(town, route)
    for node in town.junctions:
        world.lights.fix(node, "green")
    pilot = Autopilot()
    completion = [world.completion]
    for _ in range(600):
        world.step(pilot(world))
        completion.append(world.completion)
        if world.done:
            break
    assert world.done and completion[-1] > 0.99
    assert all(b >= a for a, b in zip(completion, completion[1:]))
    assert world.distance_m > 0.95 * (route.length - 2.0)


def test_metrics_report_infractions_per_km(town) -> None:
    world = make_world(town, straight_route(town))
    for _ in range(60):
        world.step(Control(steer=1.0, throttle=0.6))
    m = world.metrics()
    assert m["off_road"] == world.infractions.off_road >= 1
    assert m["infractions_per_km"] == m["infractions"] / m["distance_km"] and 0 <= m["route_completion"] < 1


def test_logged_steer_has_carlas_sign_right_is_positive(town) -> None:
    # the native format logs control.steer with CARLA's sign (positive = right), as real CARLA logs
    # do; the PID controller (models/pid.py) uses the same sign, so closed-loop driving agrees
    for turn, sign in (("right", 1.0), ("left", -1.0)):
        route = turn_route(town, turn)
        world = make_world(town, route)
        for n in route.crossings:
            world.lights.fix(n.node, "green")
        pilot = Autopilot()
        yaw0 = world.ego.yaw
        steers = []
        while world.route_s < route.crossings[0].s_exit:
            c = pilot(world)
            world.step(c)
            steers.append(c.steer)
        turned = math.remainder(world.ego.yaw - yaw0, math.tau)  # CCW-positive: a left turn is > 0
        assert -sign * turned > math.radians(60)
        assert sign * sum(steers) > 0
