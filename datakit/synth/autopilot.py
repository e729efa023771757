"""The scripted autopilot: pure-pursuit steering along the route and IDM speed control.

It is one controller of the :class:`~datakit.synth.world.World` (privileged: it reads the route,
the light ahead and the lead vehicle from the world, like CARLA's BasicAgent); a trained policy
replaces it in closed-loop evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from datakit.errors import ConfigError
from datakit.synth.vehicle import Control
from datakit.synth.world import World

__all__ = ["AutopilotConfig", "Autopilot", "SteerNoise"]


@dataclass
class AutopilotConfig:
    """Driving style of the autopilot."""

    cruise_speed: float = 8.0        # m/s on straight roads
    max_lateral_accel: float = 2.0   # m/s², bounds the speed in curves: v ≤ sqrt(a / κ)
    comfort_decel: float = 3.0       # m/s², IDM comfortable braking
    max_accel: float = 2.0           # m/s², IDM acceleration
    min_gap: float = 3.0             # m, standstill gap to the lead vehicle / the stop line margin
    headway: float = 1.2             # s, desired time gap to the lead vehicle
    lookahead_min: float = 3.0       # m, pure-pursuit lookahead at standstill
    lookahead_gain: float = 0.6      # s, lookahead grows by this × speed
    stop_for_yellow: bool = True     # brake for yellow whenever that is comfortable (False: go when
                                     # moving > 4 m/s and the stop line is less than 1 s away)

    def __post_init__(self) -> None:
        for name in ("cruise_speed", "max_lateral_accel", "comfort_decel", "max_accel", "lookahead_min"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"AutopilotConfig.{name} must be > 0, got {getattr(self, name)!r}")


class Autopilot:
    """Follows the world's route, stops at red lights, yields at junctions, keeps its distance to the
    lead vehicle and stops for pedestrians and vehicles in its path."""

    def __init__(self, cfg: AutopilotConfig | None = None) -> None:
        self.cfg = cfg or AutopilotConfig()
        self.target_speed = 0.0      # m/s: the speed its plan reaches a second ahead (the logged target_speed)

    def __call__(self, world: World) -> Control:
        """The control for the world's current frame."""
        return self.run_step(world)

    def target_accel(self, world: World) -> float:
        """Desired longitudinal acceleration (m/s²) from the IDM: lights, right of way, the lead and
        whatever stands in the path are its obstacles."""
        cfg, e, p = self.cfg, world.ego, world.params
        v = e.speed
        s_front = world.route_s + p.length / 2
        horizon = max(15.0, v * 3.0)
        curvature = world.route.max_curvature(world.route_s, world.route_s + horizon)
        v0 = min(cfg.cruise_speed, math.sqrt(cfg.max_lateral_accel / max(curvature, 1e-4)))
        remaining = world.route.length - s_front
        obstacles: list[tuple[float, float]] = [(remaining + cfg.min_gap, 0.0)]  # stop at the route end
        crossing, dist, state = world.light_ahead(s_front)
        if crossing is not None and state in ("red", "yellow"):
            # yellow: stop when that is still comfortable; an aggressive driver goes when it is
            # moving and reaches the line within a second (well inside the yellow phase)
            hurry = not cfg.stop_for_yellow and v > 4.0 and dist < v * 1.0
            stop = state == "red" or (dist > v * v / (2 * 6.0) and not hurry)
            if stop:
                obstacles.append((dist - 0.5 + cfg.min_gap, 0.0))  # the stop point is 0.5 m before the line
        wait = world.junction_wait()   # right of way: conflicting traffic in the junction, the oncoming, no room
        if wait is not None and wait > v * v / (2 * 6.0) - 0.5:
            obstacles.append((wait - 0.5 + cfg.min_gap, 0.0))
        lead, gap = world.lead()
        if lead is not None and gap is not None:
            obstacles.append((gap, lead.speed))
        # a pedestrian crossing or a vehicle standing in its path (not its lane's traffic, that is the lead)
        obstacles += world.obstacles_ahead(max(30.0, 3.0 * v + 15.0))
        acc = cfg.max_accel * (1 - (v / max(v0, 0.1)) ** 4)
        for gap_m, v_lead in obstacles:
            s_star = (cfg.min_gap + v * cfg.headway
                      + v * (v - v_lead) / (2 * math.sqrt(cfg.max_accel * cfg.comfort_decel)))
            acc -= cfg.max_accel * (max(s_star, 0.0) / max(gap_m, 0.05)) ** 2
        return acc

    def run_step(self, world: World) -> Control:
        """Steering by pure pursuit from the rear axle; throttle/brake invert the vehicle's speed model."""
        cfg, e, p = self.cfg, world.ego, world.params
        lookahead = cfg.lookahead_min + cfg.lookahead_gain * e.speed
        tx, ty = world.route.point_at(world.route_s + lookahead)
        rx = e.x - p.cg_to_rear * math.cos(e.yaw)
        ry = e.y - p.cg_to_rear * math.sin(e.yaw)
        alpha = math.atan2(ty - ry, tx - rx) - e.yaw
        ld = max(math.hypot(tx - rx, ty - ry), 1e-3)
        wheel = math.atan2(2 * p.wheelbase * math.sin(alpha), ld)
        steer = max(-1.0, min(1.0, -wheel / math.radians(p.max_steer_deg)))  # CARLA's sign: right is positive
        acc = self.target_accel(world)
        self.target_speed = max(0.0, e.speed + acc * 1.0)            # what it aims for, 1 s ahead
        coast = world.model.longitudinal_accel(Control(), e.speed)  # drag + rolling resistance
        if e.speed < 0.3 and acc < 0.3:
            return Control(steer=steer, throttle=0.0, brake=1.0 if acc < 0 else 0.3)
        if acc >= coast:
            full = world.model.longitudinal_accel(Control(throttle=1.0), e.speed) - coast
            throttle = (acc - coast) / max(full, 1e-3)
            return Control(steer=steer, throttle=min(max(throttle, 0.0), 1.0), brake=0.0)
        brake = (coast - acc) / p.max_decel
        return Control(steer=steer, throttle=0.0, brake=min(max(brake, 0.0), 1.0))


class SteerNoise:
    """Triangular steering perturbations for recovery data (Codevilla et al., CIL 2018, §V-A).

    Perturbations start at random (``rate`` per second on average), last 0.5-1.5 s and peak at up
    to ±``amplitude`` steer. The writer applies ``control.steer + noise`` to the vehicle but logs
    the autopilot's own control, so a dataset shows how to recover from the drift.

    Args:
        rate: 1/s, mean number of perturbations started per second (0 disables).
        rng: random generator (its own stream, so the rest of the episode's draws stay put).
        amplitude: largest peak, in steer units.
    """

    def __init__(self, rate: float, rng, amplitude: float = 0.35) -> None:
        if rate < 0:
            raise ConfigError(f"steer noise rate must be ≥ 0 per second, got {rate!r}")
        self.rate, self.rng, self.amplitude = rate, rng, amplitude
        self._start, self._length, self._peak = -1.0, 0.0, 0.0

    def __call__(self, t: float, dt: float) -> float:
        """The perturbation (steer units) to add at time ``t`` (s) for a step of ``dt`` (s)."""
        if self.rate == 0:
            return 0.0
        if t >= self._start + self._length and self.rng.random() < self.rate * dt:
            self._start, self._length = t, float(self.rng.uniform(0.5, 1.5))
            self._peak = float(self.rng.uniform(-self.amplitude, self.amplitude))
        phase = (t - self._start) / self._length if self._length > 0 else 1.0
        return self._peak * (1.0 - abs(2.0 * phase - 1.0)) if 0.0 <= phase <= 1.0 else 0.0
