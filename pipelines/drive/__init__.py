"""Closed-loop driving in the synthetic town: agent, drivers (policy and baselines), rollout, ``datakit drive``.

The stage is ``pipelines.drive.run`` (:class:`DriveConfig`, :func:`drive`); its route logs are scored by the
torch-free :mod:`pipelines.scoring`. The CARLA leaderboard agent (``pipelines/drive/carla_agent.py``) runs the
same :class:`Agent`.
"""

from pipelines.drive.agent import Agent, AgentConfig, AgentInput, AgentOutput, FrameHistory
from pipelines.drive.baselines import BASELINES, AutopilotDriver, Decision, Driver, StraightDriver
from pipelines.drive.rollout import EndRules, PolicyDriver, RouteJob, drive_routes
from pipelines.drive.run import DriveConfig, DriveSummary, run as drive

__all__ = ["Agent", "AgentConfig", "AgentInput", "AgentOutput", "FrameHistory", "BASELINES", "AutopilotDriver",
           "Decision", "Driver", "StraightDriver", "EndRules", "PolicyDriver", "RouteJob", "drive_routes",
           "DriveConfig", "DriveSummary", "drive"]
