"""TransFuser/LBC route folders: sensors by folder, .json.gz, non-strict JSON, missing sensors, frame mapping."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from datakit.errors import ConfigError, InputNotFoundError
from datakit.formats.transfuser import TransfuserConfig, TransfuserReader
from datakit.ingest.validation import check_episode_meta, check_measurement, validate_episode
from datakit.schema import SEG_MEMBER, F
from tests.datakit.formats.writers import (
    expert_drive,
    write_lbc_route,
    write_transfuser2021_route,
    write_transfuser2022_route,
    write_transfuser_route,
)


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_route_read_field_by_field(tmp_path: Path) -> None:
    route = tmp_path / "Town05_tiny" / "routes_town05_tiny_w3_01_14_10"
    recs = write_transfuser_route(route, 6, gz_frames=(2,), nonstrict_frames=(4,), size=(48, 64))
    reader = TransfuserReader()
    assert reader.list_episodes(tmp_path) == ["Town05_tiny_routes_town05_tiny_w3_01_14_10"]
    ep, = reader.iter_episodes(tmp_path)
    assert len(ep.frames) == 6
    for f, r in zip(ep.frames, recs):
        m = f.measurement
        assert f.problems == [] and check_measurement(m) == []
        assert m[F.LOCATION] == pytest.approx([r["y"], r["x"], 0.0])              # x north, y east → east, north
        assert m[F.ROTATION]["yaw"] == pytest.approx(90.0 - math.degrees(r["theta"]))
        assert m[F.SPEED] == r["speed"] and m[F.COMMAND] == r["command"]
        assert m[F.CONTROL] == {"steer": 0.05, "throttle": 0.6, "brake": 0.0}
        assert m[F.TIMESTAMP] == pytest.approx(0.5 * f.frame)
        assert m[F.TRAFFIC_LIGHT] == {"state": "none", "affects_ego": False}
        assert m[F.TARGET_SPEED] == r["target_speed"]
        assert m[F.TARGET_POINT] == pytest.approx([r["y_command"], r["x_command"], 0.0])
    f0 = ep.frames[0]
    assert f0.images["rgb_front"].read() == (route / "rgb_front" / "0000.png").read_bytes()
    assert f0.images[SEG_MEMBER].read() == (route / "semantics" / "0000.png").read_bytes()   # kept as logged
    meta = ep.meta
    assert check_episode_meta(meta) == []
    assert (meta["town"], meta["weather"]) == ("Town05", "w3")
    assert meta["cameras"]["rgb_front"]["width"] == 64 and meta["cameras"]["rgb_front"]["height"] == 48
    assert meta["unmapped_sensors"] == ["topdown"]
    assert meta["unmapped_keys"] == ["vehicle_hazard", "waypoints"]
    assert sorted(meta["decoding"]) == ["gzip", "non-strict JSON"]
    assert ep.missing == ["rgb_right", "rgb_rear", F.VELOCITY, F.IMU, F.GNSS, F.ROUTE, F.ROUTE_OPTIONS, F.LEAD_VEHICLE,
                          F.EVENTS]
    v = validate_episode(ep)
    assert v.ok and v.frames_ok == 6


def test_lbc_rgb_folder_red_channel_seg_no_light(tmp_path: Path) -> None:
    route = tmp_path / "route_00"
    write_transfuser_route(route, 3, cameras=("rgb",), seg_folder="seg_front", seg_channels=3,
                           light_hazard=None, extra_folders=(), digits=6)
    ep, = TransfuserReader(TransfuserConfig(town="Town02")).iter_episodes(tmp_path)
    assert ep.meta["town"] == "Town02" and ep.meta["weather"] == "unknown"
    assert sorted(ep.frames[0].images) == ["rgb_front", SEG_MEMBER]
    seg = _decode(ep.frames[1].images[SEG_MEMBER].read())
    logged = _decode((route / "seg_front" / "000001.png").read_bytes())
    assert seg.ndim == 2
    np.testing.assert_array_equal(seg, logged[:, :, 2])
    assert F.TRAFFIC_LIGHT in ep.missing and "rgb_left" in ep.missing


def test_broken_measurement_names_the_file(tmp_path: Path) -> None:
    route = tmp_path / "r1"
    write_transfuser_route(route, 4, broken_frames=(2,))
    ep, = TransfuserReader().iter_episodes(tmp_path)
    bad = ep.frames[2]
    assert bad.measurement is None
    assert bad.problems[0].startswith("r1/measurements/0002.json: not valid JSON")
    assert [f.ok for f in validate_episode(ep).frames] == [True, True, False, True]


def test_nan_theta_is_a_problem(tmp_path: Path) -> None:
    route = tmp_path / "r1"
    write_transfuser_route(route, 2)
    (route / "measurements" / "0001.json").write_text('{"x": 1, "y": 2, "theta": NaN, "speed": 1, "steer": 0, '
                                                      '"throttle": 0, "brake": 0, "command": 4}')
    ep, = TransfuserReader().iter_episodes(tmp_path)
    assert ep.frames[1].problems == ["r1/measurements/0001.json: theta must be finite, got nan"]


def test_carla_frame_option(tmp_path: Path) -> None:
    write_transfuser_route(tmp_path / "r", 2)
    ep, = TransfuserReader(TransfuserConfig(xy_frame="carla")).iter_episodes(tmp_path)
    m = ep.frames[1].measurement
    assert m[F.LOCATION] == pytest.approx([12.0, 4.5, 0.0])
    assert m[F.ROTATION]["yaw"] == pytest.approx(-math.degrees(0.1))


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="xy_frame must be one of gps, carla"):
        TransfuserConfig(xy_frame="utm")
    with pytest.raises(InputNotFoundError, match="no route folder"):
        TransfuserReader().list_episodes(tmp_path)
    assert not TransfuserReader().detect(tmp_path).matched


def test_ingest_end_to_end_field_by_field(tmp_path: Path) -> None:
    import json
    import tarfile

    from datakit.ingest import IngestConfig, ingest

    route = tmp_path / "raw" / "routes_town01_w2"
    recs = write_transfuser_route(route, 5, gz_frames=(1,), nonstrict_frames=(3,), broken_frames=(4,))
    out = tmp_path / "dataset"
    ingest(IngestConfig(raw=tmp_path / "raw", out=out, format="transfuser", val_fraction=0.0, fsync=False))
    q = [json.loads(x) for x in (out / "quarantine.jsonl").read_text().splitlines()]
    assert [r["file"] for r in q] == ["routes_town01_w2/measurements/0004.json"]
    index = json.loads((out / "index.json").read_text())
    got = {}
    with tarfile.open(out / index["shards"][0]["path"]) as tar:
        for info in tar:
            key, _, suffix = info.name.partition(".")
            got.setdefault(key, {})[suffix] = tar.extractfile(info).read()
    assert sorted(got) == [f"routes_town01_w2_{i:06d}" for i in range(4)]
    for i in range(4):
        members, r = got[f"routes_town01_w2_{i:06d}"], recs[i]
        m = json.loads(members["json"])["measurement"]
        assert m[F.LOCATION] == pytest.approx([r["y"], r["x"], 0.0]) and m[F.SPEED] == r["speed"]
        assert m[F.COMMAND] == r["command"]
        assert members["rgb_front.png"] == (route / "rgb_front" / f"{i:04d}.png").read_bytes()
        assert members["rgb_left.png"] == (route / "rgb_left" / f"{i:04d}.png").read_bytes()
        assert members["seg_front.png"] == (route / "semantics" / f"{i:04d}.png").read_bytes()
    assert index["episodes"]["routes_town01_w2"]["town"] == "Town01"
    assert index["episodes"]["routes_town01_w2"]["not_read"] == {
        "unmapped_sensors": ["topdown"],
        "unmapped_keys": ["vehicle_hazard", "waypoints"]}


def test_image_without_measurement_is_a_frame_and_stray_files_are_reported(tmp_path: Path) -> None:
    route = tmp_path / "route_00"
    write_transfuser_route(route, 3, cameras=("rgb_front",), extra_folders=())
    (route / "measurements" / "0002.json").unlink()
    (route / "measurements" / "notes.txt").write_text("x")
    (route / "rgb_front" / "preview.png").write_bytes((route / "rgb_front" / "0000.png").read_bytes())
    ep, = TransfuserReader().iter_episodes(tmp_path)
    assert [f.frame for f in ep.frames] == [0, 1, 2]
    orphan = ep.frames[2]
    assert orphan.measurement is None and "rgb_front" in orphan.images
    assert orphan.problems == ["route_00/measurements/0002.json: missing file "
                               "(images numbered 2 exist without a measurement)"]
    assert ep.meta["ignored_files"] == ["route_00/measurements/notes.txt", "route_00/rgb_front/preview.png"]
    v = validate_episode(ep)
    assert v.frames_seen == 3 and v.frames_ok == 2


# ---- the producers' own conventions -----------------------------------------------

def _kept(out: Path) -> tuple[int, int, list[dict]]:
    import json

    index = json.loads((out / "index.json").read_text())
    q = [json.loads(x) for x in (out / "quarantine.jsonl").read_text().splitlines()]
    return index["frames_ingested"], index["frames_seen"], q


@pytest.mark.parametrize("numpy2", [False, True], ids=["numpy1-repr", "numpy2-repr"])
def test_lbc_str_dict_route_is_read_as_lbc_writes_it(tmp_path: Path, numpy2: bool) -> None:
    from datakit.ingest import IngestConfig, ingest

    records = expert_drive(40)
    route = tmp_path / "raw" / "route_00"
    write_lbc_route(route, records, numpy2=numpy2)
    text = (route / "measurements" / "0007.json").read_text()
    assert "'brake': True" in text and ("np.float64(" in text) == numpy2       # written as LBC writes it
    ep, = TransfuserReader().iter_episodes(tmp_path / "raw")
    for f, r in zip(ep.frames, records):
        m = f.measurement
        assert f.problems == [] and check_measurement(m) == [], (f.frame, f.problems, check_measurement(m))
        assert m[F.CONTROL]["brake"] == (1.0 if r["brake"] else 0.0)              # bool → 1.0 / 0.0
        v = float(r["speed"])
        assert m[F.SPEED] == (0.0 if abs(v) < 1e-4 else v)                          # signed; only noise clamped
        assert m[F.TARGET_SPEED] == r["target_speed"]
        assert m[F.TARGET_POINT] == pytest.approx([float(r["y_command"]), float(r["x_command"]), 0.0])
    speeds = [f.measurement[F.SPEED] for f in ep.frames]
    assert min(speeds) == pytest.approx(-0.01753278274022307) and 0.0 in speeds    # rolling back kept, noise → 0
    assert sorted(ep.frames[0].images) == ["rgb_front", "rgb_left", "rgb_right"]
    assert ep.meta["unmapped_sensors"] == ["topdown"] and "unmapped_keys" not in ep.meta   # every LBC key is read
    out = tmp_path / "dataset"
    ingest(IngestConfig(raw=tmp_path / "raw", out=out, format="auto", val_fraction=0.0, fsync=False))
    kept, seen, q = _kept(out)
    assert (kept, seen, q) == (40, 40, [])


def test_transfuser_2021_json_dump_route(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest

    records = expert_drive(25)
    write_transfuser2021_route(tmp_path / "raw" / "Town03_routes_town03_w1_01_14", records)
    ep, = TransfuserReader().iter_episodes(tmp_path / "raw")
    assert [f.problems for f in ep.frames] == [[]] * 25
    assert sorted(ep.frames[0].images) == ["rgb_front", "rgb_left", "rgb_rear", "rgb_right", SEG_MEMBER]
    seg = _decode(ep.frames[3].images[SEG_MEMBER].read())
    assert seg.ndim == 2 and seg.max() < 23                                  # the red channel of the RGB seg
    assert ep.meta["unmapped_keys"] == ["weather"]
    assert ep.meta["unmapped_sensors"] == ["depth_front", "depth_left", "depth_rear", "depth_right", "lidar",
                                           "seg_left", "seg_rear", "seg_right"]
    assert (ep.meta["town"], ep.meta["weather"]) == ("Town03", "w1")
    out = tmp_path / "dataset"
    ingest(IngestConfig(raw=tmp_path / "raw", out=out, format="transfuser", val_fraction=0.0, fsync=False))
    assert _kept(out) == (25, 25, [])


def test_transfuser_2022_json_dump_route_with_hazard_lists(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest

    records = expert_drive(20)
    write_transfuser2022_route(tmp_path / "raw" / "routes_town01_11_28" / "Town01_route0_11_28_16_45_42", records)
    ep, = TransfuserReader().iter_episodes(tmp_path / "raw")
    assert [f.problems for f in ep.frames] == [[]] * 20
    hazards = [f.measurement[F.TRAFFIC_LIGHT]["affects_ego"] for f in ep.frames]
    assert True in hazards and False in hazards                              # light_hazard: a bool, mapped
    assert ep.meta["unmapped_keys"] == ["angle", "ego_matrix", "junction", "stop_sign_hazard", "vehicle_hazard",
                                        "walker_hazard", "waypoints"]
    assert ep.meta["unmapped_sensors"] == ["depth", "label_raw", "lidar", "topdown"]
    out = tmp_path / "dataset"
    ingest(IngestConfig(raw=tmp_path / "raw", out=out, format="transfuser", val_fraction=0.0, fsync=False))
    assert _kept(out) == (20, 20, [])


@pytest.mark.parametrize("key, value, message", [
    ("brake", "'yes'", "brake must be a number in [0, 1] or a boolean, got 'yes'"),
    ("light_hazard", "2", "light_hazard must be a boolean (true/false or 0/1), got 2"),
    ("speed", "True", "speed must be a number, got True"),
    ("theta", "nan", "theta must be finite, got nan"),                      # Python's repr of a NaN compass
    ("command", "7", "command must be a RoadOption value (-1, 1..6), got 7"),
])
def test_wrong_kinds_are_problems_naming_the_field(tmp_path: Path, key: str, value: str, message: str) -> None:
    write_lbc_route(tmp_path / "route_00", expert_drive(3))
    path = tmp_path / "route_00" / "measurements" / "0001.json"
    text = path.read_text()
    if f"'{key}': " not in text:                       # a key LBC does not write (TransFuser 2022 does)
        text = text[:-1] + f", '{key}': 0}}"
    start = text.index(f"'{key}': ") + len(key) + 4
    end = min(i for i in (text.find(",", start), text.find("}", start)) if i >= 0)
    path.write_text(text[:start] + value + text[end:])
    ep, = TransfuserReader().iter_episodes(tmp_path)
    assert ep.frames[1].problems == [f"route_00/measurements/0001.json: {message}"]
    assert [f.problems for f in (ep.frames[0], ep.frames[2])] == [[], []]


# ---- hostile input ------------------------------------------------------------

import gzip  # noqa: E402
import shutil  # noqa: E402

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from datakit.errors import NameCollisionError  # noqa: E402
from datakit.limits import Limits  # noqa: E402
from tests.datakit.hostile import SMALL_LIMITS, json_values, only_problems  # noqa: E402
from tests.datakit.test_imagesize import png_bomb  # noqa: E402

_KEYS = ["x", "y", "theta", "speed", "target_speed", "x_command", "y_command", "command", "steer", "throttle",
         "brake", "light_hazard", "waypoints", "junction", "vehicle_hazard", "weather", "unknown"]


@pytest.fixture(scope="module")
def route_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tf_fuzz") / "raw"
    write_transfuser2022_route(root / "route_00", expert_drive(3))
    return root


def _fresh(template: Path, tmp: Path) -> Path:
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(template, tmp)
    return tmp


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(_KEYS), value=json_values, gz=st.booleans())
def test_any_value_at_any_key_is_a_problem_record(route_template: Path, tmp_path: Path, key: str, value: object,
                                                  gz: bool) -> None:
    import json

    root = _fresh(route_template, tmp_path / "raw")
    path = root / "route_00/measurements/0001.json"
    text = json.dumps({**json.loads(path.read_text()), key: value})
    if gz:
        path.unlink()
        path.with_suffix(".json.gz").write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    (res,) = only_problems(TransfuserReader(limits=SMALL_LIMITS), root)
    assert res.frames_seen == 3


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["measurements/0001.json", "rgb/0001.png", "semantics/0002.png"]),
       data=st.binary(max_size=200), gz_header=st.booleans())
def test_any_bytes_in_any_file_are_a_problem_record(route_template: Path, tmp_path: Path, which: str, data: bytes,
                                                    gz_header: bool) -> None:
    root = _fresh(route_template, tmp_path / "raw")
    (root / "route_00" / which).write_bytes((b"\x1f\x8b\x08\x00" if gz_header else b"") + data)
    (res,) = only_problems(TransfuserReader(limits=SMALL_LIMITS), root)
    assert res.frames_seen == 3


def test_bombs_and_corrupt_gzip_are_quarantined_naming_the_limit(tmp_path: Path) -> None:
    route = tmp_path / "raw" / "route_00"
    write_transfuser_route(route, 4, cameras=("rgb_front",), extra_folders=())
    (route / "measurements" / "0001.json").unlink()
    (route / "measurements" / "0001.json.gz").write_bytes(gzip.compress(b"[" + b"0," * (4 << 20) + b"0]", 9))
    (route / "measurements" / "0002.json").unlink()
    (route / "measurements" / "0002.json.gz").write_bytes(b"\x1f\x8b\x08\x00" + bytes(range(100)))
    (route / "semantics" / "0003.png").write_bytes(png_bomb(30000, 30000))
    limits = Limits(max_json_bytes=1 << 20)
    (res,) = only_problems(TransfuserReader(limits=limits), tmp_path / "raw", limits)
    reasons = {q["frame"]: q["reason"] for q in res.quarantine}
    assert reasons[1] == "route_00/measurements/0001.json.gz: inflates to more than max_json_bytes (1 MiB); not read"
    assert reasons[2].startswith("route_00/measurements/0002.json.gz: gzip data is corrupt")
    assert reasons[3].startswith("route_00/semantics/0003.png: declares 30000x30000 px (900,000,000 pixels)")
    assert len(res.samples) == 1


def test_two_routes_mapping_to_one_id_are_an_error_naming_both(tmp_path: Path) -> None:
    for name in ("a b", "a_b"):
        write_transfuser_route(tmp_path / name, 2, cameras=("rgb_front",), extra_folders=())
    with pytest.raises(NameCollisionError, match=r"route folders 'a b' and 'a_b' both map to episode id 'a_b'"):
        TransfuserReader().list_episodes(tmp_path)


def test_non_ascii_digit_stems_are_not_frames(tmp_path: Path) -> None:
    route = tmp_path / "route_00"
    write_transfuser_route(route, 2, cameras=("rgb_front",), extra_folders=())
    (route / "measurements" / "０００１.json").write_text("{}")          # fullwidth digits
    (route / "measurements" / "²³.json").write_text("{}")                 # int("²³") raises
    ep, = TransfuserReader().iter_episodes(tmp_path)
    assert [f.frame for f in ep.frames] == [0, 1]
    assert ep.meta["ignored_files"] == ["route_00/measurements/²³.json", "route_00/measurements/０００１.json"]
