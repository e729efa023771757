"""The drivers of a closed-loop drive: the interface every one follows, and the two baselines of every table.

A :class:`Driver` steps the worlds of K routes together: ``act`` gets the worlds (and, when the driver has a
camera, the front image of each) and returns one :class:`Decision` per route. Baselines give every number a
scale (``docs/evaluation.md``):

- ``autopilot``: the scripted expert that produced the training data (``datakit.synth.Autopilot``, default
  ``normal`` behaviour), privileged (it reads the route, the lights and the traffic from the world);
- ``straight``: constant waypoints straight ahead (5 m, 10 m) through the same PID as the policy, at the
  paper's fixed 10 km/h — a policy that ignores its camera.

The trained policy's driver (:class:`pipelines.drive.rollout.PolicyDriver`) follows the same interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from datakit.synth import Autopilot, AutopilotConfig, CameraSpec, Control, World
from models import PIDConfig, PIDController

__all__ = ["Decision", "Driver", "AutopilotDriver", "StraightDriver", "STRAIGHT_WAYPOINTS", "STRAIGHT_SPEED_MPS",
           "BASELINES", "make_baseline"]

STRAIGHT_WAYPOINTS = np.array([[5.0, 0.0], [10.0, 0.0]])   # m, ego frame: the paper's w_near, w_far straight ahead
STRAIGHT_SPEED_MPS = 10.0 / 3.6                             # m/s: the authors' fixed 10 km/h


@dataclass(frozen=True)
class Decision:
    """A driver's control for one route at one step, with what the recorder overlays."""

    control: Control
    waypoints: np.ndarray | None = None    # (K, 2) m, ego frame, when the driver predicts waypoints
    target_speed: float | None = None      # m/s, when it tracks one


class Driver:
    """Steps K routes. Subclasses set ``name`` (the policy name of the route logs) and, to see, ``camera``."""

    name: str = ""
    camera: CameraSpec | None = None       # the front camera it reads; None: it renders nothing
    camera_doc: Mapping[str, Any] | None = None   # that camera as an episode.json entry (the video overlay)

    def reset(self, slot: int, world: World) -> None:
        """A new route starts in ``slot`` (its world is at frame 0)."""

    def act(self, worlds: Mapping[int, World], images: Mapping[int, np.ndarray]) -> dict[int, Decision | Exception]:
        """The decisions for the routes in ``worlds`` (slot → world at its current frame).

        Args:
            worlds: slot → the route's world.
            images: slot → the front image (BGR uint8) when ``camera`` is set, else empty.

        Returns:
            slot → :class:`Decision`, or the exception that route raised (it ends with ``agent_error``).
        """
        raise NotImplementedError

    def settings(self) -> dict[str, Any]:
        """What the driver's results depend on, as JSON (recorded in ``drive.json``)."""
        return {}


class AutopilotDriver(Driver):
    """The scripted expert (privileged: the world is its sensor)."""

    name = "autopilot"

    def __init__(self, cfg: AutopilotConfig | None = None) -> None:
        self.cfg = cfg or AutopilotConfig()
        self._pilots: dict[int, Autopilot] = {}

    def reset(self, slot: int, world: World) -> None:
        self._pilots[slot] = Autopilot(self.cfg)

    def act(self, worlds: Mapping[int, World], images: Mapping[int, np.ndarray]) -> dict[int, Decision | Exception]:
        return {slot: Decision(self._pilots[slot](w)) for slot, w in worlds.items()}

    def settings(self) -> dict[str, Any]:
        return {"autopilot": dict(vars(self.cfg))}


class StraightDriver(Driver):
    """Constant straight waypoints at a fixed speed through the policy's PID."""

    name = "straight"

    def __init__(self, dt: float, speed: float = STRAIGHT_SPEED_MPS, hold: str = "all") -> None:
        self.dt, self.speed, self.hold = dt, speed, hold
        self._pids: dict[int, PIDController] = {}

    def reset(self, slot: int, world: World) -> None:
        self._pids[slot] = PIDController(PIDConfig(dt=self.dt, hold=self.hold))

    def act(self, worlds: Mapping[int, World], images: Mapping[int, np.ndarray]) -> dict[int, Decision | Exception]:
        out: dict[int, Decision | Exception] = {}
        for slot, w in worlds.items():
            e = w.ego                              # its pose: the world's (it reads no sensor at all)
            steer, throttle, brake = self._pids[slot].step(STRAIGHT_WAYPOINTS, e.speed, self.speed, (e.x, e.y, e.yaw))
            out[slot] = Decision(Control(steer, throttle, brake), STRAIGHT_WAYPOINTS, self.speed)
        return out

    def settings(self) -> dict[str, Any]:
        return {"waypoints": STRAIGHT_WAYPOINTS.tolist(), "target_speed": self.speed, "dt": self.dt, "hold": self.hold}


BASELINES: tuple[str, ...] = (AutopilotDriver.name, StraightDriver.name)


def make_baseline(name: str, dt: float, hold: str = "all") -> Driver:
    """The baseline driver called ``name`` (``BASELINES``) for a control period ``dt`` s (``hold``: the PID's aim,
    the policy's)."""
    if name == AutopilotDriver.name:
        return AutopilotDriver()
    if name == StraightDriver.name:
        return StraightDriver(dt, hold=hold)
    raise ValueError(f"no baseline {name!r}; baselines: {', '.join(BASELINES)}")
