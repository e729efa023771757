"""Tests of datakit/verify.py (and the contract dataset factory the show/stats tests share)."""

from __future__ import annotations

import hashlib
import io
import json
import math
import tarfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datakit.cli import app
from datakit.dataset import FRAME_COLUMNS
from datakit.errors import InputNotFoundError, ShardCorruptError
from datakit.schema import CAMERAS, DATASET_SCHEMA_VERSION, JSON_MEMBER, SEG_MEMBER, F, T, sample_key
from datakit.targets import compute_targets
from datakit.verify import verify_dataset

SIZE = 32
DT = 0.1
FRONT_CAMERA = {"width": SIZE, "height": SIZE, "fov": 90.0,
                "mount": {"x": 1.3, "y": 0.0, "z": 2.3, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}}


# ---- a tiny dataset written with plain tarfile/json/pyarrow, following docs/architecture.md ------

def _measurement(frame: int, x: float, light: str | None, lead: float | None) -> dict[str, Any]:
    m: dict[str, Any] = {F.FRAME: frame, F.TIMESTAMP: frame * DT, F.LOCATION: [x, 0.0, 0.0],
                         F.ROTATION: {"roll": 0.0, "pitch": 0.0, "yaw": 0.0}, F.SPEED: 10.0,
                         F.CONTROL: {"steer": 0.0, "throttle": 0.5, "brake": 0.0}, F.COMMAND: 4,
                         F.LEAD_VEHICLE: {"distance": lead}}
    if light is not None:
        m[F.TRAFFIC_LIGHT] = {"state": light, "affects_ego": True}
    return m


def _image(seed: int, ext: str) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
    return cv2.imencode(f".{ext}", img)[1].tobytes()


def _seg(seed: int) -> bytes:
    seg = np.full((SIZE, SIZE), 7, np.uint8)
    seg[: SIZE // 2] = 13
    seg[seed % SIZE, :] = 10
    return cv2.imencode(".png", seg)[1].tobytes()


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = len(data), 0, 0o644, 0, 0, "", ""
    tar.addfile(info, io.BytesIO(data))


def build_dataset(root: Path, shard_samples: int = 3) -> Path:
    """Write a contract-conformant dataset: 2 train episodes × 4 frames, 1 val episode × 3 frames."""
    episodes = {"ep0": ("train", "Town01", "ClearNoon", 4), "ep1": ("train", "Town02", "WetSunset", 4),
                "ep2": ("val", "Town01", "ClearNoon", 3)}
    (root / "shards").mkdir(parents=True)
    samples: dict[str, list[tuple[str, str, list[tuple[str, bytes]], dict[str, Any]]]] = {"train": [], "val": []}
    for e, (ep, (split, town, weather, n)) in enumerate(episodes.items()):
        ms = [_measurement(i, 10.0 * i, ("red", "green", None)[e], (5.0, None, 35.0)[e]) for i in range(n)]
        for m, tg in zip(ms, compute_targets(ms, DT)):
            key = sample_key(ep, m[F.FRAME])
            doc = {"schema_version": DATASET_SCHEMA_VERSION, "key": key, "episode": ep, "frame": m[F.FRAME],
                   "measurement": m, "targets": tg}
            seed = 100 * e + m[F.FRAME]
            members = [(f"{cam}.jpg", _image(seed + 7 * c, "jpg")) for c, cam in enumerate(CAMERAS)]
            members += [(f"{SEG_MEMBER}.png", _seg(seed)), (JSON_MEMBER, json.dumps(doc).encode())]
            row = {"key": key, "episode": ep, "frame": m[F.FRAME], "split": split, "town": town,
                   "weather": weather, "command": m[F.COMMAND], "branch": tg[T.BRANCH], "speed": tg[T.SPEED],
                   "light": tg.get(T.LIGHT), "lead_class": tg.get(T.LEAD_CLASS)}
            samples[split].append((key, ep, members, row))
    shards, rows = [], []
    for split, items in samples.items():
        for s in range(math.ceil(len(items) / shard_samples)):
            chunk = items[s * shard_samples:(s + 1) * shard_samples]
            rel = f"shards/{split}-{s:06d}.tar"
            with tarfile.open(root / rel, "w", format=tarfile.USTAR_FORMAT) as tar:
                for key, _, members, _ in chunk:
                    for suffix, data in members:
                        _add(tar, f"{key}.{suffix}", data)
            with tarfile.open(root / rel) as tar:   # offsets of the member data, read back
                offsets: dict[str, dict[str, list[int]]] = {}
                for info in tar:
                    k, _, suffix = info.name.partition(".")
                    offsets.setdefault(k, {})[suffix] = [info.offset_data, info.size]
            side = rel.removesuffix(".tar") + ".offsets.json"
            (root / side).write_text(json.dumps({"shard": Path(rel).name, "samples": [
                {"key": k, "members": v} for k, v in offsets.items()]}))
            data = (root / rel).read_bytes()
            shards.append({"path": rel, "split": split, "samples": len(chunk), "bytes": len(data),
                           "sha256": hashlib.sha256(data).hexdigest(),
                           "episodes": list(dict.fromkeys(ep for _, ep, _, _ in chunk)), "offsets": side})
            rows += [{**row, "shard": rel, "position": p} for p, (_, _, _, row) in enumerate(chunk)]
    total = len(rows)
    index = {"schema_version": DATASET_SCHEMA_VERSION, "config": {}, "frames_seen": total + 1,
             "frames_ingested": total, "frames_quarantined": 1,
             "episodes": {ep: {"split": sp, "town": t, "weather": w, "frames": n, "cameras": {CAMERAS[0]: FRONT_CAMERA}}
                          for ep, (sp, t, w, n) in episodes.items()},
             "splits": {sp: {"episodes": sorted(ep for ep, v in episodes.items() if v[0] == sp),
                             "frames": sum(1 for r in rows if r["split"] == sp)} for sp in samples},
             "shards": shards}
    (root / "index.json").write_text(json.dumps(index, indent=1))
    types = {"frame": pa.int64(), "command": pa.int64(), "branch": pa.int64(), "speed": pa.float64(),
             "light": pa.int64(), "lead_class": pa.int64(), "position": pa.int64()}
    table = pa.table({c: pa.array([r[c] for r in rows], type=types.get(c, pa.string())) for c in FRAME_COLUMNS})
    pq.write_table(table, root / "frames.parquet")
    return root


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return build_dataset(tmp_path / "ds")


def _index(root: Path) -> dict[str, Any]:
    return json.loads((root / "index.json").read_text())


# ---- tests --------------------------------------------------------------------------------------

def test_clean_dataset_passes(dataset: Path) -> None:
    report = verify_dataset(dataset)
    assert report.ok, report.problems
    assert report.shards_checked == 4          # train: 8 samples / 3 per shard → 3 shards; val: 3 → 1
    assert report.samples_read == 11
    assert report.images_decoded == 11 * 5
    assert report.summary().endswith("OK")


def test_flipped_byte_names_the_shard(dataset: Path) -> None:
    shard = dataset / "shards/train-000001.tar"
    data = bytearray(shard.read_bytes())
    side = json.loads((dataset / "shards/train-000001.offsets.json").read_text())
    offset, _ = side["samples"][0]["members"][JSON_MEMBER]
    data[offset] ^= 0xFF                       # the first byte of the JSON: '{' becomes garbage
    shard.write_bytes(bytes(data))
    report = verify_dataset(dataset)
    assert not report.ok
    assert report.bad_shards == ["shards/train-000001.tar"]
    messages = [str(p) for p in report.problems]
    assert any("shards/train-000001.tar: sha256 is" in m for m in messages)
    assert any("JSON does not parse" in m for m in messages)


def test_truncated_and_missing_shards_are_all_reported(dataset: Path) -> None:
    trunc = dataset / "shards/train-000000.tar"
    trunc.write_bytes(trunc.read_bytes()[:1500])
    (dataset / "shards/val-000000.tar").unlink()
    report = verify_dataset(dataset)
    assert report.bad_shards == ["shards/train-000000.tar", "shards/val-000000.tar"]
    messages = [str(p) for p in report.problems]
    assert any(m.startswith("shards/train-000000.tar: unreadable tar") and "truncated" in m for m in messages)
    assert "shards/train-000000.tar: size is 1,500 bytes" in "\n".join(messages)
    assert "shards/val-000000.tar: shard file missing" in messages
    with pytest.raises(ShardCorruptError, match="train-000000.tar"):
        report.raise_if_failed()


def test_undecodable_image_with_consistent_hash(dataset: Path) -> None:
    rel = "shards/val-000000.tar"
    shard = dataset / rel
    data = bytearray(shard.read_bytes())
    side = json.loads((dataset / "shards/val-000000.offsets.json").read_text())
    offset, size = side["samples"][1]["members"]["rgb_left.jpg"]
    data[offset:offset + size] = b"\0" * size   # same size, no longer a JPEG
    shard.write_bytes(bytes(data))
    index = _index(dataset)
    entry = next(e for e in index["shards"] if e["path"] == rel)
    entry["sha256"] = hashlib.sha256(bytes(data)).hexdigest()   # hash matches: only decoding can tell
    (dataset / "index.json").write_text(json.dumps(index))
    report = verify_dataset(dataset)
    assert [str(p) for p in report.problems] == [f"{rel}: ep2_000001.rgb_left.jpg: image does not decode ({size} bytes)"]


def test_count_sidecar_and_stray_problems(dataset: Path) -> None:
    index = _index(dataset)
    index["shards"][0]["samples"] = 7
    (dataset / "index.json").write_text(json.dumps(index))
    (dataset / "shards/train-000002.offsets.json").unlink()
    (dataset / "shards/extra-000000.tar").write_bytes(b"\0" * 1024)
    (dataset / "shards/train-000009.tar.partial").write_bytes(b"")
    report = verify_dataset(dataset)
    messages = [str(p) for p in report.problems]
    assert "shards/train-000000.tar: holds 3 samples, index.json says 7" in messages
    assert "shards/train-000002.tar: offsets sidecar train-000002.offsets.json missing" in messages
    assert "shards/extra-000000.tar: shard on disk is not listed in index.json" in messages
    assert "index.json: frames_ingested is 11 but the shards list 15 samples" in messages
    assert any("train-000009.tar.partial" in w for w in report.warnings)


def test_frames_parquet_pointing_elsewhere(dataset: Path) -> None:
    table = pq.read_table(dataset / "frames.parquet")
    positions = table.column("position").to_pylist()
    positions[0], positions[1] = positions[1], positions[0]
    table = table.set_column(table.schema.get_field_index("position"), "position", pa.array(positions, pa.int64()))
    pq.write_table(table, dataset / "frames.parquet")
    report = verify_dataset(dataset)
    assert [str(p) for p in report.problems] == [
        "shards/train-000000.tar: 2 frames.parquet row(s) point at a shard/position that does not hold their key"]


def test_parallel_equals_serial(dataset: Path) -> None:
    (dataset / "shards/val-000001.tar").write_bytes(b"garbage")
    serial, parallel = verify_dataset(dataset), verify_dataset(dataset, workers=2)
    assert serial.problems == parallel.problems and serial.samples_read == parallel.samples_read


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(InputNotFoundError, match="no index.json"):
        verify_dataset(tmp_path)


def test_cli_exit_codes(dataset: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    ok = runner.invoke(app, ["verify", str(dataset)])
    assert ok.exit_code == 0, ok.output
    assert "checked 4 shards, 11 samples, 55 images" in ok.output and "OK" in ok.output
    as_json = runner.invoke(app, ["verify", str(dataset), "--json"])
    assert json.loads(as_json.stdout)["ok"] is True
    (dataset / "shards/train-000001.tar").unlink()
    bad = runner.invoke(app, ["verify", str(dataset)])
    assert bad.exit_code == 1
    assert "corrupt: shards/train-000001.tar: shard file missing" in bad.output
    assert "1 shard(s): shards/train-000001.tar" in bad.output
    empty = tmp_path / "empty"
    empty.mkdir()
    missing = runner.invoke(app, ["verify", str(empty)])
    assert missing.exit_code == 1
    assert missing.output.strip().startswith("error:") and "no index.json" in missing.output
    assert "Traceback" not in missing.output


# ---- against the real ingest output -------------------------------------------------------------

def write_raw_native(root: Path, episodes: int = 2, frames: int = 6) -> Path:
    """A tiny raw-log root in the native layout (docs/raw-log-format.md), written by hand."""
    geo = {"lat": 48.0, "lon": 11.0, "alt": 0.0}
    for e in range(episodes):
        ep = root / f"ep{e:02d}"
        for d in (*CAMERAS, SEG_MEMBER, "measurements"):
            (ep / d).mkdir(parents=True)
        meta = {"schema_version": "1.0", "episode_id": ep.name, "town": f"Town0{e + 1}", "weather": "ClearNoon",
                "dt": DT, "geo_reference": geo, "collector": {"name": "test", "version": "0"},
                "cameras": {cam: {**FRONT_CAMERA, "mount": {**FRONT_CAMERA["mount"], "yaw": yaw}}
                            for cam, yaw in zip(CAMERAS, (0.0, 60.0, -60.0, 180.0))}}
        (ep / "episode.json").write_text(json.dumps(meta))
        for i in range(frames):
            x = 10.0 * i * DT * 10
            lat = geo["lat"]
            lon = geo["lon"] + x / (6378137.0 * math.cos(math.radians(lat))) * 180.0 / math.pi
            m = _measurement(i, x, "green", 25.0)
            m[F.IMU] = {"accelerometer": [0.0, 0.0, 9.81], "gyroscope": [0.0, 0.0, 0.0], "compass": math.pi / 2}
            m[F.GNSS] = {"lat": lat, "lon": lon, "alt": 0.0}
            (ep / "measurements" / f"{i:06d}.json").write_text(json.dumps(m))
            for c, cam in enumerate(CAMERAS):
                (ep / cam / f"{i:06d}.jpg").write_bytes(_image(100 * e + 10 * i + c, "jpg"))
            (ep / SEG_MEMBER / f"{i:06d}.png").write_bytes(_seg(i))
    return root


def test_verify_real_ingest_output(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest

    raw = write_raw_native(tmp_path / "raw")
    out = tmp_path / "ds"
    ingest(IngestConfig(raw=raw, out=out, shard_samples=4, val_fraction=0.5, fsync=False))
    report = verify_dataset(out)
    assert report.ok, [str(p) for p in report.problems]
    assert report.samples_read == 12 and report.images_decoded == 12 * 5
    index = _index(out)
    rel = index["shards"][0]["path"]
    data = bytearray((out / rel).read_bytes())
    data[len(data) // 2] ^= 0x01
    (out / rel).write_bytes(bytes(data))
    assert verify_dataset(out).bad_shards == [rel]


def test_synth_ingest_verify_round_trip(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest
    from datakit.synth import SynthConfig, synthesize

    synthesize(SynthConfig(out=tmp_path / "raw", episodes=2, frames=15, size=32, seed=3))
    out = tmp_path / "ds"
    ingest(IngestConfig(raw=tmp_path / "raw", out=out, shard_samples=8, val_fraction=0.5, fsync=False))
    report = verify_dataset(out, workers=2)
    assert report.ok, [str(p) for p in report.problems]
    assert report.samples_read == _index(out)["frames_ingested"] == 30
    victim = _index(out)["shards"][-1]["path"]
    (out / victim).write_bytes((out / victim).read_bytes()[:-1024])   # drop the end-of-archive blocks
    bad = verify_dataset(out)
    assert bad.bad_shards == [victim]
    assert any("size is" in p.message for p in bad.problems)
