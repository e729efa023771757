"""Tests of datakit/verify.py against a hand-written contract dataset and against real ingest output."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datakit.errors import ConfigError, InputNotFoundError, ShardCorruptError
from datakit.schema import JSON_MEMBER
from datakit.store.verify import verify_dataset
from pipelines.cli import app
from tests.datakit.factories import write_native_root, write_processed_dataset


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_processed_dataset(tmp_path / "ds")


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


def _damage_member_keeping_hash(dataset: Path, rel: str, sample: int, member: str,
                                damage: Callable[[bytes], bytes]) -> int:
    """Replace one member's bytes in place (same size) and re-hash the shard, so only decoding can tell."""
    shard = dataset / rel
    data = bytearray(shard.read_bytes())
    side = json.loads(shard.with_suffix(".offsets.json").read_text())
    offset, size = side["samples"][sample]["members"][member]
    data[offset:offset + size] = damage(bytes(data[offset:offset + size]))
    assert len(data) == shard.stat().st_size
    shard.write_bytes(bytes(data))
    index = _index(dataset)
    next(e for e in index["shards"] if e["path"] == rel)["sha256"] = hashlib.sha256(bytes(data)).hexdigest()
    (dataset / "index.json").write_text(json.dumps(index))
    return size


def test_undecodable_image_with_consistent_hash(dataset: Path) -> None:
    rel = "shards/val-000000.tar"
    _damage_member_keeping_hash(dataset, rel, 1, "rgb_left.jpg", lambda b: b"\0" * len(b))  # no longer a JPEG
    report = verify_dataset(dataset)
    assert [str(p) for p in report.problems] == [
        f"{rel}: ep2_000001.rgb_left.jpg: is not a JPEG file (starts with {'00' * 8})"]


def test_truncated_image_with_consistent_hash(dataset: Path) -> None:
    """OpenCV decodes a truncated JPEG partially without error: verify must still name it (the ingest check)."""
    rel = "shards/val-000000.tar"
    size = _damage_member_keeping_hash(dataset, rel, 0, "rgb_front.jpg", lambda b: b[:-2] + b"\0\1")  # no FFD9
    report = verify_dataset(dataset)
    assert [str(p) for p in report.problems] == [
        f"{rel}: ep2_000000.rgb_front.jpg: truncated JPEG: no end-of-image marker FFD9 ({size} bytes)"]
    assert report.images_decoded == 11 * 5 - 1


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


def test_not_a_dataset_and_bad_workers(tmp_path: Path, dataset: Path) -> None:
    with pytest.raises(InputNotFoundError, match="no index.json"):
        verify_dataset(tmp_path)
    with pytest.raises(ConfigError, match="--workers: expected an integer in 1..256, got 0"):
        verify_dataset(dataset, workers=0)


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

def test_verify_real_ingest_output(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest

    raw = write_native_root(tmp_path / "raw", 2, 6)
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


def test_malformed_sidecar_is_named(dataset: Path) -> None:
    (dataset / "shards/train-000001.offsets.json").write_text('{"samples": 3}')
    messages = [str(p) for p in verify_dataset(dataset).problems]
    assert ("shards/train-000001.tar: offsets sidecar train-000001.offsets.json malformed "
            "('samples' is not a list)") in messages


# ---- what an edited dataset hides --------------------------------------------------------

def test_nan_counts_are_refused_naming_the_field(dataset: Path) -> None:
    from datakit.errors import IndexMismatchError

    text = (dataset / "index.json").read_text().replace('"frames_seen": ', '"frames_seen": NaN, "was": ', 1)
    (dataset / "index.json").write_text(text)
    with pytest.raises(IndexMismatchError, match="index.json: frames_seen must be an integer >= 0, got a number nan"):
        verify_dataset(dataset)


def test_edited_per_episode_counts_are_noticed(dataset: Path) -> None:
    index = _index(dataset)
    first = next(iter(index["episodes"]))
    index["episodes"][first]["frames_ingested"] -= 1
    (dataset / "index.json").write_text(json.dumps(index))
    messages = [p.message for p in verify_dataset(dataset).problems]
    assert any(m.startswith("index.json: the episodes' frames_ingested add up to") for m in messages), messages
    assert any(f"episode {first} lists" in m and "frames.parquet has" in m for m in messages), messages


def test_garbage_quarantine_and_stats_are_noticed(dataset: Path) -> None:
    (dataset / "quarantine.jsonl").write_text('{"episode": "ep_0001", "frame": "x", "reason": "r", "problems": []}\n')
    (dataset / "stats.json").write_text('{"frames": 11, "fields": {"speed": {"count": 3, "mean": NaN, '
                                        '"std": 0, "min": 0, "max": 0}}}')
    messages = [p.message for p in verify_dataset(dataset).problems]
    assert "quarantine.jsonl:1: frame must be an integer >= 0 or null, got 'x'" in messages
    assert any("stats.json: fields['speed'] must hold count (integer) and finite mean/std/min/max" in m
               for m in messages), messages


def test_quarantine_that_does_not_account_for_the_quarantined_frames(dataset: Path) -> None:
    (dataset / "quarantine.jsonl").write_text("")
    messages = [p.message for p in verify_dataset(dataset).problems]
    assert "quarantine.jsonl accounts for 0 quarantined frame(s), index.json frames_quarantined is 1" in messages
