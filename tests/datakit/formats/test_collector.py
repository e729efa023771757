"""Collector WebDataset shards: name parsing, gzip by content, jsonpickle, segmentation, rotation, mapping."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from datakit.errors import ConfigError, InputNotFoundError
from datakit.formats.carla import decide_convention
from datakit.formats.collector import CollectorConfig, CollectorReader, parse_shard_name
from datakit.ingest.validation import check_episode_meta, check_measurement, validate_episode
from datakit.schema import ROAD_OPTION, SEG_MEMBER, F
from tests.datakit.formats.writers import (
    CollectorSample,
    collector_record,
    make_image,
    rotate_stored,
    write_collector_series,
)

H = W = 16


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _seg(seed: int) -> np.ndarray:
    return (make_image(H, W, seed, channels=1) % 23).astype(np.uint8)


def _drive(ticks: list[int], x0: float, *, direction: int = 4, collision_at: int | None = None,
           rolled: bool = False, four_cameras: bool = False, drop: tuple[str, ...] = ()) -> list[CollectorSample]:
    """Samples of a car driving north-east at 5 m/s in CARLA's frame (yaw −30° there)."""
    out = []
    for j, tick in enumerate(ticks):
        seg = _seg(tick)
        rec = collector_record(tick, x0 + 1.5 * j, 2.0 - 0.8 * j, -30.0, 5.0, direction=direction,
                               seg=rotate_stored(seg) if rolled else seg, collision=(tick == collision_at),
                               light="red" if j % 2 else -1, dist_to_vehicle=12.5 if j % 2 else -1.0, drop=drop)
        img = make_image(H, W, tick)
        img = rotate_stored(img) if rolled else img
        if four_cameras:
            images = {f"{c}.jpeg": _jpeg(make_image(H, W, tick + k))
                      for k, c in enumerate(("front", "left", "right", "back"))}
        else:
            images = {"jpeg": _jpeg(img)}
        out.append(CollectorSample(tick, rec, images))
    return out


@pytest.fixture
def series_a(tmp_path: Path) -> tuple[Path, list[CollectorSample]]:
    """navigation/Town01_ClearNoon_normal_*: 4 episodes (jump, key gap, collision reset), gzip shards."""
    samples = (_drive([0, 3, 6, 9], 0.0)                                   # e0
               + _drive([12, 15, 18], 100.0)                               # e1: location jump ~98 m
               + _drive([27, 30, 33], 104.5, collision_at=33)              # e2: key gap 18 → 27
               + _drive([36, 39], 109.0))                                  # e3: collision reset after 33
    root = tmp_path / "raw"
    first, *_ = write_collector_series(root / "navigation", "Town01_ClearNoon_normal", samples, per_shard=5,
                                       gzip_compress=True)
    first.write_bytes(gzip.decompress(first.read_bytes()))                   # mixed: one plain, two gzip
    return root, samples


def test_parse_shard_name() -> None:
    assert parse_shard_name("Town10HD_WetCloudySunset_aggressive_000012.tar") == {
        "town": "Town10HD", "weather": "WetCloudySunset", "behavior": "aggressive", "index": 12}
    assert parse_shard_name("Town01_ClearNoon_normal.tar") is None


def test_detect_counts_gzip_by_content(series_a: tuple[Path, list]) -> None:
    root, _ = series_a
    d = CollectorReader().detect(root)
    assert d.matched and "3 collector shard(s)" in d.reason and "2 gzip-compressed" in d.reason
    assert "not named like a shard" not in d.reason
    miss = CollectorReader().detect(root / "navigation" / "nothing")
    assert not miss.matched


def test_detect_names_tar_files_it_will_not_read(series_a: tuple[Path, list]) -> None:
    root, _ = series_a
    (root / "navigation" / "backup.tar").write_bytes(b"")
    d = CollectorReader().detect(root)
    assert d.matched
    assert "1 other .tar file(s) not named like a shard are NOT read, e.g. navigation/backup.tar" in d.reason


def test_segmentation_records_each_rule(series_a: tuple[Path, list]) -> None:
    root, _ = series_a
    reader = CollectorReader()
    eps = list(reader.iter_episodes(root))
    assert [len(e.frames) for e in eps] == [4, 3, 3, 2]
    assert [e.episode for e in eps] == reader.list_episodes(root) == [
        f"navigation_Town01_ClearNoon_normal_e{i:04d}" for i in range(4)]
    rules = [[b["rule"] for b in e.boundaries[0]["found"]] for e in eps]
    assert rules[0] == ["series_start"]
    assert rules[1] == ["location_jump"]
    assert rules[2] == ["key_gap"]
    assert rules[3] == ["collision_reset"]
    assert eps[1].boundaries[0]["found"][0]["distance_m"] > 20
    assert eps[2].boundaries[0]["found"][0] == {"rule": "key_gap", "from": "sample000018", "to": "sample000027",
                                                "expected_step": 3,
                                                "at": "Town01_ClearNoon_normal_000001.tar:sample000027"}
    assert eps[-1].boundaries[-1] == {"side": "end", "rule": "series_end"}
    # jump threshold is an option: 200 m keeps e0 and e1 together
    assert len(list(CollectorReader(CollectorConfig(jump_m=200.0)).iter_episodes(root))) == 3


def test_fields_mapped_to_native_frame(series_a: tuple[Path, list]) -> None:
    root, samples = series_a
    eps = list(CollectorReader().iter_episodes(root))
    frames = [f for e in eps for f in e.frames]
    assert len(frames) == len(samples)
    for f, s in zip(frames, samples):
        r, m = s.record, f.measurement
        assert f.problems == [] and check_measurement(m) == []
        assert m[F.TIMESTAMP] == pytest.approx(s.tick * 0.1)
        assert m[F.LOCATION] == pytest.approx([r["location"][0], -r["location"][1], r["location"][2]])
        assert m[F.ROTATION]["yaw"] == pytest.approx(30.0)                       # CARLA yaw −30° → +30°
        assert m[F.SPEED] == pytest.approx(float(r["speed"]))
        assert m[F.VELOCITY] == pytest.approx([r["velocity"][0], -r["velocity"][1], r["velocity"][2]])
        assert m[F.CONTROL] == pytest.approx({"steer": float(r["steer"]), "throttle": 0.5, "brake": 0.0})
        assert m[F.COMMAND] == ROAD_OPTION["LANEFOLLOW"]
        assert m[F.ROUTE][0] == pytest.approx([r["waypoints"][0][0], -r["waypoints"][0][1], 0.5])
        red = r["traffic_light_state"] == "red"
        assert m[F.TRAFFIC_LIGHT] == {"state": "red" if red else "none", "affects_ego": red}
        assert m[F.LEAD_VEHICLE] == {"distance": 12.5 if r["dist_to_vehicle"] > 0 else None}
        assert m[F.EVENTS] == {"collision": bool(r["collision"])}
        ax, ay, az, gx, gy, gz, compass = r["imu"]
        assert m[F.IMU]["accelerometer"] == pytest.approx([ax, -ay, az])
        assert m[F.IMU]["gyroscope"] == pytest.approx([-gx, gy, -gz])
        assert m[F.IMU]["compass"] == pytest.approx(compass)
        assert m[F.GNSS] == pytest.approx(dict(zip(("lat", "lon", "alt"), r["gnss"])))
        assert f.images["rgb_front"].read() == s.images["jpeg"]                   # bytes as logged
        seg = cv2.imdecode(np.frombuffer(f.images[SEG_MEMBER].read(), np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(seg, np.asarray(r["semseg"], np.uint8).reshape(H, W))
    meta = eps[0].meta
    assert check_episode_meta(meta) == []
    assert (meta["town"], meta["weather"], meta["behavior"], meta["navigation_type"]) == (
        "Town01", "ClearNoon", "normal", "navigation")
    assert meta["dt"] == pytest.approx(0.3) and meta["cameras"]["rgb_front"]["width"] == W
    assert meta["unmapped_keys"] == ["acceleration", "dist_to_walker", "obstacle", "vehicle_state", "walker_state"]
    assert eps[0].missing == ["rgb_left", "rgb_right", "rgb_rear", F.ROUTE_OPTIONS, F.TARGET_SPEED, F.TARGET_POINT]
    assert validate_episode(eps[0]).frames_ok == 4


def test_rotation_undone_on_images_and_segmentation(tmp_path: Path) -> None:
    samples = _drive([0, 3, 6], 0.0, rolled=True)
    write_collector_series(tmp_path, "Town03_ClearNoon_normal", samples, per_shard=10)
    ep, = CollectorReader(CollectorConfig(rotate_images=90)).iter_episodes(tmp_path)
    for f, s in zip(ep.frames, samples):
        img = cv2.imdecode(np.frombuffer(f.images["rgb_front"].read(), np.uint8), cv2.IMREAD_UNCHANGED)
        stored = cv2.imdecode(np.frombuffer(s.images["jpeg"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert f.images["rgb_front"].ext == "png"
        np.testing.assert_array_equal(img, np.rot90(stored, 1))                  # exactly the stored pixels, upright
        seg = cv2.imdecode(np.frombuffer(f.images[SEG_MEMBER].read(), np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(seg, _seg(s.tick))                          # the upright segmentation
    assert ep.meta["rotate_images"] == 90


def test_four_cameras_old_version_carla08_commands(tmp_path: Path) -> None:
    old = ("imu", "gnss", "semseg", "traffic_light_state", "affected_by_traffic_light", "velocity")
    samples = _drive([0, 3, 6, 9, 12], 0.0, direction=2, four_cameras=True, drop=old)
    samples[3].record["modified_direction"] = 3.0                                 # one left turn (0.8: 3 = left)
    write_collector_series(tmp_path / "straight", "Town02_WetNoon_cautious", samples, per_shard=10)
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert ep.meta["command_convention"]["name"] == "carla08"
    assert [f.measurement[F.COMMAND] for f in ep.frames] == [4, 4, 4, 1, 4]
    assert all(sorted(f.images) == ["rgb_front", "rgb_left", "rgb_rear", "rgb_right"] for f in ep.frames)
    assert ep.frames[0].images["rgb_rear"].read() == samples[0].images["back.jpeg"]
    assert ep.missing == [SEG_MEMBER, F.VELOCITY, F.IMU, F.GNSS, F.ROUTE_OPTIONS, F.TRAFFIC_LIGHT, F.TARGET_SPEED,
                          F.TARGET_POINT]
    assert all(F.IMU not in f.measurement for f in ep.frames)
    forced = CollectorReader(CollectorConfig(command_convention="roadoption"))
    assert [f.measurement[F.COMMAND] for f in next(forced.iter_episodes(tmp_path)).frames] == [2, 2, 2, 3, 2]


def test_decide_convention() -> None:
    assert decide_convention([4, 4, 1])[0] == "roadoption"
    assert decide_convention([2, 2, 5, 0])[0] == "carla08"
    assert decide_convention([2, 2, 2, 3])[0] == "carla08"
    assert decide_convention([4, 4, 4, 2, 3])[0] == "roadoption"


def test_bad_samples_become_frame_problems(tmp_path: Path) -> None:
    samples = _drive([0, 3, 6, 9], 0.0)
    samples[1].json_text = "{'speed': 1.0, "                                     # not JSON in any variant
    samples[2].record["location"] = {"py/object": "subprocess.Popen", "args": ["rm"]}
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", samples, per_shard=10)
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert ep.frames[0].problems == [] and ep.frames[3].problems == []
    assert ep.frames[1].measurement is None
    assert "Town01_ClearNoon_normal_000000.tar:sample000003.json: not valid JSON" in ep.frames[1].problems[0]
    assert "unsupported jsonpickle object 'subprocess.Popen'" in ep.frames[2].problems[0]
    v = validate_episode(ep)
    assert [f.ok for f in v.frames] == [True, False, False, True]


def test_truncated_shard_reported_not_dropped(tmp_path: Path) -> None:
    path, = write_collector_series(tmp_path, "Town01_ClearNoon_normal", _drive([0, 3, 6], 0.0), per_shard=10)
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])                                      # cut inside the second sample
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert any("unreadable after sample" in p for f in ep.frames for p in f.problems)


def test_configuration_sets_sample_spacing(tmp_path: Path) -> None:
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", _drive([0, 5, 10], 0.0), per_shard=10)
    (tmp_path / "Town01_configuration.json").write_text('{"fixed_delta_seconds": 0.05, "ticks_per_sample": 5,}')
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert ep.meta["dt"] == pytest.approx(0.25)
    assert [f.measurement[F.TIMESTAMP] for f in ep.frames] == pytest.approx([0.0, 0.25, 0.5])
    assert ep.meta["configuration"]["ticks_per_sample"] == 5


def test_config_errors_and_missing_input(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="rotate_images must be 0, 90, 180 or 270"):
        CollectorConfig(rotate_images=45)
    with pytest.raises(ConfigError, match="jump_m must be a positive"):
        CollectorConfig(jump_m=-1)
    with pytest.raises(InputNotFoundError, match="no collector shard"):
        CollectorReader().list_episodes(tmp_path)


def test_geo_reference_estimate_matches_native_projection(series_a: tuple[Path, list]) -> None:
    ep = next(CollectorReader().iter_episodes(series_a[0]))
    geo, m = ep.meta["geo_reference"], ep.frames[0].measurement
    lat = geo["lat"] + math.degrees(m[F.LOCATION][1] / 6378137.0)
    assert lat == pytest.approx(m[F.GNSS]["lat"])


def test_read_episode_alone_equals_streamed(series_a: tuple[Path, list]) -> None:
    root, _ = series_a
    streamed = list(CollectorReader().iter_episodes(root))
    alone = CollectorReader().read_episode(root, streamed[2].episode)          # fresh reader: plans, then reads
    assert [f.measurement for f in alone.frames] == [f.measurement for f in streamed[2].frames]
    assert ([f.images["rgb_front"].read() for f in alone.frames]
            == [f.images["rgb_front"].read() for f in streamed[2].frames])
    with pytest.raises(InputNotFoundError, match="no collector episode 'nope_e0000'"):
        CollectorReader().read_episode(root, "nope_e0000")


def test_non_strict_json_members_segment_like_strict(tmp_path: Path) -> None:
    from tests.datakit.formats.writers import nonstrict_dumps

    samples = _drive([0, 3, 6], 0.0) + _drive([9, 12], 300.0)
    for s in samples:
        rec = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in s.record.items()}
        s.json_text = nonstrict_dumps(rec)
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", samples, per_shard=10)
    eps = list(CollectorReader().iter_episodes(tmp_path))
    assert [len(e.frames) for e in eps] == [3, 2]
    assert eps[1].boundaries[0]["found"][0]["rule"] == "location_jump"
    assert all(f.problems == [] for e in eps for f in e.frames)


def _dataset_samples(out: Path) -> dict[str, dict[str, bytes]]:
    """The ingested dataset's samples read with plain tarfile (independent of datakit.store.shards)."""
    import json
    import tarfile

    samples: dict[str, dict[str, bytes]] = {}
    for entry in json.loads((out / "index.json").read_text())["shards"]:
        with tarfile.open(out / entry["path"]) as tar:
            for info in tar:
                key, _, suffix = info.name.partition(".")
                samples.setdefault(key, {})[suffix] = tar.extractfile(info).read()
    return samples


def test_ingest_end_to_end_field_by_field(series_a: tuple[Path, list], tmp_path: Path) -> None:
    import json

    from datakit.ingest import IngestConfig, ingest

    root, written = series_a
    written[5].record["throttle"] = 3.0                                        # one bad value → quarantined
    write_collector_series(root / "navigation", "Town01_ClearNoon_normal", written, per_shard=5)
    out = tmp_path / "dataset"
    summary = ingest(IngestConfig(raw=root, out=out, format="collector", val_fraction=0.0, fsync=False))
    assert "quarantined 1" in summary.line()
    quarantine = [json.loads(x) for x in (out / "quarantine.jsonl").read_text().splitlines()]
    assert quarantine[0]["file"] == "Town01_ClearNoon_normal_000001.tar:sample000015"
    assert "control.throttle must be in [0, 1], got 3.0" in quarantine[0]["reason"]
    samples = _dataset_samples(out)
    assert len(samples) == len(written) - 1
    by_tick = {s.tick: s for s in written}
    for members in samples.values():
        doc = json.loads(members["json"])
        m = doc["measurement"]
        s = by_tick[round(m[F.TIMESTAMP] / 0.1)]
        assert m[F.LOCATION] == pytest.approx([s.record["location"][0], -s.record["location"][1], 0.5])
        assert m[F.SPEED] == pytest.approx(float(s.record["speed"]))
        assert m[F.COMMAND] == ROAD_OPTION["LANEFOLLOW"] and doc["targets"]["branch"] == 0
        assert members["rgb_front.jpg"] == s.images["jpeg"]
        seg = cv2.imdecode(np.frombuffer(members["seg_front.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(seg, _seg(s.tick))
    index = json.loads((out / "index.json").read_text())
    assert sorted(index["episodes"]) == [f"navigation_Town01_ClearNoon_normal_e{i:04d}" for i in range(4)]
    assert index["episodes"]["navigation_Town01_ClearNoon_normal_e0000"]["town"] == "Town01"


def test_bad_configuration_quarantines_its_series(tmp_path: Path) -> None:
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", _drive([0, 3], 0.0), per_shard=10)
    (tmp_path / "Town01_configuration.json").write_text('{"ticks_per_sample": 0}')
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert ep.problems == ["Town01_configuration.json: ticks_per_sample must be an integer in [1, 99999999], got 0"]
    assert validate_episode(ep).problems[0] == ep.problems[0]


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.floats(-179.0, 179.0), st.floats(-500, 500), st.floats(-500, 500), st.floats(0.5, 30))
def test_handedness_conversion_is_consistent(yaw_carla: float, x: float, y: float, speed: float) -> None:
    """After conversion, heading, velocity and CARLA's compass agree with the native conventions."""
    from datakit.formats.carla import collector_to_native
    from datakit.formats.jsondecode import decode_jsonpickle
    from tests.datakit.formats.writers import encode_jsonpickle

    raw = decode_jsonpickle(encode_jsonpickle(collector_record(3, x, y, yaw_carla, speed)))
    m, problems = collector_to_native(raw, 0, 3, 0.1, "roadoption", "t")
    assert problems == [] and check_measurement(m) == []
    yaw = math.radians(m[F.ROTATION]["yaw"])
    vx, vy, _ = m[F.VELOCITY]
    assert math.atan2(vy, vx) == pytest.approx(yaw, abs=1e-9)                      # moving along the heading
    diff = m[F.IMU]["compass"] - (math.pi / 2 - yaw)
    assert abs(math.remainder(diff, 2 * math.pi)) < 1e-9                           # same angle, mod 2π
    assert m[F.LOCATION][:2] == pytest.approx([x, -y])


def test_cli_ingest_auto_detects_and_passes_reader_options(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from pipelines.cli import app

    samples = _drive([0, 3, 6], 0.0, rolled=True) + _drive([9, 12, 15], 400.0, rolled=True)
    write_collector_series(tmp_path / "raw", "Town04_SoftRainNoon_aggressive", samples, per_shard=2, gzip_compress=True)
    out = tmp_path / "ds"
    res = CliRunner().invoke(app, ["ingest", str(tmp_path / "raw"), "--out", str(out), "--no-progress",
                                   "--rotate-images", "90", "--workers", "2", "--val-fraction", "0"])
    assert res.exit_code == 0, res.output
    config = json.loads((out / "config.json").read_text())
    assert config["format"] == "collector" and config["reader_options"] == {"collector": {"rotate_images": 90}}
    got = _dataset_samples(out)
    assert len(got) == 6
    seg = cv2.imdecode(np.frombuffer(got["Town04_SoftRainNoon_aggressive_e0001_000001"]["seg_front.png"], np.uint8),
                       cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(seg, _seg(12))                                  # upright after the worker read it
    res = CliRunner().invoke(app, ["ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "ds2"), "--no-progress",
                                   "--xy-frame", "carla"])
    assert res.exit_code == 1
    assert "reader options for transfuser given, but the input is read as collector" in res.output


# ---- hostile input ------------------------------------------------------------

import io  # noqa: E402
import json  # noqa: E402
import tarfile  # noqa: E402

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from datakit.errors import NameCollisionError  # noqa: E402
from datakit.limits import Limits  # noqa: E402
from tests.datakit.formats.writers import encode_jsonpickle, write_collector_shard  # noqa: E402
from tests.datakit.hostile import SMALL_LIMITS, json_values, only_problems  # noqa: E402

_SHARD = "Town01_ClearNoon_normal_000000.tar"
_COLLECTOR_KEYS = ["location", "moving_direction", "speed", "velocity", "steer", "throttle", "brake", "direction",
                   "modified_direction", "waypoints", "traffic_light_state", "affected_by_traffic_light",
                   "dist_to_vehicle", "collision", "imu", "gnss", "semseg", "unknown"]


def _record(tick: int) -> dict:
    return json.loads(json.dumps(encode_jsonpickle(collector_record(tick, 0.5 * tick, 0.0, 0.0, 5.0,
                                                                    seg=_seg(tick)))))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(_COLLECTOR_KEYS), value=json_values, gz=st.booleans())
def test_any_value_at_any_key_is_a_problem_record(tmp_path: Path, key: str, value: object, gz: bool) -> None:
    samples = _drive([0, 3, 6], 0.0)
    samples[1].json_text = json.dumps({**_record(3), key: value})
    root = tmp_path / "raw"
    write_collector_shard(root / _SHARD, samples, gzip_compress=gz)
    results = only_problems(CollectorReader(limits=SMALL_LIMITS), root)
    assert sum(r.frames_seen for r in results) == 3


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(member=st.sampled_from(["json", "jpeg"]), data=st.binary(max_size=200), cut=st.integers(0, 4000))
def test_any_member_bytes_or_truncated_shard_is_a_problem_record(tmp_path: Path, member: str, data: bytes,
                                                                 cut: int) -> None:
    samples = _drive([0, 3, 6], 0.0)
    if member == "json":
        samples[1].json_text = data.decode("latin-1")
    else:
        samples[1].images["jpeg"] = data
    root = tmp_path / "raw"
    path = write_collector_shard(root / _SHARD, samples, gzip_compress=cut % 2 == 1)
    path.write_bytes(path.read_bytes()[:max(len(path.read_bytes()) - cut, 0)])
    for reader in (CollectorReader(limits=SMALL_LIMITS),):
        try:
            episodes = reader.list_episodes(root)
        except InputNotFoundError:
            continue
        assert episodes
        only_problems(reader, root)


def _tar(members: list[tarfile.TarInfo | tuple[str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for m in members:
            if isinstance(m, tarfile.TarInfo):
                tar.addfile(m)
            else:
                info = tarfile.TarInfo(m[0])
                info.size = len(m[1])
                tar.addfile(info, io.BytesIO(m[1]))
    return buf.getvalue()


def _members(ticks: list[int]) -> list[tuple[str, bytes]]:
    out = []
    for t in ticks:
        out += [(f"sample{t:06d}.jpeg", _jpeg(make_image(H, W, t))),
                (f"sample{t:06d}.json", json.dumps(_record(t)).encode())]
    return out


def test_a_sample_of_only_links_is_counted_and_quarantined(tmp_path: Path) -> None:
    links = []
    for suffix, kind in (("jpeg", tarfile.SYMTYPE), ("json", tarfile.LNKTYPE)):
        info = tarfile.TarInfo(f"sample000009.{suffix}")
        info.type, info.linkname = kind, "/etc/passwd"
        links.append(info)
    fifo = tarfile.TarInfo("sample000006.png")
    fifo.type = tarfile.FIFOTYPE
    (tmp_path / _SHARD).write_bytes(_tar([*_members([0, 3, 6]), fifo, *links]))
    results = only_problems(CollectorReader(), tmp_path)
    assert sum(r.frames_seen for r in results) == 4                   # 3 samples + the one made of links
    reasons = [q["reason"] for r in results for q in r.quarantine]
    assert any("sample000009.jpeg: member is a symbolic link, not a regular file; not read" in x
               and "sample000009.json: member is a hard link" in x for x in reasons), reasons
    assert any("sample000006.png: member is a special file" in x for x in reasons), reasons


def test_an_oversized_member_is_skipped_in_the_stream_and_quarantined_by_its_limit(tmp_path: Path) -> None:
    big = ("sample000003.jpeg", b"\xff\xd8\xff" + b"\0" * (3 << 20))
    members = _members([0, 3, 6])
    members[2] = big
    data = gzip.compress(_tar(members) + b"\0" * (8 << 20), 6)       # zeros after the archive end too
    (tmp_path / _SHARD).write_bytes(data)
    limits = Limits(max_member_bytes=1 << 20)
    results = only_problems(CollectorReader(limits=limits), tmp_path, limits)
    (bad,) = [q for r in results for q in r.quarantine]
    assert "sample000003.jpeg: member is 3.0 MiB, larger than max_member_bytes (1 MiB); not read" in bad["reason"]
    assert sum(len(r.samples) for r in results) == 2


@pytest.mark.parametrize("damage, message", [
    (lambda b: b"\x1f\x8b\x08\x00" + bytes(range(256)) * 8, "unreadable after sample (start)"),
    (lambda b: gzip.compress(b)[:-200], "unreadable after sample"),
])
def test_corrupt_or_truncated_gzip_shards_are_quarantined(tmp_path: Path, damage, message: str) -> None:
    (tmp_path / _SHARD).write_bytes(damage(_tar(_members([0, 3, 6]))))
    results = only_problems(CollectorReader(), tmp_path)
    assert any(message in q["reason"] for r in results for q in r.quarantine)


@pytest.mark.parametrize("key, value, message", [
    ("semseg", [], "semseg is empty (expected H*W class ids)"),
    ("semseg", "abc", "semseg must be a flat list of integer class ids, got 'abc'"),
    ("semseg", {"a": 1}, "semseg must be a flat list of integer class ids, got a dict"),
    ("collision", "yes", "collision must be a boolean, a number or a list of numbers, got 'yes'"),
    ("collision", [["a"]], "collision must be a boolean, a number or a list of numbers, got a list"),
    ("brake", "full", "brake must be a number in [0, 1] or a boolean, got 'full'"),
])
def test_wrong_kinds_of_collector_values_are_problems(tmp_path: Path, key: str, value: object, message: str) -> None:
    samples = _drive([0, 3, 6], 0.0)
    samples[1].json_text = json.dumps({**_record(3), key: value})
    write_collector_shard(tmp_path / _SHARD, samples)
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert f"{_SHARD}:sample000003: {message}" in ep.frames[1].problems


def test_a_non_numeric_configuration_fov_quarantines_the_series(tmp_path: Path) -> None:
    write_collector_shard(tmp_path / _SHARD, _drive([0, 3], 0.0))
    (tmp_path / "Town01_configuration.json").write_text('{"fov": "wide"}')
    ep, = CollectorReader().iter_episodes(tmp_path)
    assert ep.problems == ["Town01_configuration.json: fov must be a number of degrees in (0, 180], got 'wide'"]


def test_two_folders_mapping_to_one_series_are_an_error_naming_both(tmp_path: Path) -> None:
    for nav in ("nav a", "nav-a"):
        write_collector_shard(tmp_path / nav / _SHARD, _drive([0, 3], 0.0))
    with pytest.raises(NameCollisionError, match=r"shard folders 'nav a' and 'nav-a' both map to series id "
                                                 r"'nav-a_Town01_ClearNoon_normal'"):
        CollectorReader().list_episodes(tmp_path)


def test_gzip_shards_are_streamed_not_decompressed_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", _drive([0, 3, 6, 9, 30, 33], 0.0), per_shard=6,
                           gzip_compress=True)
    reads: list[int] = []
    real = gzip.GzipFile.read

    def spy(self, size=-1):  # type: ignore[no-untyped-def]
        reads.append(size)
        return real(self, size)
    monkeypatch.setattr(gzip.GzipFile, "read", spy)
    episodes = list(CollectorReader().iter_episodes(tmp_path))
    assert len(episodes) == 2 and all(n is not None and n >= 0 for n in reads)   # never read(-1): never whole
