"""Camera mounts: the producers' presets (as their agent code declares them), --camera overrides, the
nominal marker, TransFuser 2022's stitched cameras, the collector's rolled camera, the ingest flags."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import ConfigError
from datakit.formats.cameras import MOUNT_SOURCE, NOMINAL, PRESETS, is_nominal, parse_camera, resolve_cameras
from datakit.formats.carla import mount_from_carla, mount_to_carla
from datakit.formats.collector import CollectorConfig, CollectorReader
from datakit.formats.transfuser import TransfuserConfig, TransfuserReader
from datakit.schema import SEG_MEMBER
from tests.datakit.formats.writers import (
    CollectorSample,
    collector_record,
    expert_drive,
    make_image,
    rotate_stored,
    write_collector_series,
    write_lbc_route,
    write_transfuser2022_route,
)


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def _mount(cam: dict) -> tuple[float, ...]:
    m = cam["mount"]
    return tuple(m[k] for k in ("x", "y", "z", "roll", "pitch", "yaw"))


def test_lbc_preset_gives_its_three_cameras_in_the_native_frame(tmp_path: Path) -> None:
    write_lbc_route(tmp_path / "route_00", expert_drive(3), size=(144, 256))
    ep, = TransfuserReader(TransfuserConfig(camera_preset="lbc-2020")).iter_episodes(tmp_path)
    cams = ep.meta["cameras"]
    assert ep.problems == []
    # LBC's sensors(): rgb (1.3, 0, 1.3) yaw 0; rgb_left (1.2, -0.25, 1.3) yaw -45 in CARLA (y right, yaw
    # clockwise) → native y left, yaw counter-clockwise: the left camera is at +0.25 m looking +45°
    assert _mount(cams["rgb_front"]) == (1.3, 0.0, 1.3, 0.0, 0.0, 0.0)
    assert _mount(cams["rgb_left"]) == (1.2, 0.25, 1.3, 0.0, 0.0, 45.0)
    assert _mount(cams["rgb_right"]) == (1.2, -0.25, 1.3, 0.0, 0.0, -45.0)
    assert {c["fov"] for c in cams.values()} == {90.0}
    assert {c[MOUNT_SOURCE] for c in cams.values()} == {"preset lbc-2020"}
    assert not any(is_nominal(c) for c in cams.values())


def test_without_a_preset_the_mount_is_marked_nominal(tmp_path: Path) -> None:
    write_lbc_route(tmp_path / "route_00", expert_drive(3))
    ep, = TransfuserReader().iter_episodes(tmp_path)
    front = ep.meta["cameras"]["rgb_front"]
    assert front[MOUNT_SOURCE] == NOMINAL and is_nominal(front)
    assert _mount(ep.meta["cameras"]["rgb_left"])[5] == 90.0                 # the documented nominal yaw


def test_a_preset_of_another_size_is_an_episode_problem_naming_both(tmp_path: Path) -> None:
    write_lbc_route(tmp_path / "route_00", expert_drive(3), size=(36, 64))
    ep, = TransfuserReader(TransfuserConfig(camera_preset="transfuser-2021")).iter_episodes(tmp_path)
    assert any("rgb_front images are 64×36 px, but --camera-preset transfuser-2021 declares 400×300 px" in p
               for p in ep.problems), ep.problems


def test_camera_override_wins_over_the_preset_and_is_converted(tmp_path: Path) -> None:
    write_lbc_route(tmp_path / "route_00", expert_drive(3), size=(144, 256))
    cfg = TransfuserConfig(camera_preset="lbc-2020", cameras={"rgb_front": [1.5, 0.2, 1.7, 1.0, -5.0, 3.0, 100.0]})
    ep, = TransfuserReader(cfg).iter_episodes(tmp_path)
    front = ep.meta["cameras"]["rgb_front"]
    assert _mount(front) == (1.5, -0.2, 1.7, -1.0, -5.0, -3.0) and front["fov"] == 100.0
    assert front[MOUNT_SOURCE] == "--camera"
    assert ep.meta["cameras"]["rgb_left"][MOUNT_SOURCE] == "preset lbc-2020"


def test_transfuser_2022_stitched_image_is_read_as_its_three_cameras(tmp_path: Path) -> None:
    route = tmp_path / "routes_town01" / "Town01_route0"
    write_transfuser2022_route(route, expert_drive(2), size=(160, 320))
    ep, = TransfuserReader(TransfuserConfig(camera_preset="transfuser-2022")).iter_episodes(tmp_path)
    assert [f.problems for f in ep.frames] == [[], []]
    stitched = cv2.imread(str(route / "rgb" / "0001.png"), cv2.IMREAD_UNCHANGED)
    f = ep.frames[1]
    for i, member in enumerate(("rgb_left", "rgb_front", "rgb_right")):       # left | front | right
        np.testing.assert_array_equal(_decode(f.images[member].read()), stitched[:, 320 * i:320 * (i + 1)])
    tags = cv2.imread(str(route / "semantics" / "0001.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(_decode(f.images[SEG_MEMBER].read()), tags[:, 320:640])
    cams = ep.meta["cameras"]
    assert {(c["width"], c["height"], c["fov"]) for c in cams.values()} == {(320, 160, 60.0)}
    assert [_mount(cams[m])[5] for m in ("rgb_left", "rgb_front", "rgb_right")] == [60.0, 0.0, -60.0]


def test_transfuser_2022_image_not_a_whole_number_of_tiles_is_a_problem(tmp_path: Path) -> None:
    route = tmp_path / "r"
    write_transfuser2022_route(route, expert_drive(1), size=(16, 24))
    cv2.imwrite(str(route / "rgb" / "0000.png"), make_image(16, 73, seed=1))
    ep, = TransfuserReader(TransfuserConfig(camera_preset="transfuser-2022")).iter_episodes(tmp_path)
    assert any("expected 3 camera images side by side" in p and "73 px is not a multiple of 3" in p
               for p in ep.frames[0].problems)


@pytest.mark.parametrize("rotate, roll", [(0, 90.0), (90, 0.0)])
def test_collector_preset_rolled_camera_and_rotation(tmp_path: Path, rotate: int, roll: float) -> None:
    img = make_image(256, 256, 3)
    ok, buf = cv2.imencode(".jpg", rotate_stored(img))
    samples = [CollectorSample(t, collector_record(t, 1.5 * j, 2.0, -30.0, 5.0), {"jpeg": buf.tobytes()})
               for j, t in enumerate((0, 3))]
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", samples, per_shard=5)
    ep, = CollectorReader(CollectorConfig(camera_preset="collector", rotate_images=rotate)).iter_episodes(tmp_path)
    front = ep.meta["cameras"]["rgb_front"]
    # the collector's transform '1.25,0,1.85,-90,0,0' is a CARLA roll of -90°: +90° native; rotating the
    # images 90° counter-clockwise on reading undoes it
    assert _mount(front) == (1.25, 0.0, 1.85, roll, 0.0, 0.0) and front["fov"] == 90.0
    assert ep.problems == []


def test_preset_for_another_reader_is_refused() -> None:
    with pytest.raises(ConfigError, match="--camera-preset collector: a preset of collector logs, but the input "
                                          "is read as transfuser"):
        TransfuserConfig(camera_preset="collector")
    with pytest.raises(ConfigError, match="--camera-preset: expected one of lbc-2020, transfuser-2021"):
        CollectorConfig(camera_preset="carla-garage")


@pytest.mark.parametrize("text, message", [
    ("rgb_front:1,2,3", "expected NAME:x,y,z,roll,pitch,yaw,fov"),
    ("rgb_front:1,0,2,0,0,0,abc", "expected NAME:x,y,z,roll,pitch,yaw,fov"),
    ("rgb_top:1,0,2,0,0,0,90", "camera must be one of rgb_front, rgb_left, rgb_right, rgb_rear, got 'rgb_top'"),
    ("rgb_front:1,0,2,0,0,0,200", "fov must be in \\(0, 180\\] deg, got 200"),
    ("rgb_front:1,0,0,0,0,0,90", "z must be above the ground"),
    ("rgb_front:1,0,nan,0,0,0,90", "expected NAME:x,y,z,roll,pitch,yaw,fov"),
])
def test_bad_camera_overrides_say_how(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_camera(text)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-500, 500, allow_nan=False), min_size=6, max_size=6))
def test_mount_conversion_round_trips(values: list[float]) -> None:
    native = mount_from_carla(*values)
    assert mount_to_carla(native) == pytest.approx(dict(zip(("x", "y", "z", "roll", "pitch", "yaw"), values)))
    assert (native["y"], native["yaw"], native["roll"]) == pytest.approx((-values[1], -values[5], -values[3]))


def test_every_preset_declares_a_front_camera_above_the_ground() -> None:
    for p in PRESETS.values():
        cams, problems = resolve_cameras({m: (c.width, c.height) for m, c in p.cameras.items()}, p.name, {}, 90.0)
        assert problems == [] and not is_nominal(cams["rgb_front"]), p.name
        assert p.source.count("@") == 1                                   # repository@commit file:lines


def test_cli_ingest_camera_flags_reach_the_dataset(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from pipelines.cli import app

    write_lbc_route(tmp_path / "raw" / "route_00", expert_drive(12), size=(144, 256))
    out = tmp_path / "ds"
    res = CliRunner().invoke(app, ["ingest", str(tmp_path / "raw"), "--out", str(out), "--no-progress",
                                   "--val-fraction", "0", "--camera-preset", "lbc-2020",
                                   "--camera", "rgb_right:1.2,0.3,1.3,0,0,50,90"])
    assert res.exit_code == 0, res.output
    index = json.loads((out / "index.json").read_text())
    cams = index["episodes"]["route_00"]["cameras"]
    assert cams["rgb_front"][MOUNT_SOURCE] == "preset lbc-2020" and cams["rgb_right"][MOUNT_SOURCE] == "--camera"
    assert _mount(cams["rgb_right"]) == (1.2, -0.3, 1.3, 0.0, 0.0, -50.0)
    bad = CliRunner().invoke(app, ["ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "ds2"),
                                   "--camera", "rgb_front:1,2"])
    assert bad.exit_code != 0 and "expected NAME:x,y,z,roll,pitch,yaw,fov" in bad.output
    assert len(bad.output.strip().splitlines()) == 1
