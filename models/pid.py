"""The PID controller that turns predicted waypoints into steer, throttle and brake (plain numpy, no torch).

It is CARLA's agent controller (``PythonAPI/carla/agents/navigation/controller.py``: ``VehiclePIDController``
with ``PIDLateralController`` and ``PIDLongitudinalController``, the gains of its ``LocalPlanner``) with the
speeds in m/s. CARLA's longitudinal PID reads its speeds from ``agents.tools.misc.get_speed``, which returns
km/h, so its gains are per km/h; here they are multiplied by 3.6 (km/h per m/s) so that the throttle and brake
are the ones CARLA's controller would give. CARLA's lateral PID reads the signed angle between the vehicle's
forward vector and the direction to the target waypoint in rad (``math.acos`` of the cosine), so its gains
carry over unchanged.

What it steers towards: with ``hold`` (the default, the authors' agent) the predicted waypoints are projected
into the world with the car's pose when they are taken, and held there; the controller aims at the first held
waypoint still ahead of the car and takes the next prediction only when the car has passed the last one. A
prediction re-aimed every step (``hold="none"``, CARLA's local planner with a waypoint ``aim_distance``
ahead) turns a policy's step-to-step jitter into steering, and pursues a point that slides along a curve, so
the car cuts the inside of tight turns (measured on the held-out town's right turns with ideal waypoints:
``docs/evaluation.md`` § The controller).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from models._config import check_non_negative, check_positive_int, dataclass_from_dict

__all__ = ["PIDConfig", "PIDController", "KMH_PER_MS", "HOLD_MODES"]

# Conventions: waypoints in the ego frame, x forward, y left, m (as the APN predicts them); heading error
# in rad, positive when the aim point is to the left; steer in [-1, 1] with CARLA's sign, positive = right;
# throttle and brake in [0, 1]; speeds in m/s.

#: km/h per m/s: CARLA's longitudinal gains are per km/h of speed error, these are per m/s.
KMH_PER_MS = 3.6
#: What the controller aims at: ``all`` the held waypoints in turn, ``far`` the held far waypoint only, ``none``
#: the current prediction every step.
HOLD_MODES = ("all", "far", "none")


@dataclass
class PIDConfig:
    """Gains and limits; the defaults are CARLA's agents' (``LocalPlanner``, the paper's data-collection autopilot).

    CARLA's longitudinal gains K_P 1.0, K_I 0.05, K_D 0.0 act on a speed error in km/h; the defaults here
    are those × 3.6 (``KMH_PER_MS``) for an error in m/s, so the controller gives CARLA's throttle and brake.
    The lateral gains K_P 1.95, K_I 0.05, K_D 0.2 act on a heading error in rad in CARLA too and are
    unchanged (the current agents'; the LocalPlanner of older releases used K_I 0.07).

    ``dt`` defaults to 0.05 s, the 20 Hz fixed step CARLA's agents were tuned at (``1/20`` in its
    LocalPlanner), so the gains mean what they meant there. Set it to the dataset's frame period if the
    policy runs at another rate. Like CARLA, the integral term sums only the last ``integral_window`` errors
    (× dt), which bounds wind-up, so the speed loop keeps a small proportional offset under load: 0.1 km/h
    (0.03 m/s) against a drag that needs throttle 0.1, as CARLA's would.
    """

    lateral_kp: float = 1.95  # steer per rad of heading error (CARLA: the same, its error is in rad too)
    lateral_ki: float = 0.05  # steer per rad·s of summed heading error
    lateral_kd: float = 0.2  # steer per rad/s of heading-error rate
    longitudinal_kp: float = 3.6  # throttle per m/s of speed error (CARLA: 1.0 per km/h)
    longitudinal_ki: float = 0.18  # throttle per m (m/s · s) of summed speed error (CARLA: 0.05 per km/h·s)
    longitudinal_kd: float = 0.0  # throttle per m/s² of speed-error rate (CARLA: 0.0 per km/h/s)
    dt: float = 0.05  # s, control period
    integral_window: int = 10  # steps of error the I term sums (CARLA's error buffer)
    max_throttle: float = 0.75  # [0, 1]
    max_brake: float = 0.3  # [0, 1]
    max_steer: float = 0.8  # [0, 1], |steer| limit
    max_steer_rate: float = 2.0  # 1/s, largest |Δsteer| per second (CARLA's 0.1 per step at its 20 Hz)
    aim_distance: float = 4.0  # m: hold "none" steers towards the first waypoint at least this far (else the farthest)
    stop_speed: float = 0.4  # m/s: a target speed below this means stop (brake, no throttle)
    hold: str = "all"  # all | far | none: aim at world-held waypoints until passed (the authors'), or re-aim
    reach_m: float = 1.5  # m: a held waypoint less than this ahead of the car (ego-frame x) is passed

    def __post_init__(self) -> None:
        for name in ("lateral_kp", "lateral_ki", "lateral_kd", "longitudinal_kp", "longitudinal_ki",
                     "longitudinal_kd", "aim_distance", "stop_speed", "reach_m", "max_steer_rate"):
            check_non_negative("PIDConfig", name, getattr(self, name))
        if isinstance(self.dt, bool) or not isinstance(self.dt, (int, float)) or not math.isfinite(self.dt) or (
            self.dt <= 0
        ):
            raise ValueError(f"PIDConfig.dt must be a positive period in s, got {self.dt!r}")
        check_positive_int("PIDConfig", "integral_window", self.integral_window)
        for name in ("max_throttle", "max_brake", "max_steer"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 1):
                raise ValueError(f"PIDConfig.{name} must be a limit in (0, 1], got {value!r}")
        if not self.max_steer_rate > 0:
            raise ValueError(f"PIDConfig.max_steer_rate must be > 0 per second, got {self.max_steer_rate!r}")
        if self.hold not in HOLD_MODES:
            raise ValueError(f"PIDConfig.hold must be one of {', '.join(HOLD_MODES)}, got {self.hold!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PIDConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        return dataclass_from_dict(cls, d)


class _PID:
    """u = K_P e + K_I Σ_window e·dt + K_D Δe/dt, clipped to [-1, 1] (CARLA's PIDLateral/LongitudinalController).

    As in CARLA's ``_pid_control``, the I and D terms are 0 on the first step after a reset (CARLA computes
    them only once its error buffer holds two errors).
    """

    def __init__(self, kp: float, ki: float, kd: float, dt: float, window: int) -> None:
        self.kp, self.ki, self.kd, self.dt = kp, ki, kd, dt
        self.errors: deque[float] = deque(maxlen=window)
        self.previous: float | None = None  # last error, for the D term (kept apart so a window of 1 works)

    def reset(self) -> None:
        self.errors.clear()
        self.previous = None

    def step(self, error: float) -> float:
        self.errors.append(error)
        if self.previous is None:
            derivative = integral = 0.0
        else:
            derivative = (error - self.previous) / self.dt
            integral = sum(self.errors) * self.dt
        self.previous = error
        return float(np.clip(self.kp * error + self.ki * integral + self.kd * derivative, -1.0, 1.0))


class PIDController:
    """Waypoints + speed → (steer, throttle, brake), one call per control step; stateful (I and D terms)."""

    def __init__(self, cfg: PIDConfig | None = None) -> None:
        self.cfg = cfg or PIDConfig()
        c = self.cfg
        self._lateral = _PID(c.lateral_kp, c.lateral_ki, c.lateral_kd, c.dt, c.integral_window)
        self._longitudinal = _PID(c.longitudinal_kp, c.longitudinal_ki, c.longitudinal_kd, c.dt, c.integral_window)
        self._steer = 0.0  # last command, for the rate limit
        self._held: np.ndarray | None = None  # (K, 2) m, world: the waypoints being held (hold all | far)

    def reset(self) -> None:
        """Forget the error history, the held waypoints and the last steer (call at the start of each episode)."""
        self._lateral.reset()
        self._longitudinal.reset()
        self._steer = 0.0
        self._held = None

    def held_aim(self, waypoints: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
        """The held waypoint aimed at now, in the ego frame; takes ``waypoints`` when every held one is passed.

        Args:
            waypoints: (K, 2) this step's predicted ego-frame waypoints, m.
            pose: the car's world pose ``(x m, y m, yaw rad)`` (the agent's EKF estimate).

        Returns:
            (2,) the aim point, ego frame, m.
        """
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        for fresh in (False, True):
            if fresh or self._held is None:
                wp = waypoints if self.cfg.hold == "all" else waypoints[-1:]            # (K, 2) or (1, 2)
                self._held = np.stack([x + c * wp[:, 0] - s * wp[:, 1], y + s * wp[:, 0] + c * wp[:, 1]], axis=1)
            d = self._held - (x, y)                                                     # (K, 2) world m
            ego = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)   # (K, 2) ego m
            ahead = np.flatnonzero(ego[:, 0] >= self.cfg.reach_m)
            if ahead.size:
                return ego[ahead[0]]
        return ego[-1]                       # even the new prediction is within reach (standing still): its far end

    def aim_point(self, waypoints: np.ndarray) -> np.ndarray:
        """The waypoint steered towards: the first at least ``aim_distance`` m away, else the farthest.

        Args:
            waypoints: (K, 2) ego-frame waypoints, m.

        Returns:
            (2,) the chosen waypoint.
        """
        dist = np.hypot(waypoints[:, 0], waypoints[:, 1])  # (K,) m
        far = np.flatnonzero(dist >= self.cfg.aim_distance)
        return waypoints[far[0] if far.size else int(np.argmax(dist))]

    def step(self, waypoints: np.ndarray, speed: float, target_speed: float,
             pose: tuple[float, float, float] | None = None) -> tuple[float, float, float]:
        """One control step.

        Args:
            waypoints: (K, 2) ego-frame waypoints (x forward, y left), m.
            speed: current speed, m/s.
            target_speed: desired speed, m/s; below ``stop_speed`` the controller brakes to a stop.
            pose: the car's world pose ``(x m, y m, yaw rad)``, needed to hold waypoints (``hold`` all | far).

        Returns:
            (steer in [-max_steer, max_steer], positive = right; throttle in [0, max_throttle];
            brake in [0, max_brake]).

        Raises:
            ValueError: waypoints are not a finite (K, 2) array with K ≥ 1, a speed is not finite, or ``hold``
                needs a pose and none (or a non-finite one) is given.
        """
        wp = np.asarray(waypoints, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[0] < 1 or wp.shape[1] != 2:
            raise ValueError(f"PIDController.step: expected waypoints of shape (K, 2), got shape {wp.shape}")
        if not np.isfinite(wp).all():
            raise ValueError(f"PIDController.step: waypoints must be finite, got {wp.tolist()}")
        if not (math.isfinite(speed) and math.isfinite(target_speed)):
            raise ValueError(f"PIDController.step: speeds must be finite, got speed={speed}, "
                             f"target_speed={target_speed}")
        c = self.cfg
        if c.hold != "none" and (pose is None or not all(math.isfinite(v) for v in pose)):
            raise ValueError(f"PIDController.step: hold {c.hold!r} needs the car's finite world pose (x, y, yaw), "
                             f"got {pose!r}")

        # lateral: heading error towards the aim point, rad, positive to the left
        x, y = self.aim_point(wp) if c.hold == "none" else self.held_aim(wp, pose)  # type: ignore[arg-type]
        heading_error = math.atan2(y, x) if math.hypot(x, y) > 1e-6 else 0.0
        steer = -self._lateral.step(heading_error)  # a left target needs a negative (CARLA) steer
        rate = c.max_steer_rate * c.dt  # largest change this step
        steer = float(np.clip(steer, self._steer - rate, self._steer + rate))
        steer = float(np.clip(steer, -c.max_steer, c.max_steer))
        self._steer = steer

        # longitudinal: speed error, m/s (the gains are CARLA's per-km/h ones × 3.6); positive output is
        # throttle, negative is brake
        if target_speed < c.stop_speed:
            self._longitudinal.reset()  # don't carry wind-up from the stop into the next start
            return steer, 0.0, c.max_brake
        u = self._longitudinal.step(target_speed - speed)
        if u >= 0.0:
            return steer, min(u, c.max_throttle), 0.0
        return steer, 0.0, min(-u, c.max_brake)
