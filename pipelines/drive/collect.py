"""On-policy data (DAgger): a trained policy drives the synthetic town's training episodes, the autopilot labels them.

``datakit synth --driver RUN`` (:class:`datakit.synth.SynthConfig` ``driver``) writes episodes in the native
layout like any other; only who drives differs. The policy drives through the same :class:`~pipelines.drive.Agent`
chain as ``datakit drive`` (the logged front camera, JPEG at the logged quality, the run's preprocessing, the
online EKF, the PID holding its waypoints), at the evaluation protocol's fixed speed unless told otherwise, so the
states it visits are the ones the closed loop will visit. The autopilot computes its own control at every frame —
that is what the episode logs, and its route's lane centre is what ingest derives the waypoint targets from —
and takes over for ``takeover_s`` whenever the car is ``takeover_m`` off its lane centre; those frames are marked
``driver: expert`` (the policy's: ``driver: policy``). This is DAgger with the privileged expert as the oracle,
as LBC's second phase and CILRS's on-policy data use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datakit.errors import ConfigError
from datakit.synth import Control, SynthConfig, World
from datakit.synth.world import GEO_REFERENCE
from models.pid import HOLD_MODES
from pipelines.drive.agent import Agent, AgentConfig, AgentInput
from pipelines.policy import FRONT, Policy, load_policy

__all__ = ["PolicyDriverFactory", "PolicyEpisodeDriver"]


class PolicyEpisodeDriver:
    """One policy driving one episode at a time (``datakit.synth.EpisodeDriver``)."""

    def __init__(self, policy: Policy, cfg: AgentConfig) -> None:
        self.policy, self.agent = policy, Agent(policy, cfg, slots=1)

    def reset(self, world: World) -> None:
        self.agent.reset(0, GEO_REFERENCE)

    def act(self, world: World, images: dict[str, np.ndarray]) -> Control:
        obs = world.observation
        out = self.agent.step({0: AgentInput(images[FRONT], obs.to_measurement(), obs.command)})[0]
        return Control(out.steer, out.throttle, out.brake)

    def describe(self) -> dict[str, Any]:
        return {"run": self.policy.describe()["run"], "checkpoint": self.policy.checkpoint,
                "step": self.policy.step, "combo": self.policy.combo, "target_speed": self.agent.cfg.target_speed,
                "hold": self.agent.cfg.hold}


@dataclass(frozen=True)
class PolicyDriverFactory:
    """Builds the driver in each synth worker (picklable: the policy is loaded where it drives)."""

    run: str                         # the train-apn run
    which: str = "best"              # its checkpoint
    speed: float | None = 10.0 / 3.6  # m/s fixed, None → the speed head
    hold: str = "all"                # the PID's aim

    @classmethod
    def for_config(cls, cfg: SynthConfig, which: str = "best") -> "PolicyDriverFactory":
        """The factory of ``cfg.driver``, checked against the episodes it will drive.

        Raises:
            CheckpointError: the run holds no policy; ConfigError: its camera or frame period is not the one
            these episodes are rendered with (the policy would see other images than it was trained on).
        """
        if cfg.driver_hold not in HOLD_MODES:
            raise ConfigError(f"--hold: expected one of {', '.join(HOLD_MODES)}, got {cfg.driver_hold!r}")
        policy = load_policy(cfg.driver, which)
        if (policy.camera.width, policy.camera.height) != (cfg.size, cfg.size):
            raise ConfigError(f"--driver {cfg.driver}: the policy was trained on {policy.camera.width}×"
                              f"{policy.camera.height} px cameras; synthesise at --size {policy.camera.width}")
        if abs(policy.dt - cfg.dt) > 1e-9:
            raise ConfigError(f"--driver {cfg.driver}: the policy was trained on frames {policy.dt:g} s apart; "
                              f"synthesise at --fps {1 / policy.dt:g}")
        return cls(run=str(cfg.driver), which=which, speed=cfg.driver_speed or None, hold=cfg.driver_hold)

    def __call__(self, cfg: SynthConfig) -> PolicyEpisodeDriver:
        import cv2
        import torch

        torch.set_num_threads(1)           # one core per episode, as the renderer; parallelism is --workers
        cv2.setNumThreads(1)
        policy = load_policy(self.run, self.which)
        return PolicyEpisodeDriver(policy, AgentConfig(dt=cfg.dt, target_speed=self.speed,
                                                       jpeg_quality=cfg.jpeg_quality, hold=self.hold))
