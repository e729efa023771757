"""The closed-loop agent: a trained policy + a frame history + the online EKF + the PID, over K routes at once.

One class serves the synthetic town's drive (K routes stepping together, one batched ensemble forward per
step) and the CARLA leaderboard agent (K = 1). Per route (a *slot*) and step, an :class:`AgentInput` — the
front camera (BGR uint8, at the logged camera size), the measurement record the EKF needs and the route
planner's command — becomes an :class:`AgentOutput`: waypoints, target speed and the control.

Everything done to an observation is what training did to a logged frame (``docs/evaluation.md`` § drive):

- **image**: JPEG-encoded at ``jpeg_quality`` (training frames were JPEG bytes as logged; synth's default 90),
  then decoded by the run's :class:`~datakit.load.Preprocess` (gray, resize, reduced DCT decode) — the
  loader's own code path, so no other resampling shifts the input distribution;
- **window**: ``history`` frames ``frame_skip`` steps apart, the current one last; before the route has that
  many, the first frame repeats (the loader's ``pad_history`` rule); ego states likewise;
- **ego state**: :class:`~datakit.ingest.kalman.EgoFilter` (the ingest EKF, one frame at a time) fed every
  step's record, normalised by :func:`~datakit.ingest.targets.normalise_ego_state` relative to the route's
  first filtered state (training: the episode's);
- **branch**: :func:`~datakit.ingest.targets.branch_of` of the command;
- **control**: ``models.PIDController(PIDConfig(dt=control period, hold))``, holding the predicted waypoints in
  the world by the EKF's pose until the car passes them (``hold="all"``, the authors'); the target speed is the
  APN's speed head clamped to [0, ``max_speed``], or a fixed ``target_speed``.

In float32 each forward runs on exactly K rows (slots without a route are zeros), so a route's numbers do not
depend on which routes share its batch (same shapes → the same sums, row for row; measured). They do depend
on K in the last bits (another batch size takes other kernels), which a closed loop can amplify. With
``precision="fp64"`` the network runs in float64 on the live rows and its outputs are rounded to float32,
which makes them independent of K as well (about 2× the forward time, and little gain from batching).
In float32 the forward replays a TorchScript trace of the network made at the first step
(:class:`~pipelines.drive.traced.TracedForward`: the same kernels, checked equal to the eager forward, without
Python's per-module cost).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from datakit.errors import ConfigError
from datakit.ingest.kalman import EgoFilter
from datakit.ingest.targets import branch_of, normalise_ego_state
from datakit.options import Choice, Int, Real, check_options
from datakit.schema import F
from models import PIDConfig, PIDController
from models.pid import HOLD_MODES
from pipelines.drive.traced import TracedForward
from pipelines.policy import Policy

__all__ = ["AgentConfig", "AgentInput", "AgentOutput", "Agent", "FrameHistory", "encode_jpeg", "PRECISIONS",
           "MAX_SPEED_MPS"]

PRECISIONS = ("fp32", "fp64")
MAX_SPEED_MPS = 10.0      # m/s: the speed head is clamped to [0, this] (the synth autopilot cruises ≤ 9.5 m/s)
_EGO_DIM = 6              # normalise_ego_state's [px, py, vx, vy, cos yaw, sin yaw]


@dataclass(frozen=True)
class AgentConfig:
    """How the agent drives a policy."""

    dt: float                          # s, control period (the simulator's step; the PID's dt)
    target_speed: float | None = None  # m/s, fixed target speed (the authors' code: 10 km/h ≈ 2.78); None → APN
                                       # speed head
    max_speed: float = MAX_SPEED_MPS   # m/s, upper clamp of the speed head
    jpeg_quality: int = 90             # 1..100, JPEG quality the front camera is encoded at (as logged)
    precision: str = "fp32"            # fp32 | fp64 (results independent of the batch size K, ~2× slower)
    steps_per_frame: int = 1           # control steps per logged frame of the training data: the window's
    #                                    frames are frame_skip × this steps apart (the training spacing in s)
    hold: str = "all"                  # all | far | none: what the PID aims at (models.PIDConfig.hold): the
    #                                    predicted waypoints held in the world until passed (the authors'), or
    #                                    the current prediction every step

    def __post_init__(self) -> None:
        check_options(self, dt=Real(0, 10, low_open=True, option="AgentConfig.dt"),
                      target_speed=Real(0, 100, none=True), max_speed=Real(0, 100, low_open=True),
                      jpeg_quality=Int(1, 100), precision=Choice(PRECISIONS),
                      steps_per_frame=Int(1, 1000, option="AgentConfig.steps_per_frame"), hold=Choice(HOLD_MODES))


@dataclass(frozen=True)
class AgentInput:
    """One route's observation at one step."""

    image: np.ndarray                  # (H, W, 3) BGR uint8 front camera, the logged camera's size
    measurement: Mapping[str, Any]     # native record: timestamp, location, rotation, speed, imu, gnss (EKF)
    command: int                       # RoadOption of the route planner


@dataclass(frozen=True)
class AgentOutput:
    """What the agent decided for one route at one step."""

    waypoints: np.ndarray              # (K, 2) m, ego frame (x forward, y left)
    target_speed: float                # m/s, what the PID tracked
    predicted_speed: float | None      # m/s, the APN's speed head before clamping (None without one)
    steer: float                       # [-1, 1], positive right (CARLA's sign)
    throttle: float                    # [0, 1]
    brake: float                       # [0, 1]
    branch: int                        # APN branch chosen by the command (datakit.schema.BRANCHES)


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of a BGR (or gray) uint8 image, as ``datakit synth`` writes its rgb cameras."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"OpenCV could not JPEG-encode a {image.shape} image")
    return buf.tobytes()


class FrameHistory:
    """The last ``(history − 1)·skip + 1`` preprocessed frames and ego states of one route, and its window.

    ``window()`` returns the ``history`` entries ``skip`` steps apart ending with the newest; entries before the
    route's first step are the first step's (the loader's ``pad_history`` rule).
    """

    def __init__(self, history: int, skip: int, frame_shape: tuple[int, ...]) -> None:
        self.history, self.skip = history, skip
        self.span = (history - 1) * skip + 1
        self._frames = np.zeros((self.span, *frame_shape), np.uint8)     # ring of (C, H, W)
        self._ego = np.zeros((self.span, _EGO_DIM), np.float32)
        self.steps = 0                                                   # entries pushed since reset

    def reset(self) -> None:
        self.steps = 0

    def push(self, frame: np.ndarray, ego: np.ndarray) -> None:
        """Add the newest step's frame (C, H, W) uint8 and ego state (6,)."""
        i = self.steps % self.span
        self._frames[i] = frame
        self._ego[i] = ego
        self.steps += 1

    def indices(self) -> np.ndarray:
        """(history,) ring positions of the window, oldest first."""
        t = self.steps - 1
        steps = np.maximum(t - self.skip * np.arange(self.history - 1, -1, -1), 0)   # pad: step 0 repeats
        return steps % self.span

    def window(self, frames_out: np.ndarray, ego_out: np.ndarray) -> None:
        """Write the window into ``frames_out`` (T, C, H, W) and ``ego_out`` (T, 6)."""
        if self.steps == 0:
            raise RuntimeError("FrameHistory.window before any push")
        idx = self.indices()
        np.take(self._frames, idx, axis=0, out=frames_out)
        np.take(self._ego, idx, axis=0, out=ego_out)


class _Slot:
    """Per-route state: history, EKF, the route's first filtered state, PID."""

    def __init__(self, policy: Policy, pid: PIDConfig, steps_per_frame: int) -> None:
        self.history = FrameHistory(policy.history, policy.frame_skip * steps_per_frame, (1, policy.size, policy.size))
        self.pid = PIDController(pid)
        self.ekf: EgoFilter | None = None
        self.first: np.ndarray | None = None
        self.pose: tuple[float, float, float] | None = None     # the EKF's (x m, y m, yaw rad): the PID holds by it


class Agent:
    """The policy driving K routes; one batched forward per :meth:`step`.

    Args:
        policy: the trained policy (:func:`~pipelines.policy.load.load_policy`).
        cfg: control period, speed protocol, JPEG quality, precision.
        slots: K, routes driven together.

    Raises:
        ConfigError: the policy has no speed head and no fixed target speed is given.
    """

    def __init__(self, policy: Policy, cfg: AgentConfig, slots: int = 1) -> None:
        if cfg.target_speed is None and not policy.speed_head:
            raise ConfigError(f"{policy.run}: the policy's APN has no speed head (apn.speed_head false), so it "
                              f"predicts no speed: give a fixed --target-speed in m/s (the paper drove 10 km/h "
                              f"≈ 2.78 m/s)")
        if slots < 1:
            raise ConfigError(f"the agent needs at least one slot, got {slots}")
        self.policy, self.cfg, self.k = policy, cfg, slots
        self.dtype = torch.float64 if cfg.precision == "fp64" else torch.float32
        self.network = policy.network.to(self.dtype).eval()
        # fp32 runs K rows every step, the shapes a trace needs (fp64 runs the live rows: eager)
        self._call = TracedForward(self.network) if self.dtype == torch.float32 else self.network
        self._pid = PIDConfig(dt=cfg.dt, hold=cfg.hold)
        self._slots = [_Slot(policy, self._pid, cfg.steps_per_frame) for _ in range(slots)]
        t, s = policy.history, policy.size
        self._frames = np.zeros((slots, t, 1, s, s), np.uint8)       # (K, T, 1, H, W) the batch, reused
        self._ego = np.zeros((slots, t, _EGO_DIM), np.float32)       # (K, T, S)
        self._command = np.zeros(slots, np.int64)                    # (K,)
        self._speed = np.zeros(slots, np.float32)                    # (K,) m/s measured (a speed head's input)
        self._waypoint_shape = (policy.network.cfg.apn.num_waypoints, 2)
        self._preprocess = policy.preprocess

    def reset(self, slot: int, geo_reference: Mapping[str, Any] | None = None) -> None:
        """Start a new route in ``slot``: empty history, a fresh EKF (GNSS origin ``geo_reference``), PID reset."""
        s = self._slots[slot]
        s.history.reset()
        s.pid.reset()
        s.ekf = EgoFilter(self.policy.targets.ekf, dict(geo_reference) if geo_reference else None)
        s.first = None
        s.pose = None

    def frame(self, image: np.ndarray) -> np.ndarray:
        """The network's frame (1, H, W) uint8 of a BGR camera image: JPEG at the logged quality, then the
        run's preprocessing (what the loader did to the logged bytes)."""
        data = encode_jpeg(image, self.cfg.jpeg_quality)
        return np.ascontiguousarray(self._preprocess.image(data).transpose(2, 0, 1))   # (H, W, 1) -> (1, H, W)

    def ego_state(self, slot: int, measurement: Mapping[str, Any]) -> np.ndarray:
        """Fold one record into the slot's EKF; the normalised ego state (6,) relative to its first state."""
        s = self._slots[slot]
        if s.ekf is None:
            raise RuntimeError(f"Agent.step before reset of slot {slot}")
        state = s.ekf.update(dict(measurement))                                   # (4,) x, y, yaw, v
        s.pose = (float(state[0]), float(state[1]), float(state[2]))
        if s.first is None:
            s.first = state.copy()
        return normalise_ego_state(np.stack([s.first, state]), self.policy.targets)[1]   # (6,)

    def step(self, inputs: Mapping[int, AgentInput],
             errors: dict[int, Exception] | None = None) -> dict[int, AgentOutput]:
        """One control step of the routes in ``inputs`` (slot → observation); one batched forward.

        Args:
            inputs: slot → this step's observation.
            errors: when given, a route whose own inputs or control fail (a malformed record, a non-finite
                prediction) is left out of the result and its exception stored here by slot, so the other
                routes go on; without it the exception propagates.

        Returns:
            slot → :class:`AgentOutput` for the slots given (less those in ``errors``).
        """
        live: list[int] = []
        for slot, obs in inputs.items():
            try:
                self.observe(slot, obs)
                live.append(slot)
            except Exception as e:
                if errors is None:
                    raise
                errors[slot] = e
        waypoints, speed = self.forward(live)
        out = {}
        for slot in live:
            try:
                out[slot] = self.control(slot, waypoints[slot], None if speed is None else float(speed[slot]),
                                         float(inputs[slot].measurement[F.SPEED]))
            except Exception as e:
                if errors is None:
                    raise
                errors[slot] = e
        return out

    def observe(self, slot: int, obs: AgentInput) -> None:
        """Fold one route's observation into its history and write its row of the batch."""
        self.push(slot, self.frame(obs.image), self.ego_state(slot, obs.measurement), obs.command)
        self._speed[slot] = float(obs.measurement[F.SPEED])

    def push(self, slot: int, frame: np.ndarray, ego: np.ndarray, command: int) -> None:
        """Append a preprocessed frame (1, H, W) and ego state (6,) to the slot's history; fill its batch row."""
        s = self._slots[slot]
        s.history.push(frame, ego)
        s.history.window(self._frames[slot], self._ego[slot])
        self._command[slot] = branch_of(command)

    def forward(self, live: Sequence[int]) -> tuple[np.ndarray, np.ndarray | None]:
        """The ensemble on the batch: waypoints (K, Kw, 2) and speed (K,) or None, float64 arrays of float32
        values; rows of slots not in ``live`` are meaningless.

        fp32 runs all K rows (idle ones zeroed), so the shapes — and with them the sums — never depend on
        which routes are live; fp64 runs the live rows only (its rounding to float32 hides the batch size).
        """
        live_set = set(live)
        if self.dtype == torch.float64:
            rows = np.array(sorted(live_set), np.int64)
        else:
            idle = [i for i in range(self.k) if i not in live_set]
            self._frames[idle], self._ego[idle], self._command[idle] = 0, 0.0, 0    # fixed shape: K rows always
            self._speed[idle] = 0.0
            rows = np.arange(self.k)
        waypoints = np.zeros((self.k, *self._waypoint_shape), np.float64)
        speed = np.zeros(self.k, np.float64) if self.policy.speed_head else None
        if len(rows):
            wp, sp = self._forward(rows)
            waypoints[rows] = wp
            if speed is not None and sp is not None:
                speed[rows] = sp
        return waypoints, speed

    def control(self, slot: int, wp: np.ndarray, predicted: float | None, speed: float) -> AgentOutput:
        """Target speed (fixed, or the speed head clamped) and the PID for one route at ``speed`` m/s."""
        if self.cfg.target_speed is not None:
            target = self.cfg.target_speed
        else:
            target = min(max(predicted if predicted is not None and math.isfinite(predicted) else 0.0, 0.0),
                         self.cfg.max_speed)
        steer, throttle, brake = self._slots[slot].pid.step(wp, speed, target, self._slots[slot].pose)
        return AgentOutput(waypoints=wp, target_speed=float(target), predicted_speed=predicted, steer=steer,
                           throttle=throttle, brake=brake, branch=int(self._command[slot]))

    def _forward(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The ensemble on the given rows of the batch buffers."""
        frames = self._frames if len(rows) == self.k else self._frames[rows]
        ego = self._ego if len(rows) == self.k else self._ego[rows]
        command = self._command if len(rows) == self.k else self._command[rows]
        speed_in = self._speed if len(rows) == self.k else self._speed[rows]
        dev = self.policy.device                                                  # the network's (--device)
        with torch.inference_mode():
            images = torch.from_numpy(frames).to(dev).to(self.dtype).div_(255.0)  # (B, T, 1, H, W) in [0, 1]
            ego_t = torch.from_numpy(ego).to(dev).to(self.dtype) if self.policy.uses_ego else None
            out = self._call(images, ego_t, torch.from_numpy(command).to(dev),
                             torch.from_numpy(speed_in).to(dev).to(self.dtype))
            waypoints = out["waypoints"].to(torch.float32).cpu().to(torch.float64).numpy()     # (B, Kw, 2)
            speed = out.get("speed")
            speed = None if speed is None else speed.to(torch.float32).cpu().to(torch.float64).numpy()
        return waypoints, speed
