"""Tests of datakit/show.py: projection geometry, the rendered mosaic, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from datakit.errors import ConfigError, MissingKeyError, ShardCorruptError
from datakit.schema import CAMERAS, SEG_MEMBER
from datakit.store.show import (
    CARLA_PALETTE,
    DEFAULT_FRONT_CAMERA,
    load_sample,
    project_ground_points,
    render_sample,
    show_frame,
)
from pipelines.cli import app
from tests.datakit.factories import (
    DATASET_FRONT_CAMERA as FRONT_CAMERA,
    DATASET_SIZE as SIZE,
    steady_light_and_lead,
    write_native_root,
    write_processed_dataset,
)

W = H = 64
CAM = {"fov": 90.0, "mount": {"x": 1.3, "y": 0.0, "z": 2.3, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}}


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_processed_dataset(tmp_path / "ds")


def test_projection_of_ground_points() -> None:
    # fov 90° → focal = W/2; a point 10 m ahead of the camera, 2.3 m below it, on the centre column.
    uv = project_ground_points(np.array([[11.3, 0.0], [21.3, 0.0], [11.3, 2.0], [-3.0, 0.0]]), CAM, W, H)
    np.testing.assert_allclose(uv[0], [W / 2, H / 2 + (W / 2) * 2.3 / 10.0])
    assert H / 2 < uv[1, 1] < uv[0, 1]                      # farther → closer to the horizon
    np.testing.assert_allclose(uv[2, 0], W / 2 - (W / 2) * 2.0 / 10.0)   # left of the car → left in the image
    assert np.isnan(uv[3]).all()                             # behind the camera
    pitched = {**CAM, "mount": {**CAM["mount"], "pitch": -10.0}}         # looking down: the point moves up
    assert project_ground_points(np.array([[11.3, 0.0]]), pitched, W, H)[0, 1] < uv[0, 1]


def test_render_size_waypoints_and_overlay(dataset: Path) -> None:
    members, index = load_sample(dataset, "ep0_000000")
    img = render_sample(members, index)
    assert img.shape == (2 * SIZE, 3 * SIZE, 3) and img.dtype == np.uint8
    doc = json.loads(members["json"])
    uv = project_ground_points(np.array(doc["targets"]["waypoints"]), FRONT_CAMERA, SIZE, SIZE)
    near = np.round(uv[0]).astype(int)
    # The near waypoint is drawn (yellow, BGR) in the front tile, the top-middle one.
    assert tuple(img[near[1], SIZE + near[0]]) == (0, 255, 255)
    # The seg tile (bottom middle) blends the front image with the palette: road (tag 7) in the lower half.
    front = cv2.imdecode(np.frombuffer(members["rgb_front.jpg"], np.uint8), cv2.IMREAD_COLOR)
    road = CARLA_PALETTE[7][::-1].astype(np.float64)
    expected = 0.45 * front[SIZE - 2, 5].astype(np.float64) + 0.55 * road
    np.testing.assert_allclose(img[2 * SIZE - 2, SIZE + 5], expected, atol=1.5)


def test_missing_cameras_and_seg_are_marked_not_fatal(dataset: Path) -> None:
    members, index = load_sample(dataset, "ep1_000002")
    kept = {k: v for k, v in members.items() if not k.startswith((CAMERAS[3], SEG_MEMBER))}
    img = render_sample(kept, {**index, "episodes": {}})        # no camera metadata: default mount
    assert img.shape == (2 * SIZE, 3 * SIZE, 3)
    assert (img[SIZE + 20:, 20:SIZE] == 64).all()                # rear tile: grey "absent"
    assert DEFAULT_FRONT_CAMERA["fov"] == 90.0


def test_show_frame_writes_png(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "deep" / "frame.png"
    assert show_frame(dataset, "ep2_000001", out) == (3 * SIZE, 2 * SIZE)
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape == (2 * SIZE, 3 * SIZE, 3)
    with pytest.raises(MissingKeyError, match="no sample with key 'ep9_000000'"):
        show_frame(dataset, "ep9_000000", out)


def test_damaged_sample_names_dataset_key_and_fix(dataset: Path, tmp_path: Path) -> None:
    side = json.loads((dataset / "shards/train-000000.offsets.json").read_text())
    offset, _ = side["samples"][1]["members"]["json"]
    shard = dataset / "shards/train-000000.tar"
    data = bytearray(shard.read_bytes())
    data[offset] = ord("!")                                         # the JSON's '{' becomes garbage
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardCorruptError, match=rf"^{dataset}: sample ep0_000001: the json member does not parse "
                                                rf"\(.*\); run `datakit verify` {dataset}$"):
        show_frame(dataset, "ep0_000001", tmp_path / "f.png")
    assert not (tmp_path / "f.png").exists()


def test_cli_show(dataset: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "f.png"
    ok = runner.invoke(app, ["show", str(dataset), "--key", "ep0_000003", "--out", str(out)])
    assert ok.exit_code == 0, ok.output
    assert f"wrote {out} (96x64)" in ok.output and out.is_file()
    bad = runner.invoke(app, ["show", str(dataset), "--key", "nope_000000", "--out", str(out)])
    assert bad.exit_code == 1 and bad.output.startswith("error:") and "no sample with key 'nope_000000'" in bad.output
    ext = runner.invoke(app, ["show", str(dataset), "--key", "ep0_000003", "--out", str(tmp_path / "f.xyz")])
    assert ext.exit_code == 1 and "use .png" in ext.output


def test_show_and_stats_on_real_ingest_output(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest
    from datakit.store.stats import dataset_stats

    out = tmp_path / "ds"
    raw = write_native_root(tmp_path / "raw", 2, 6, size=SIZE, mutate=steady_light_and_lead("green", 25.0))
    ingest(IngestConfig(raw=raw, out=out, shard_samples=4, fsync=False))
    assert show_frame(out, "ep01_000002", tmp_path / "f.png") == (3 * SIZE, 2 * SIZE)
    stats = dataset_stats(out)
    assert stats["frames"] == 12 and stats["counts"]["town"] == {"Town01": 6, "Town02": 6}
    assert stats["balance"]["light"] == {"1 green/none": 12} and stats["balance"]["lead_class"] == {"2 20-30 m": 12}


def test_zeroed_json_member_and_bad_offsets_are_one_error(dataset: Path, tmp_path: Path) -> None:
    import json
    import shutil

    from datakit.errors import ShardCorruptError
    from datakit.store.show import show_frame

    ds = tmp_path / "copy"
    shutil.copytree(dataset, ds)
    side = sorted((ds / "shards").glob("*.offsets.json"))[0]
    doc = json.loads(side.read_text())
    key, (o, n) = doc["samples"][0]["key"], doc["samples"][0]["members"]["json"]
    tar = side.with_name(side.name.replace(".offsets.json", ".tar"))
    data = bytearray(tar.read_bytes())
    data[o:o + n] = b"\0" * n
    tar.write_bytes(bytes(data))
    with pytest.raises(ShardCorruptError, match=rf"sample {key}: the json member does not parse \(Expecting value"):
        show_frame(ds, key, tmp_path / "a.png")
    k1 = doc["samples"][1]["key"]
    doc["samples"][1]["members"]["json"] = [10**12, 10**9]
    side.write_text(json.dumps(doc))
    with pytest.raises(ShardCorruptError, match=r"lies outside the \d+-byte shard"):
        show_frame(ds, k1, tmp_path / "b.png")


def test_roll_turns_the_projection_about_the_image_centre() -> None:
    pts = np.array([[8.0, 0.0], [12.0, 1.5], [6.0, -2.0]])
    level = project_ground_points(pts, CAM, W, H) - (W / 2, H / 2)
    rolled = project_ground_points(pts, {**CAM, "mount": {**CAM["mount"], "roll": 90.0}}, W, H) - (W / 2, H / 2)
    np.testing.assert_allclose(np.hypot(*rolled.T), np.hypot(*level.T), rtol=1e-9)    # a turn, not a stretch
    # native roll +90 (right-hand about the forward axis): the camera's right side points down, so the
    # ground below the horizon appears on the image's right
    assert rolled[0, 0] > 0 and abs(rolled[0, 1]) < 1e-9


def test_scale_magnifies_every_tile(dataset: Path, tmp_path: Path) -> None:
    assert show_frame(dataset, "ep2_000001", tmp_path / "f.png", scale=3) == (9 * SIZE, 6 * SIZE)
    with pytest.raises(ConfigError, match="--scale: expected an integer from 1 to 16, got 0"):
        show_frame(dataset, "ep2_000001", tmp_path / "f.png", scale=0)
    res = CliRunner().invoke(app, ["show", str(dataset), "--key", "ep0_000003", "--out", str(tmp_path / "g.png"),
                                   "--scale", "2"])
    assert res.exit_code == 0 and "(192x128)" in res.output


def test_a_nominal_mount_is_refused_in_one_line_naming_the_flags(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest
    from tests.datakit.formats.writers import expert_drive, write_lbc_route

    write_lbc_route(tmp_path / "raw" / "route_00", expert_drive(12))
    out = tmp_path / "ds"
    summary = ingest(IngestConfig(raw=tmp_path / "raw", out=out, format="transfuser", val_fraction=0.0, fsync=False))
    assert any("1 episode(s) have a nominal rgb_front mount" in w and "--camera-preset" in w for w in summary.warnings)
    res = CliRunner().invoke(app, ["show", str(out), "--key", "route_00_000003", "--out", str(tmp_path / "f.png")])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1
    assert "rgb_front camera's mount is nominal" in res.output and "--camera-preset lbc-2020" in res.output
    write_lbc_route(tmp_path / "raw2" / "route_00", expert_drive(12), size=(144, 256))      # LBC's own size
    assert not ingest(IngestConfig(raw=tmp_path / "raw2", out=tmp_path / "ds2", format="transfuser", val_fraction=0.0,
                        fsync=False, reader_options={"transfuser": {"camera_preset": "lbc-2020"}})).warnings
    assert show_frame(tmp_path / "ds2", "route_00_000003", tmp_path / "g.png", scale=2) == (3 * 512, 2 * 288)
