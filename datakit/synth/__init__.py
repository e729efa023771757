"""The synthetic town: a small driving simulator that writes rollouts in the native layout.

``World.step(control)`` advances a kinematic ego through a procedural town with traffic lights,
traffic and pedestrians; ``Autopilot`` is one controller for it; ``Renderer`` draws the cameras and
the front segmentation; ``synthesize(SynthConfig)`` drives episodes and writes them;
``eval_scenarios(EvalScenarioConfig)`` is the held-out closed-loop evaluation set (docs/synth.md).
"""

from datakit.synth.autopilot import Autopilot, AutopilotConfig, SteerNoise
from datakit.synth.events import ACTOR_TYPES, EVENT_KINDS, CollisionFilter, Events, Infractions, WorldEvent
from datakit.synth.lanes import LaneGraph, Piece, lane_graph
from datakit.synth.lights import LightTiming, TrafficLights
from datakit.synth.render import (
    EVAL_WEATHER,
    EVAL_WEATHERS,
    TRAIN_WEATHERS,
    WEATHERS,
    CameraSpec,
    Renderer,
    Weather,
    default_cameras,
    front_camera,
    render_many,
    weather_named,
)
from datakit.synth.route import Crossing, Route, random_route, route_through, trail
from datakit.synth.scenario import EvalScenarioConfig, Scenario, eval_scenarios, is_terminal
from datakit.synth.town import EVAL_TOWN_NAME, TAG, Town, build_eval_town, build_town, town_name
from datakit.synth.traffic import NPC, TrafficConfig, Vehicle
from datakit.synth.vehicle import Control, KinematicBicycle, VehicleParams, VehicleState
from datakit.synth.walkers import Pedestrians, WalkerConfig
from datakit.synth.world import Observation, World, WorldConfig
from datakit.synth.writer import (
    BEHAVIORS,
    EpisodeSummary,
    SynthConfig,
    SynthSummary,
    episode_id,
    make_episode,
    synthesize,
)

__all__ = [
    "Autopilot", "AutopilotConfig", "SteerNoise",
    "ACTOR_TYPES", "EVENT_KINDS", "CollisionFilter", "Events", "Infractions", "WorldEvent",
    "LaneGraph", "Piece", "lane_graph",
    "LightTiming", "TrafficLights",
    "CameraSpec", "Renderer", "Weather", "WEATHERS", "TRAIN_WEATHERS", "EVAL_WEATHER", "EVAL_WEATHERS",
    "default_cameras", "front_camera", "render_many", "weather_named",
    "Crossing", "Route", "random_route", "route_through", "trail",
    "EvalScenarioConfig", "Scenario", "eval_scenarios", "is_terminal",
    "EVAL_TOWN_NAME", "TAG", "Town", "build_eval_town", "build_town", "town_name",
    "NPC", "TrafficConfig", "Vehicle",
    "Control", "KinematicBicycle", "VehicleParams", "VehicleState",
    "Pedestrians", "WalkerConfig",
    "Observation", "World", "WorldConfig",
    "BEHAVIORS", "EpisodeSummary", "SynthConfig", "SynthSummary", "episode_id", "make_episode", "synthesize",
]
