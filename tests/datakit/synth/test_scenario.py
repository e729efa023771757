"""The closed-loop evaluation set: held out from training, deterministic, validated, driveable cleanly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datakit.errors import ConfigError
from datakit.schema import CAMERAS, SEG_MEMBER
from datakit.synth import (
    EVAL_TOWN_NAME,
    EVAL_WEATHER,
    TRAIN_WEATHERS,
    Autopilot,
    EvalScenarioConfig,
    Scenario,
    SynthConfig,
    WorldEvent,
    build_eval_town,
    build_town,
    eval_scenarios,
    is_terminal,
    make_episode,
    town_name,
)
from datakit.synth.scenario import drive

SMALL = dict(routes=3, route_length_m=250.0, vehicles=12, pedestrians=12)   # reduced size: test time


@pytest.fixture(scope="module")
def small_set() -> list[Scenario]:
    return eval_scenarios(EvalScenarioConfig(seed=3, **SMALL))


def test_held_out_town_and_weather_are_never_training_ones(tmp_path) -> None:
    held_out = build_eval_town()
    assert held_out.name == EVAL_TOWN_NAME and EVAL_WEATHER not in TRAIN_WEATHERS
    assert EVAL_TOWN_NAME not in {town_name(i) for i in range(1000)}
    for i in range(2):
        train = build_town(i)
        assert train.name != EVAL_TOWN_NAME
        assert train.nodes.shape != held_out.nodes.shape or not np.allclose(train.nodes, held_out.nodes)
    cfg = SynthConfig(out=tmp_path, episodes=12, frames=2, size=16, towns=2)
    for i in range(cfg.episodes):             # the writer's own choices, episode by episode
        _, _, renderer, meta = make_episode(cfg, i)
        assert meta["town"] != EVAL_TOWN_NAME and meta["weather"] != EVAL_WEATHER.name
        assert renderer.weather in TRAIN_WEATHERS


def test_scenarios_are_deterministic_and_serialisable(small_set) -> None:
    again = eval_scenarios(EvalScenarioConfig(seed=3, **SMALL))
    assert again == small_set
    assert [Scenario.from_dict(json.loads(json.dumps(s.to_dict()))) for s in small_set] == small_set
    other = eval_scenarios(EvalScenarioConfig(seed=4, **SMALL))
    assert [s.route for s in other] != [s.route for s in small_set]
    s = small_set[0]
    assert (s.town, s.weather, s.vehicles, s.pedestrians) == (EVAL_TOWN_NAME, EVAL_WEATHER.name, 12, 12)
    assert all(230.0 < x.route_length_m < 330.0 for x in small_set)


def test_a_scenario_rebuilds_the_same_world_step_for_step(small_set) -> None:
    def trace(sc: Scenario) -> list:
        world, pilot = sc.world(), Autopilot()
        out = []
        for _ in range(250):
            world.step(pilot(world))
            out.append((world.ego.x, world.ego.y, tuple((v.id, v.x, v.y) for v in world.npcs),
                        world.walkers.positions().tobytes()))
        return out + [e.to_dict() for e in world.event_log]

    assert trace(small_set[1]) == trace(small_set[1])


def test_impossible_configs_name_the_option_and_the_limit() -> None:
    with pytest.raises(ConfigError, match=r"EvalScenarioConfig.route_length_m=50000 is longer than SynthTownEval "
                                          r"offers: the longest route without driving a lane twice found was \d+ m"):
        eval_scenarios(EvalScenarioConfig(routes=1, route_length_m=50000))
    with pytest.raises(ConfigError, match=r"EvalScenarioConfig.vehicles=500 cannot be placed: route 0 \(\d+ m\) has "
                                          r"room for at most \d+ vehicles"):
        eval_scenarios(EvalScenarioConfig(routes=1, route_length_m=150, vehicles=500))
    with pytest.raises(ConfigError, match=r"EvalScenarioConfig.pedestrians=5000 cannot be placed: the sidewalks at "
                                          r"route 0 hold at most \d+ pedestrians"):
        eval_scenarios(EvalScenarioConfig(routes=1, route_length_m=150, vehicles=0, pedestrians=5000))
    with pytest.raises(ConfigError, match="EvalScenarioConfig.route_length_m must be ≥ 100 m, got 20"):
        EvalScenarioConfig(route_length_m=20)
    with pytest.raises(ConfigError, match="EvalScenarioConfig.weather: no weather 'Sunny'"):
        EvalScenarioConfig(weather="Sunny")


def test_the_front_camera_alone_at_64_px(small_set) -> None:
    sc = small_set[0]
    world, renderer = sc.world(), sc.renderer()
    out = renderer.render(world)
    assert set(out) == {CAMERAS[0]} and sc.camera == CAMERAS[0] and SEG_MEMBER not in out
    assert out[CAMERAS[0]].shape == (64, 64, 3) and out[CAMERAS[0]].dtype == np.uint8


def test_terminal_events_follow_the_paper() -> None:
    def ev(kind: str, actor_type: str | None = None) -> WorldEvent:
        return WorldEvent(0.0, 0, 0.0, 0.0, kind, None, actor_type)

    assert is_terminal(ev("off_road")) and is_terminal(ev("collision", "vehicle"))
    assert is_terminal(ev("collision", "static"))
    assert not is_terminal(ev("collision", "pedestrian")) and not is_terminal(ev("red_light"))
    assert not is_terminal(ev("lane_invasion"))


def test_the_autopilot_drives_the_eval_routes_cleanly(small_set) -> None:
    """Expert data must be clean: every route completed, no collision, no red light, no infraction at all."""
    for sc in small_set:
        world = drive(sc.world(), Autopilot(), sc.max_frames, stop_on_terminal=False)
        assert world.completion == 1.0, (sc.index, world.completion, world.frame)
        assert [e.to_dict() for e in world.event_log] == [], sc.index
        assert world.frame < sc.max_frames
