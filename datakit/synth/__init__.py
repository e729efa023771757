"""The synthetic town: a small driving simulator that writes rollouts in the native layout.

``World.step(control)`` advances a kinematic ego through a procedural town with traffic lights and
lead vehicles; ``Autopilot`` is one controller for it; ``Renderer`` draws the four cameras and the
front segmentation; ``synthesize(SynthConfig)`` drives episodes and writes them (docs/synth.md).
"""

from datakit.synth.autopilot import Autopilot, AutopilotConfig, SteerNoise
from datakit.synth.render import WEATHERS, CameraSpec, Renderer, Weather, default_cameras
from datakit.synth.route import Crossing, Route, random_route, route_through
from datakit.synth.town import TAG, Town, build_town, town_name
from datakit.synth.vehicle import Control, KinematicBicycle, VehicleParams, VehicleState
from datakit.synth.world import NPC, Events, Infractions, Observation, TrafficLights, World, WorldConfig, default_npcs
from datakit.synth.writer import (BEHAVIORS, EpisodeSummary, SynthConfig, SynthSummary, episode_id, make_episode,
                                  synthesize)

__all__ = [
    "Autopilot", "AutopilotConfig", "SteerNoise",
    "CameraSpec", "Renderer", "Weather", "WEATHERS", "default_cameras",
    "Crossing", "Route", "random_route", "route_through",
    "TAG", "Town", "build_town", "town_name",
    "Control", "KinematicBicycle", "VehicleParams", "VehicleState",
    "NPC", "Events", "Infractions", "Observation", "TrafficLights", "World", "WorldConfig", "default_npcs",
    "BEHAVIORS", "EpisodeSummary", "SynthConfig", "SynthSummary", "episode_id", "make_episode", "synthesize",
]
