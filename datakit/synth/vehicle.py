"""The ego vehicle: control inputs and a kinematic bicycle model (centre-of-gravity form)."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Control", "VehicleParams", "VehicleState", "KinematicBicycle"]


@dataclass(frozen=True)
class Control:
    """Driver inputs, CARLA's VehicleControl ranges."""

    steer: float = 0.0      # [-1, 1], positive turns right (clockwise): CARLA's sign, as logged
    throttle: float = 0.0   # [0, 1]
    brake: float = 0.0      # [0, 1]

    def clipped(self) -> "Control":
        """The same control with every input clamped to its range (NaN becomes 0)."""
        def clamp(v: float, lo: float, hi: float) -> float:
            return lo if not math.isfinite(v) else min(max(v, lo), hi)
        return Control(clamp(self.steer, -1.0, 1.0), clamp(self.throttle, 0.0, 1.0), clamp(self.brake, 0.0, 1.0))


@dataclass(frozen=True)
class VehicleParams:
    """Dimensions and actuation limits of a small car."""

    length: float = 4.6            # m
    width: float = 1.9             # m
    height: float = 1.5            # m
    wheelbase: float = 2.8         # m
    cg_to_rear: float = 1.4        # m, centre of gravity (the reference point) to rear axle
    max_steer_deg: float = 35.0    # deg of front-wheel angle at |steer| = 1
    steer_time_const: float = 0.08 # s, first-order lag of the steering actuator
    max_accel: float = 3.5         # m/s² at full throttle from rest
    power_speed: float = 25.0      # m/s, full-throttle acceleration falls linearly to 0 here
    max_decel: float = 8.0         # m/s² at full brake
    drag: float = 0.0008           # 1/m, aerodynamic: a -= drag·v²
    rolling: float = 0.12          # m/s², rolling resistance while moving


@dataclass(frozen=True)
class VehicleState:
    """Planar state of a vehicle; ``x``, ``y`` is its centre (the logged reference point)."""

    x: float = 0.0              # m, world
    y: float = 0.0              # m, world
    yaw: float = 0.0            # rad, CCW from east
    speed: float = 0.0          # m/s, ≥ 0 (no reverse gear)
    wheel_angle: float = 0.0    # rad, current front-wheel angle
    vx: float = 0.0             # m/s, world velocity
    vy: float = 0.0             # m/s
    yaw_rate: float = 0.0       # rad/s, over the last step
    accel_body: tuple[float, float] = (0.0, 0.0)  # m/s² (forward, left) over the last step, no gravity


class KinematicBicycle:
    """Kinematic bicycle about the centre of gravity (Rajamani, Vehicle Dynamics and Control, §2.2).

    ``ẋ = v cos(ψ+β)``, ``ẏ = v sin(ψ+β)``, ``ψ̇ = v sin(β) / l_r``, ``β = atan(l_r tan δ / L)``;
    the speed follows throttle, brake, drag and rolling resistance. Integrated with ``substeps``
    semi-implicit Euler steps per call.
    """

    def __init__(self, params: VehicleParams | None = None, substeps: int = 2) -> None:
        self.p = params or VehicleParams()
        self.substeps = substeps

    def longitudinal_accel(self, control: Control, speed: float) -> float:
        """Net longitudinal acceleration (m/s²) the inputs produce at ``speed`` (before the v ≥ 0 clamp)."""
        p = self.p
        drive = control.throttle * p.max_accel * max(0.0, 1.0 - speed / p.power_speed)
        resist = p.drag * speed * speed + (p.rolling if speed > 0.05 else 0.0)
        return drive - control.brake * p.max_decel - resist

    def step(self, state: VehicleState, control: Control, dt: float) -> VehicleState:
        """Advance ``state`` by ``dt`` seconds under ``control`` (clamped to its ranges)."""
        p, c = self.p, control.clipped()
        h = dt / self.substeps
        x, y, yaw, v, delta = state.x, state.y, state.yaw, state.speed, state.wheel_angle
        target = -c.steer * math.radians(p.max_steer_deg)  # wheel angle is CCW-positive, steer CARLA's (right +)
        alpha = 1.0 - math.exp(-h / p.steer_time_const)
        yaw0 = yaw
        for _ in range(self.substeps):
            delta += (target - delta) * alpha
            v = max(0.0, v + self.longitudinal_accel(c, v) * h)
            beta = math.atan(p.cg_to_rear * math.tan(delta) / p.wheelbase)
            yaw += v * math.sin(beta) / p.cg_to_rear * h
            x += v * math.cos(yaw + beta) * h
            y += v * math.sin(yaw + beta) * h
        vx, vy = v * math.cos(yaw + beta), v * math.sin(yaw + beta)
        # body-frame acceleration = change of the world velocity over the step, rotated into the body
        ax_w, ay_w = (vx - state.vx) / dt, (vy - state.vy) / dt
        cy, sy = math.cos(yaw), math.sin(yaw)
        accel_body = (ax_w * cy + ay_w * sy, -ax_w * sy + ay_w * cy)
        yaw_wrapped = math.atan2(math.sin(yaw), math.cos(yaw))
        return VehicleState(x=x, y=y, yaw=yaw_wrapped, speed=v, wheel_angle=delta, vx=vx, vy=vy,
                            yaw_rate=(yaw - yaw0) / dt, accel_body=accel_body)

    @staticmethod
    def at_rest(x: float, y: float, yaw: float, speed: float = 0.0) -> VehicleState:
        """A state at ``(x, y)`` heading ``yaw`` moving straight at ``speed`` m/s."""
        return VehicleState(x=x, y=y, yaw=yaw, speed=speed, vx=speed * math.cos(yaw), vy=speed * math.sin(yaw))
