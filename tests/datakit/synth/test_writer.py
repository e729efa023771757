"""synthesize(): native layout, schema validity of every record, determinism, workers, output errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest

from datakit.errors import ConfigError, OutputNotWritableError
from datakit.schema import CAMERAS, NUM_SEG_CLASSES, ROAD_OPTION, SEG_MEMBER, F, load_json_schema
from datakit.synth import SynthConfig, episode_id, synthesize

SIZE, FRAMES = 64, 30


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("synth") / "raw"
    summary = synthesize(SynthConfig(out=out, episodes=2, frames=FRAMES, size=SIZE, seed=7))
    return out, summary


def _finite(value) -> bool:
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return True
    if isinstance(value, (int, float)):
        return math.isfinite(value)
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    return all(_finite(v) for v in value.values())


def test_layout_files_and_images(synth_run) -> None:
    out, summary = synth_run
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == [episode_id(7, 0), episode_id(7, 1)]
    assert not any(p.name.startswith(".") for p in out.iterdir())  # no partial episodes left
    for ep in summary.episodes:
        root = out / ep.episode_id
        stems = [f"{t:06d}" for t in range(FRAMES)]
        for cam in CAMERAS:
            assert sorted(p.stem for p in (root / cam).iterdir()) == stems
            img = cv2.imdecode(np.frombuffer((root / cam / "000003.jpg").read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
            assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        for stem in stems:
            seg = cv2.imread(str(root / SEG_MEMBER / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            assert seg.shape == (SIZE, SIZE) and seg.dtype == np.uint8
            assert int(seg.max()) < NUM_SEG_CLASSES
        assert sorted(p.stem for p in (root / "measurements").iterdir()) == stems


def test_episode_json_validates(synth_run) -> None:
    out, summary = synth_run
    schema = load_json_schema("episode")
    for ep in summary.episodes:
        meta = json.loads((out / ep.episode_id / "episode.json").read_text())
        jsonschema.validate(meta, schema)
        assert meta["episode_id"] == ep.episode_id and "." not in ep.episode_id
        assert set(meta["cameras"]) == set(CAMERAS)
        assert meta["cameras"]["rgb_front"]["width"] == SIZE and meta["frames"] == FRAMES
        assert meta["dt"] == pytest.approx(1 / meta["fps"])


def test_every_measurement_validates(synth_run) -> None:
    out, summary = synth_run
    schema = load_json_schema("measurement")
    commands = set(ROAD_OPTION.values())
    for ep in summary.episodes:
        stamps = []
        for t in range(FRAMES):
            rec = json.loads((out / ep.episode_id / "measurements" / f"{t:06d}.json").read_text())
            jsonschema.validate(rec, schema)
            assert all(name in rec for name in F.REQUIRED)
            assert set(rec) <= set(F.REQUIRED) | set(F.OPTIONAL) | set(F.PROVENANCE)
            assert _finite(rec), f"{ep.episode_id}/{t}: non-finite value"
            assert rec[F.FRAME] == t and rec[F.COMMAND] in commands
            assert 1 <= len(rec[F.ROUTE]) <= 20
            gaps = np.linalg.norm(np.diff(np.array(rec[F.ROUTE])[:, :2], axis=0), axis=1)
            assert np.all(gaps <= 2.0 + 1e-6)
            assert rec[F.TRAFFIC_LIGHT]["state"] in ("red", "yellow", "green", "none")
            stamps.append(rec[F.TIMESTAMP])
        assert all(b > a for a, b in zip(stamps, stamps[1:]))


def test_same_seed_same_bytes_other_seed_differs(synth_run, tmp_path) -> None:
    out, _ = synth_run
    again = tmp_path / "again"
    synthesize(SynthConfig(out=again, episodes=2, frames=FRAMES, size=SIZE, seed=7, workers=2))
    a, b = _tree(out), _tree(again)
    a.pop("config.json"), b.pop("config.json")  # records out and workers
    assert a == b
    other = tmp_path / "other"
    synthesize(SynthConfig(out=other, episodes=1, frames=FRAMES, size=SIZE, seed=8))
    ep7, ep8 = _tree(out / episode_id(7, 0)), _tree(other / episode_id(8, 0))
    assert ep7["measurements/000010.json"] != ep8["measurements/000010.json"]
    assert ep7["rgb_front/000010.jpg"] != ep8["rgb_front/000010.jpg"]


def test_existing_episodes_need_overwrite(synth_run) -> None:
    out, _ = synth_run
    with pytest.raises(OutputNotWritableError, match="already holds 2 of these episodes.*--overwrite"):
        synthesize(SynthConfig(out=out, episodes=2, frames=FRAMES, size=SIZE, seed=7))


def test_out_is_a_file(tmp_path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputNotWritableError, match="is a file"):
        synthesize(SynthConfig(out=f, episodes=1, frames=2, size=SIZE))


@pytest.mark.parametrize(("option", "value", "message"), [
    ("episodes", 0, "--episodes: expected an integer in 1..100000, got 0"),
    ("size", 8, "--size: expected an integer in 16..2048, got 8"),
    ("jpeg_quality", 0, "--jpeg-quality: expected an integer in 1..100, got 0"),
    ("image_format", "bmp", "--format: expected one of jpg, png, got 'bmp'"),
    ("fps", float("nan"), r"--fps: expected a number in \(0, 1000\], got nan"),
    ("seed", -1, "--seed: expected an integer in 0..4294967295, got -1"),
])
def test_config_validation_names_the_option(tmp_path, option, value, message) -> None:
    with pytest.raises(ConfigError, match=message):
        SynthConfig(out=tmp_path, **{option: value})


def test_png_format(tmp_path) -> None:
    summary = synthesize(SynthConfig(out=tmp_path, episodes=1, frames=2, size=32, image_format="png"))
    root = tmp_path / summary.episodes[0].episode_id
    img = cv2.imread(str(root / "rgb_rear" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (32, 32, 3)


def test_steer_noise_perturbs_the_drive_not_the_logged_control(tmp_path) -> None:
    def run(name: str, noise: float) -> dict[str, bytes]:
        synthesize(SynthConfig(out=tmp_path / name, episodes=1, frames=60, size=16, seed=3, steer_noise=noise))
        return _tree(tmp_path / name / episode_id(3, 0))

    clean, noisy, again = run("clean", 0.0), run("noisy", 1.5), run("again", 1.5)
    assert noisy == again
    loc = [json.loads(noisy[f"measurements/{t:06d}.json"])["location"] for t in range(60)]
    ref = [json.loads(clean[f"measurements/{t:06d}.json"])["location"] for t in range(60)]
    assert max(np.hypot(a[0] - b[0], a[1] - b[1]) for a, b in zip(loc, ref)) > 0.05
    steer = [json.loads(noisy[f"measurements/{t:06d}.json"])["control"]["steer"] for t in range(60)]
    assert max(abs(s) for s in steer) <= 1.0


def test_turn_bias_gives_routes_more_turns(town) -> None:
    from datakit.synth import random_route

    def turn_share(bias: float) -> float:
        cmds = [c.command for seed in range(30) for c in
                random_route(town, np.random.default_rng(seed), 500, turn_bias=bias).crossings if c.junction]
        return sum(c in (ROAD_OPTION["LEFT"], ROAD_OPTION["RIGHT"]) for c in cmds) / len(cmds)

    plain, biased = turn_share(0.0), turn_share(0.8)
    assert biased > plain + 0.15 and biased > 0.8


def test_bend_start_puts_a_bend_first_and_leaves_the_other_episodes_as_they_were(tmp_path) -> None:
    from datakit.synth import build_town
    from datakit.synth.writer import make_episode

    def routes(share: float) -> list[list[int]]:
        cfg = SynthConfig(out=tmp_path, episodes=8, frames=50, size=16, towns=2, vehicles=2, bend_start=share)
        return [make_episode(cfg, i)[0].route.nodes for i in range(8)]

    plain, half, every = routes(0.0), routes(0.5), routes(1.0)
    towns = [build_town(0), build_town(1)]                          # episode i drives in layout i % 2
    assert all(towns[i % 2].is_bend(r[1]) for i, r in enumerate(every))   # the first node a bend, every one
    assert not all(towns[i % 2].is_bend(r[1]) for i, r in enumerate(plain))
    drawn = [np.random.default_rng([0, i, 3, 0]).random() < 0.5 for i in range(8)]   # the bend's own stream
    assert 0 < sum(drawn) < 8
    for i in range(8):
        if drawn[i]:
            assert half[i] == every[i]
        else:
            assert half[i] == plain[i]                               # the others keep their routes


def test_town_bends_are_corners_without_a_junction(town) -> None:
    bends = [n for n in range(len(town.nodes)) if town.is_bend(n)]
    assert bends and not any(town.is_junction(n) for n in bends)
    for n in bends:
        a, b = sorted(town.neighbors[n])
        assert (b - a) % 2 == 1                                      # the two roads meet at a right angle
    assert {town.neighbors[a][k] for a, k in town.bend_approaches()} == set(bends)


@pytest.mark.parametrize(("option", "value", "message"), [
    ("turn_bias", 1.0, "--turn-bias: expected a number in \\[0, 1\\), got 1.0"),
    ("vehicles", -1, "--vehicles: expected an integer in 0..60, got -1"),
    ("pedestrians", 1000, "--pedestrians: expected an integer in 0..400, got 1000"),
    ("bend_start", 1.5, "--bend-start: expected a number in \\[0, 1\\], got 1.5"),
])
def test_traffic_options_are_validated(tmp_path, option, value, message) -> None:
    with pytest.raises(ConfigError, match=message):
        SynthConfig(out=tmp_path, **{option: value})
