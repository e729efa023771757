"""The PID controller that turns predicted waypoints into steer, throttle and brake (plain numpy, no torch)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from models._config import check_non_negative, check_positive_int, dataclass_from_dict

__all__ = ["PIDConfig", "PIDController"]

# Conventions: waypoints in the ego frame, x forward, y left, m (as the APN predicts them); heading error
# in rad, positive when the aim point is to the left; steer in [-1, 1] with CARLA's sign, positive = right;
# throttle and brake in [0, 1]; speeds in m/s.


@dataclass
class PIDConfig:
    """Gains and limits; the defaults are CARLA's BasicAgent (the paper's data-collection autopilot).

    ``dt`` defaults to 0.05 s, the 20 Hz fixed step CARLA's autopilot PID was tuned at (``1/20`` in its
    BasicAgent), so the gains mean what they meant there. Set it to the dataset's frame period if the
    policy runs at another rate. Like CARLA, the integral term sums only the last ``integral_window`` errors
    (× dt), which bounds wind-up; with K_I = 0.05 it is small, so the speed loop keeps a small proportional
    offset under load (about 0.1 m/s against a drag needing throttle 0.1).
    """

    lateral_kp: float = 1.95  # 1/rad: steer per rad of heading error
    lateral_ki: float = 0.05  # 1/(rad·s)
    lateral_kd: float = 0.2  # s/rad
    longitudinal_kp: float = 1.0  # throttle per m/s of speed error
    longitudinal_ki: float = 0.05  # 1/m
    longitudinal_kd: float = 0.0  # s²/m
    dt: float = 0.05  # s, control period
    integral_window: int = 10  # steps of error the I term sums (CARLA's error buffer)
    max_throttle: float = 0.75  # [0, 1]
    max_brake: float = 0.3  # [0, 1]
    max_steer: float = 0.8  # [0, 1], |steer| limit
    max_steer_rate: float = 0.1  # largest |Δsteer| per step
    aim_distance: float = 4.0  # m: steer towards the first waypoint at least this far (else the farthest)
    stop_speed: float = 0.4  # m/s: a target speed below this means stop (brake, no throttle)

    def __post_init__(self) -> None:
        for name in ("lateral_kp", "lateral_ki", "lateral_kd", "longitudinal_kp", "longitudinal_ki",
                     "longitudinal_kd", "aim_distance", "stop_speed"):
            check_non_negative("PIDConfig", name, getattr(self, name))
        if isinstance(self.dt, bool) or not isinstance(self.dt, (int, float)) or not math.isfinite(self.dt) or (
            self.dt <= 0
        ):
            raise ValueError(f"PIDConfig.dt must be a positive period in s, got {self.dt!r}")
        check_positive_int("PIDConfig", "integral_window", self.integral_window)
        for name in ("max_throttle", "max_brake", "max_steer", "max_steer_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 1):
                raise ValueError(f"PIDConfig.{name} must be a limit in (0, 1], got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PIDConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        return dataclass_from_dict(cls, d)


class _PID:
    """u = K_P e + K_I Σ_window e·dt + K_D Δe/dt, clipped to [-1, 1] (CARLA's PIDLateral/LongitudinalController)."""

    def __init__(self, kp: float, ki: float, kd: float, dt: float, window: int) -> None:
        self.kp, self.ki, self.kd, self.dt = kp, ki, kd, dt
        self.errors: deque[float] = deque(maxlen=window)

    def reset(self) -> None:
        self.errors.clear()

    def step(self, error: float) -> float:
        derivative = (error - self.errors[-1]) / self.dt if self.errors else 0.0
        self.errors.append(error)
        integral = sum(self.errors) * self.dt
        return float(np.clip(self.kp * error + self.ki * integral + self.kd * derivative, -1.0, 1.0))


class PIDController:
    """Waypoints + speed → (steer, throttle, brake), one call per control step; stateful (I and D terms)."""

    def __init__(self, cfg: PIDConfig | None = None) -> None:
        self.cfg = cfg or PIDConfig()
        c = self.cfg
        self._lateral = _PID(c.lateral_kp, c.lateral_ki, c.lateral_kd, c.dt, c.integral_window)
        self._longitudinal = _PID(c.longitudinal_kp, c.longitudinal_ki, c.longitudinal_kd, c.dt, c.integral_window)
        self._steer = 0.0  # last command, for the rate limit

    def reset(self) -> None:
        """Forget the error history and the last steer (call at the start of each episode)."""
        self._lateral.reset()
        self._longitudinal.reset()
        self._steer = 0.0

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

    def step(self, waypoints: np.ndarray, speed: float, target_speed: float) -> tuple[float, float, float]:
        """One control step.

        Args:
            waypoints: (K, 2) ego-frame waypoints (x forward, y left), m.
            speed: current speed, m/s.
            target_speed: desired speed, m/s; below ``stop_speed`` the controller brakes to a stop.

        Returns:
            (steer in [-max_steer, max_steer], positive = right; throttle in [0, max_throttle];
            brake in [0, max_brake]).

        Raises:
            ValueError: waypoints are not a finite (K, 2) array with K ≥ 1, or a speed is not finite.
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

        # lateral: heading error towards the aim point, rad, positive to the left
        x, y = self.aim_point(wp)
        heading_error = math.atan2(y, x) if math.hypot(x, y) > 1e-6 else 0.0
        steer = -self._lateral.step(heading_error)  # a left target needs a negative (CARLA) steer
        steer = float(np.clip(steer, self._steer - c.max_steer_rate, self._steer + c.max_steer_rate))
        steer = float(np.clip(steer, -c.max_steer, c.max_steer))
        self._steer = steer

        # longitudinal: speed error, m/s; positive output is throttle, negative is brake
        if target_speed < c.stop_speed:
            self._longitudinal.reset()  # don't carry wind-up from the stop into the next start
            return steer, 0.0, c.max_brake
        u = self._longitudinal.step(target_speed - speed)
        if u >= 0.0:
            return steer, min(u, c.max_throttle), 0.0
        return steer, 0.0, min(-u, c.max_brake)
