"""The agent: what it does to an observation equals what training did to a logged frame; the history rule;
the speed protocol; batch independence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from datakit.errors import ConfigError
from datakit.ingest import IngestConfig, ingest
from datakit.schema import CAMERAS, T, sample_key
from datakit.store.show import load_sample
from datakit.synth import SynthConfig, make_episode, synthesize
from datakit.synth.world import GEO_REFERENCE
from pipelines.drive.agent import Agent, AgentConfig, AgentInput, FrameHistory, encode_jpeg
from pipelines.drive.rollout import front_camera_spec
from pipelines.policy import load_policy
from tests.pipelines.policy.policies import make_policy_run

FRAMES = 12


@pytest.fixture(scope="module")
def logged(tmp_path_factory: pytest.TempPathFactory) -> tuple[SynthConfig, Path, Path]:
    """One synthetic episode, ingested, and an untrained MPN + BRN policy run on it (window 3, skip 2)."""
    root = tmp_path_factory.mktemp("logged")
    cfg = SynthConfig(out=root / "raw", episodes=1, frames=FRAMES, size=64, seed=5, workers=1, vehicles=2,
                      pedestrians=4)
    synthesize(cfg)
    ingest(IngestConfig(raw=root / "raw", out=root / "dataset", val_fraction=0.0, split_seed=0, fsync=False))
    run = make_policy_run(root / "dataset", root / "runs" / "p", combo="mpn+brn", history=3, frame_skip=2)
    return cfg, root / "dataset", run


def test_frame_history_pads_with_the_first_frame_as_the_loader_does() -> None:
    h = FrameHistory(history=3, skip=2, frame_shape=(1, 1, 1))
    frames, ego = np.zeros((3, 1, 1, 1), np.uint8), np.zeros((3, 6), np.float32)
    seen = []
    for step in range(7):
        h.push(np.full((1, 1, 1), step, np.uint8), np.full(6, step, np.float32))
        h.window(frames, ego)
        seen.append(frames.reshape(-1).tolist())
        assert ego[:, 0].tolist() == frames.reshape(-1).tolist()
    # steps t-4, t-2, t; before step 0 the first frame repeats (loader pad_history)
    assert seen == [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 1, 3], [0, 2, 4], [1, 3, 5], [2, 4, 6]]


def test_the_agent_sees_what_training_saw(logged: tuple[SynthConfig, Path, Path]) -> None:
    """Re-simulating the logged episode: the rendered camera JPEG-encodes to the logged bytes, the agent's
    frame equals the loader's decode of them, and its online EKF state equals the ingested ego state."""
    cfg, dataset, run = logged
    policy = load_policy(run)
    assert policy.camera.width == 64 and policy.camera.to_dict()["mount"]["pitch"] == -10.0
    agent = Agent(policy, AgentConfig(dt=cfg.dt), slots=1)
    agent.reset(0, GEO_REFERENCE)
    world, pilot, _, meta = make_episode(cfg, 0)
    from datakit.synth import Renderer, weather_named

    renderer = Renderer(world.town, [front_camera_spec(policy.camera)], weather_named(meta["weather"]),
                        seg_camera=None)
    for t in range(FRAMES):
        control = pilot(world)
        members, _ = load_sample(dataset, sample_key(meta["episode_id"], t))
        image = renderer.render(world)[CAMERAS[0]]
        logged_bytes = members[f"{CAMERAS[0]}.jpg"]
        assert encode_jpeg(image, 90) == logged_bytes, f"frame {t}: the closed-loop camera differs from the log"
        expected = policy.preprocess.image(logged_bytes)                        # what the loader decodes
        assert np.array_equal(agent.frame(image), expected.transpose(2, 0, 1))
        ego = agent.ego_state(0, world.observation.to_measurement())
        import json

        target = np.array(json.loads(members["json"])["targets"][T.EGO_STATE])
        np.testing.assert_allclose(ego, target, atol=2e-6)
        world.step(control.clipped())


def test_speed_protocol_and_the_missing_speed_head(logged: tuple[SynthConfig, Path, Path], tmp_path: Path) -> None:
    cfg, dataset, _ = logged
    run = make_policy_run(dataset, tmp_path / "nospeed", combo="brn", speed_head=False)
    policy = load_policy(run)
    with pytest.raises(ConfigError, match=r"no speed head .* --target-speed"):
        Agent(policy, AgentConfig(dt=0.1))
    agent = Agent(policy, AgentConfig(dt=0.1, target_speed=2.78), slots=1)
    world, _, _, _ = make_episode(cfg, 0)
    agent.reset(0)
    out = agent.step({0: AgentInput(np.zeros((64, 64, 3), np.uint8), world.observation.to_measurement(), 3)})[0]
    assert out.target_speed == 2.78 and out.predicted_speed is None and out.branch == 1     # STRAIGHT → branch 1
    assert out.waypoints.shape == (2, 2) and 0.0 <= out.throttle <= 1.0


def _inputs(cfg: SynthConfig, n: int, seed: int) -> list[AgentInput]:
    rng = np.random.default_rng(seed)
    world, _, _, _ = make_episode(cfg, 0)
    m = world.observation.to_measurement()
    return [AgentInput(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), m, int(c))
            for c in rng.choice([1, 2, 3, 4], n)]


def test_a_route_does_not_depend_on_its_batch(logged: tuple[SynthConfig, Path, Path]) -> None:
    """Fixed K rows: a slot's output is the same whatever the other slots hold; fp64: whatever K is."""
    cfg, _, run = logged
    policy = load_policy(run)
    a, b = _inputs(cfg, 3, 0), _inputs(cfg, 3, 1)
    mine = a[0]
    outs = []
    for others in (a[1:], b[1:], []):
        agent = Agent(policy, AgentConfig(dt=0.1), slots=3)
        for s in range(3):
            agent.reset(s)
        outs.append(agent.step({0: mine, **{i + 1: o for i, o in enumerate(others)}})[0])
    assert all(np.array_equal(o.waypoints, outs[0].waypoints) and o.steer == outs[0].steer for o in outs)
    fp64 = []
    for k in (1, 3):
        agent = Agent(load_policy(run), AgentConfig(dt=0.1, precision="fp64"), slots=k)
        for s in range(k):
            agent.reset(s)
        fp64.append(agent.step({0: mine, **({1: a[1], 2: a[2]} if k == 3 else {})})[0])
    assert np.array_equal(fp64[0].waypoints, fp64[1].waypoints) and fp64[0].predicted_speed == fp64[1].predicted_speed
    assert next(agent.network.parameters()).dtype == torch.float64
