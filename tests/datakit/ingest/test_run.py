"""Tests of datakit.ingest and the `datakit ingest` command, on tiny factory episodes."""

from __future__ import annotations

import json
import os
import shutil
import tarfile
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import webdataset as wds
from typer.testing import CliRunner

from datakit.errors import (
    ConfigError,
    InputNotFoundError,
    OutputNotWritableError,
    StrictModeError,
    WorkerCrashError,
)
from datakit.ingest import IngestConfig, ingest, parse_bytes
from datakit.ingest.targets import TargetsConfig, compute_targets
from datakit.schema import CAMERAS, DATASET_SCHEMA_VERSION, SEG_MEMBER, sample_key
from datakit.store.index import JOURNAL_FILE, load_index
from datakit.store.shards import PARTIAL_SUFFIX, ShardFile
from pipelines.cli import app
from tests.datakit.factories import CORRUPTIONS, corrupt_frame, write_native_episode

SIZE = 16          # px
FRAMES = 12        # per episode
EPISODES = ("ep_a", "ep_b", "ep_c", "ep_d")


def _raw(root: Path, **kw: Any) -> Path:
    for i, e in enumerate(EPISODES):
        write_native_episode(root, e, frames=FRAMES, size=SIZE, seed=i,
                             town="Town01" if i % 2 == 0 else "Town02", **kw)
    return root


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four clean episodes (towns alternate) plus one quarantined frame in the middle of ep_b."""
    root = _raw(tmp_path_factory.mktemp("raw"))
    corrupt_frame(root / "ep_b", 5, "truncated_jpg")
    return root


def _cfg(raw: Path, out: Path, **kw: Any) -> IngestConfig:
    kw.setdefault("shard_samples", 5)
    kw.setdefault("val_fraction", 0.25)
    kw.setdefault("fsync", False)
    return IngestConfig(raw=raw, out=out, **kw)


def _files(out: Path) -> dict[str, bytes]:
    """Every output file (relative path → bytes)."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _tar_samples(out: Path) -> dict[str, dict[str, bytes]]:
    """All samples, read back with plain tarfile, key → {suffix: bytes}."""
    samples: dict[str, dict[str, bytes]] = {}
    for entry in load_index(out)["shards"]:
        with tarfile.open(out / entry["path"]) as tar:
            for m in tar:
                key, _, suffix = m.name.partition(".")
                samples.setdefault(key, {})[suffix] = tar.extractfile(m).read()
    return samples


# ---- round trip -----------------------------------------------------------------------------------

def test_round_trip_exact_bytes_and_values(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    summary = ingest(_cfg(raw, out))
    index = load_index(out)
    n = len(EPISODES) * FRAMES
    assert (summary.frames_seen, summary.frames_ingested, summary.frames_quarantined) == (n, n - 1, 1)
    assert index["frames_seen"] == index["frames_ingested"] + index["frames_quarantined"] == n
    assert index["schema_version"] == DATASET_SCHEMA_VERSION
    assert sum(s["samples"] for s in index["shards"]) == n - 1

    samples = _tar_samples(out)
    assert sample_key("ep_b", 5) not in samples and len(samples) == n - 1
    for e in EPISODES:
        folder = raw / e
        valid = [i for i in range(FRAMES) if not (e == "ep_b" and i == 5)]
        measurements = [json.loads((folder / "measurements" / f"{i:06d}.json").read_text()) for i in valid]
        expected_targets = compute_targets(measurements, 0.1, TargetsConfig(),
                                           json.loads((folder / "episode.json").read_text())["geo_reference"])
        for i, m, tgt in zip(valid, measurements, expected_targets):
            key = sample_key(e, i)
            s = samples[key]
            assert list(s) == [f"{c}.jpg" for c in CAMERAS] + [f"{SEG_MEMBER}.png", "json"]
            for c in CAMERAS:
                assert s[f"{c}.jpg"] == (folder / c / f"{i:06d}.jpg").read_bytes()
            assert s[f"{SEG_MEMBER}.png"] == (folder / SEG_MEMBER / f"{i:06d}.png").read_bytes()
            doc = json.loads(s["json"])
            assert doc == {"schema_version": DATASET_SCHEMA_VERSION, "key": key, "episode": e, "frame": i,
                           "measurement": m, "targets": json.loads(json.dumps(tgt))}

    # plain webdataset sees the same samples, in index order
    urls = [str(out / s["path"]) for s in index["shards"]]
    wds_samples = {s["__key__"]: s for s in wds.WebDataset(urls, shardshuffle=False)}
    assert set(wds_samples) == set(samples)
    for key, s in samples.items():
        assert all(wds_samples[key][k] == v for k, v in s.items())

    # frames.parquet agrees with the shards (shard + position) and the index
    frames = pq.read_table(out / "frames.parquet").to_pylist()
    assert len(frames) == n - 1
    for row in frames:
        with ShardFile(out / row["shard"]) as r:
            assert r.keys[row["position"]] == row["key"]
        assert row["split"] == index["episodes"][row["episode"]]["split"]
        assert row["branch"] == json.loads(samples[row["key"]]["json"])["targets"]["branch"]
    assert index["episodes"]["ep_b"]["frames_quarantined"] == 1

    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames"] == n - 1
    speeds = [json.loads(samples[k]["json"])["measurement"]["speed"] for k in samples]
    assert stats["fields"]["speed"]["min"] == min(speeds) and stats["fields"]["speed"]["max"] == max(speeds)
    assert sum(stats["histograms"]["branch"].values()) == n - 1
    assert not (out / JOURNAL_FILE).exists() and not list(out.rglob("*" + PARTIAL_SUFFIX))


# ---- quarantine -----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_each_corruption_is_quarantined_with_reason(tmp_path: Path, kind: str) -> None:
    folder = write_native_episode(tmp_path / "raw", "ep", frames=8, size=SIZE)
    expected = corrupt_frame(folder, 3, kind)
    out = tmp_path / "ds"
    summary = ingest(_cfg(tmp_path / "raw", out, val_fraction=0.0))
    records = [json.loads(line) for line in (out / "quarantine.jsonl").read_text().splitlines()]
    assert [(r["episode"], r["frame"]) for r in records] == [("ep", 3)]
    assert expected in records[0]["reason"] and records[0]["file"].startswith("ep/")
    assert all(expected in r for r in records[0]["problems"][:1])
    keys = set(_tar_samples(out))
    assert keys == {sample_key("ep", i) for i in range(8) if i != 3}   # every clean frame kept
    assert (summary.frames_seen, summary.frames_ingested, summary.frames_quarantined) == (8, 7, 1)


def test_unusable_episode_is_quarantined_whole(tmp_path: Path) -> None:
    root = tmp_path / "raw"
    write_native_episode(root, "good", frames=6, size=SIZE)
    (write_native_episode(root, "nometa", frames=4, size=SIZE) / "episode.json").unlink()
    out = tmp_path / "ds"
    summary = ingest(_cfg(root, out, val_fraction=0.0))
    (record,) = [json.loads(line) for line in (out / "quarantine.jsonl").read_text().splitlines()]
    assert record["episode"] == "nometa" and record["frame"] is None and record["frames"] == 4
    assert record["file"] == "nometa"      # root-relative, like the file of frame records
    assert "episode.json: missing" in record["reason"]
    assert (summary.frames_seen, summary.frames_ingested, summary.frames_quarantined) == (10, 6, 4)
    assert summary.episodes_quarantined == 1
    index = load_index(out)
    assert index["episodes"]["nometa"]["quarantined"] == record["reason"]
    assert index["frames_seen"] == index["frames_ingested"] + index["frames_quarantined"]


def test_strict_fails_after_writing_quarantine(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    with pytest.raises(StrictModeError, match=r"--strict: 1 frame\(s\) quarantined \(0 whole episode\(s\)\)"):
        ingest(_cfg(raw, out, strict=True))
    assert "ep_b/rgb_front/000005.jpg" in (out / "quarantine.jsonl").read_text()
    clean = _raw(tmp_path / "clean")
    assert ingest(_cfg(clean, tmp_path / "ok", strict=True)).frames_quarantined == 0


# ---- determinism, resume --------------------------------------------------------------------------

@pytest.mark.parametrize("shards", [{}, {"shard_samples": 7}, {"shard_samples": 1000, "shard_bytes": 40_000}])
def test_byte_identical_across_workers(raw: Path, tmp_path: Path, shards: dict[str, Any]) -> None:
    ingest(_cfg(raw, tmp_path / "w1", workers=1, **shards))
    ingest(_cfg(raw, tmp_path / "w2", workers=2, prefetch=1, **shards))
    a, b = _files(tmp_path / "w1"), _files(tmp_path / "w2")
    a.pop("config.json"), b.pop("config.json")   # records the worker count; nothing else may differ
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert len([k for k in a if k.endswith(".tar")]) > (2 if shards else 1)


class _Kill(Exception):
    pass


def _interrupt_after(shards: int):
    seen = []

    def on_shard(info: Any) -> None:
        seen.append(info)
        if len(seen) == shards:
            raise _Kill(f"killed after {shards} shards")
    return on_shard


@pytest.mark.parametrize("after", [1, 3, 6])
def test_resume_after_interruption_equals_uninterrupted(raw: Path, tmp_path: Path, after: int) -> None:
    ref = tmp_path / "ref"
    ingest(_cfg(raw, ref))
    out = tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out), on_shard=_interrupt_after(after))
    assert (out / JOURNAL_FILE).exists() and not (out / "index.json").exists()
    with pytest.raises(OutputNotWritableError, match="already holds an unfinished ingest run; pass --resume"):
        ingest(_cfg(raw, out))
    summary = ingest(_cfg(raw, out, resume=True))
    assert summary.resumed_from is not None
    if after == 6:   # by then whole episodes lie in complete shards: they are not redone
        assert summary.resumed_from >= 2
    assert _files(out) == _files(ref)


def test_resume_cleans_leftovers_of_a_kill(raw: Path, tmp_path: Path) -> None:
    ref = tmp_path / "ref"
    ingest(_cfg(raw, ref))
    out = tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out), on_shard=_interrupt_after(2))
    shards = out / "shards"
    # what a SIGKILL can leave: a half-written temp shard and a renamed shard the journal never saw
    # finish (each opened in the journal before its first byte, as a real run does), and a journal
    # line cut in the middle
    with open(out / JOURNAL_FILE, "a") as f:
        f.write('{"kind": "open", "path": "shards/train-000002.tar"}\n'
                '{"kind": "open", "path": "shards/train-000009.tar"}\n{"kind": "episode", "episo')
    (shards / f"train-000009.tar{PARTIAL_SUFFIX}").write_bytes(b"\0" * 700)
    shutil.copy(ref / "shards" / "train-000002.tar", shards / "train-000002.tar")
    # and a complete shard damaged since (same size, one byte flipped): redone, not trusted
    damaged = shards / "train-000000.tar"
    data = bytearray(damaged.read_bytes())
    data[600] ^= 0xFF
    damaged.write_bytes(bytes(data))
    ingest(_cfg(raw, out, resume=True))
    assert _files(out) == _files(ref)


def test_resume_refuses_other_options_and_is_noop_when_complete(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out), on_shard=_interrupt_after(1))
    with pytest.raises(ConfigError, match="options differ from the interrupted run \\(shard_samples\\)"):
        ingest(_cfg(raw, out, resume=True, shard_samples=7))
    ingest(_cfg(raw, out, resume=True))
    before = _files(out)
    again = ingest(_cfg(raw, out, resume=True))
    assert again.frames_ingested == len(EPISODES) * FRAMES - 1 and _files(out) == before


def test_overwrite_replaces_existing_dataset(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, shard_samples=3))
    with pytest.raises(OutputNotWritableError, match="already holds a dataset; pass --resume .* or --overwrite"):
        ingest(_cfg(raw, out))
    ingest(_cfg(raw, out, overwrite=True))
    ref = tmp_path / "ref"
    ingest(_cfg(raw, ref))
    assert _files(out) == _files(ref)


# ---- shards and splits ----------------------------------------------------------------------------

def test_shard_limits(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, shard_samples=1000, shard_bytes=parse_bytes("20K"), val_fraction=0.0))
    shards = load_index(out)["shards"]
    assert len(shards) > 1
    for s in shards:
        # a new shard starts before a sample that would cross the limit (+1 KiB end blocks)
        assert s["bytes"] <= 20 * 1024 + 1024 and s["bytes"] == (out / s["path"]).stat().st_size
    assert [s["path"] for s in shards] == [f"shards/train-{i:06d}.tar" for i in range(len(shards))]
    ingest(_cfg(raw, tmp_path / "n", shard_samples=4, val_fraction=0.0))
    assert [s["samples"] for s in load_index(tmp_path / "n")["shards"]] == [4] * 11 + [3]


def _split_of_samples(out: Path) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for s in load_index(out)["shards"]:
        with ShardFile(out / s["path"]) as r:
            found.setdefault(s["split"], set()).update(k.rpartition("_")[0] for k in r.keys)
    return found


def test_split_by_fraction_keeps_episodes_whole(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    summary = ingest(_cfg(raw, out, val_fraction=0.5, split_seed=3))
    found = _split_of_samples(out)
    assert len(found["val"]) == 2 and len(found["train"]) == 2 and not found["val"] & found["train"]
    assert summary.splits["val"]["episodes"] == 2
    ingest(_cfg(raw, tmp_path / "again", val_fraction=0.5, split_seed=3))
    assert _split_of_samples(tmp_path / "again") == found


def test_split_by_town_holds_out_town(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    summary = ingest(_cfg(raw, out, split_by="town", holdout=("Town02",)))
    assert _split_of_samples(out) == {"train": {"ep_a", "ep_c"}, "val": {"ep_b", "ep_d"}}
    assert summary.splits == {"train": {"episodes": 2, "frames": 24}, "val": {"episodes": 2, "frames": 23}}
    assert not summary.warnings
    typo = ingest(_cfg(raw, tmp_path / "typo", split_by="town", holdout="Town2"))
    assert typo.warnings == ["--holdout 'Town2' matched no episode's town (found: Town01, Town02)"]


def test_time_waypoints_option_reaches_targets(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, targets=TargetsConfig(mode="time")))
    assert load_index(out)["config"]["targets"]["mode"] == "time"
    folder = raw / "ep_a"
    ms = [json.loads((folder / "measurements" / f"{i:06d}.json").read_text()) for i in range(FRAMES)]
    expected = compute_targets(ms, 0.1, TargetsConfig(mode="time"), {"lat": 49.0, "lon": 8.0, "alt": 0.0})
    doc = json.loads(_tar_samples(out)[sample_key("ep_a", 0)]["json"])
    assert doc["targets"]["waypoints"] == expected[0]["waypoints"]


@pytest.mark.parametrize("kw, message", [
    ({"workers": 0}, "--workers: expected an integer in 1..256, got 0"),
    ({"val_fraction": 1.0}, r"--val-fraction: expected a number in \[0, 1\), got 1.0"),
    ({"split_by": "town"}, "split_by='town' needs holdout values"),
    ({"holdout": ("Town01",)}, "holdout needs split_by"),
    ({"split_by": "map", "holdout": ("x",)}, "split_by must be one of town, weather, got 'map'"),
    ({"format": "nope"}, "format must be one of .*native.*, got 'nope'"),
    ({"resume": True, "overwrite": True}, "resume and overwrite exclude each other"),
])
def test_config_errors_name_the_option(tmp_path: Path, kw: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        IngestConfig(raw=tmp_path, out=tmp_path / "o", **kw)


@pytest.mark.parametrize("text", ["inf", "nan", "0", "-5M", "", "12X"])
def test_parse_bytes_refuses_non_sizes(text: str) -> None:
    with pytest.raises(ConfigError, match=f"shard_bytes must be a positive size like 512M, 1G or 300000, got '{text}'"):
        parse_bytes(text)


def test_parse_bytes_units() -> None:
    assert (parse_bytes("300K"), parse_bytes("1.5M"), parse_bytes("2GiB"), parse_bytes(4096)) == \
        (300 * 2**10, 3 * 2**19, 2 * 2**30, 4096)


def test_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputNotFoundError, match="raw-log folder does not exist"):
        ingest(_cfg(tmp_path / "missing", tmp_path / "o"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputNotFoundError, match="no episodes found for format 'native'"):
        ingest(_cfg(tmp_path / "empty", tmp_path / "o"))


# ---- CLI ----------------------------------------------------------------------------------------

runner = CliRunner()


def test_cli_success_prints_summary(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    result = runner.invoke(app, ["ingest", str(raw), "--out", str(out), "--shard-samples", "5",
                                 "--no-progress", "-j", "2"])
    assert result.exit_code == 0, result.output
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("ingested 47 frames, quarantined 1 (see ") and "seen 48 = 47 + 1" in last
    assert (out / "index.json").exists()


@pytest.mark.parametrize("case, message", [
    ("missing", "raw-log folder does not exist"),
    ("empty", "no episodes found"),
    ("out_is_file", "exists and is not a directory"),
    ("bad_bytes", "shard_bytes must be a positive size like 512M"),
    ("strict", "--strict: 1 frame(s) quarantined"),
    ("exists", "already holds a dataset; pass --resume to continue it or --overwrite to replace it"),
])
def test_cli_errors_are_one_line(raw: Path, tmp_path: Path, case: str, message: str) -> None:
    src, out, extra = str(raw), tmp_path / "ds", []
    if case == "missing":
        src = str(tmp_path / "nope")
    elif case == "empty":
        (tmp_path / "empty").mkdir()
        src = str(tmp_path / "empty")
    elif case == "out_is_file":
        out.write_text("x")
    elif case == "bad_bytes":
        extra = ["--shard-bytes", "lots"]
    elif case == "strict":
        extra = ["--strict"]
    elif case == "exists":
        ingest(_cfg(raw, out))
    result = runner.invoke(app, ["ingest", src, "--out", str(out), "--no-progress", *extra])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.stderr


# ---- the synthetic town ---------------------------------------------------------------------------

def test_synth_round_trip_and_verify(tmp_path: Path) -> None:
    from datakit.store.verify import verify_dataset
    from datakit.synth import SynthConfig, synthesize

    raw = tmp_path / "raw"
    synthesize(SynthConfig(out=raw, episodes=2, frames=8, size=64, seed=1))
    out = tmp_path / "ds"
    summary = ingest(_cfg(raw, out, val_fraction=0.5))
    assert summary.frames_ingested == summary.frames_seen == 16   # the town logs clean frames
    samples = _tar_samples(out)
    for key, s in samples.items():
        episode, frame = key.rsplit("_", 1)
        folder = raw / episode
        for c in CAMERAS:
            assert s[f"{c}.jpg"] == (folder / c / f"{frame}.jpg").read_bytes()
        doc = json.loads(s["json"])
        assert doc["measurement"] == json.loads((folder / "measurements" / f"{frame}.json").read_text())
    assert verify_dataset(out).ok


def test_sample_json_matches_its_json_schema(raw: Path, tmp_path: Path) -> None:
    import jsonschema
    from referencing import Registry, Resource

    from datakit.schema import load_json_schema

    schemas = [load_json_schema(n) for n in ("measurement", "episode", "sample")]
    registry = Registry().with_resources([(s["$id"], Resource.from_contents(s)) for s in schemas])
    sample_schema = schemas[2]
    validator = jsonschema.validators.validator_for(sample_schema)(sample_schema, registry=registry)
    out = tmp_path / "ds"
    ingest(_cfg(raw, out))
    for key, s in _tar_samples(out).items():
        errors = [e.message for e in validator.iter_errors(json.loads(s["json"]))]
        assert not errors, (key, errors[:3])


def test_absent_sensor_is_reported_not_fabricated(tmp_path: Path) -> None:
    write_native_episode(tmp_path / "raw", "noseg", frames=4, size=SIZE, seg=False)
    out = tmp_path / "ds"
    ingest(_cfg(tmp_path / "raw", out, val_fraction=0.0))
    assert load_index(out)["episodes"]["noseg"]["missing"] == [SEG_MEMBER]
    assert all(list(s) == [f"{c}.jpg" for c in CAMERAS] + ["json"] for s in _tar_samples(out).values())


def test_auto_format_resolves_to_native(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, format="auto"))
    assert load_index(out)["config"]["format"] == "native"
    ref = tmp_path / "ref"
    ingest(_cfg(raw, ref, format="native"))
    assert _tar_samples(out) == _tar_samples(ref)


def _die(episode: str) -> None:   # stands in for datakit.ingest.episode._work in a forked worker
    os._exit(3)


def test_dead_worker_is_an_error_and_resumable(raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import datakit.ingest.episode as ingest_module

    out = tmp_path / "ds"
    with monkeypatch.context() as m:
        m.setattr(ingest_module, "_work", _die)
        with pytest.raises(WorkerCrashError, match="a worker process died while reading episode 'ep_a'.*--resume"):
            ingest(_cfg(raw, out, workers=2))
    ingest(_cfg(raw, out, workers=2, resume=True))
    ref = tmp_path / "ref"
    ingest(_cfg(raw, ref, workers=2))
    assert _files(out) == _files(ref)


# ---- hostile conditions of a run ------------------------------------------------

def test_resume_refuses_raw_input_that_changed_naming_the_episodes(tmp_path: Path) -> None:
    raw = _raw(tmp_path / "raw")
    out = tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out, val_fraction=0.0), on_shard=_interrupt_after(6))
    kept = [json.loads(x)["episode"] for x in (out / JOURNAL_FILE).read_text().splitlines()
            if json.loads(x)["kind"] == "episode"]
    assert kept[:2] == ["ep_a", "ep_b"]
    m = raw / "ep_a" / "measurements" / "000003.json"                   # a value changed, same size
    record = json.loads(m.read_text())
    m.write_text(m.read_text().replace(f'"throttle": {record["control"]["throttle"]}', '"throttle": 0.0' + "1" *
                                       (len(str(record["control"]["throttle"])) - 3)))
    assert json.loads(m.read_text())["control"]["throttle"] != record["control"]["throttle"]
    n = raw / "ep_a" / "measurements" / "000004.json"                   # only whitespace: the same content
    n.write_text(n.read_text().replace(": ", ":  ", 1))
    img = raw / "ep_b" / "rgb_front" / "000001.jpg"
    data = bytearray(img.read_bytes())
    data[300] ^= 1
    img.write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=r"cannot resume .*: the raw input of 2 episode\(s\) already written changed "
                                          r"since the interrupted run \(ep_a, ep_b: content digest differs\); rerun "
                                          r"with --overwrite"):
        ingest(_cfg(raw, out, val_fraction=0.0, resume=True))
    ingest(_cfg(raw, out, val_fraction=0.0, overwrite=True))           # as it is now: fine


def test_resume_refuses_reordered_keys_and_does_not_compare_digests_of_an_older_datakit(tmp_path: Path) -> None:
    # the digest hashes each measurement in record order, the order its sample JSON keeps
    raw = _raw(tmp_path / "raw")
    out = tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out, val_fraction=0.0), on_shard=_interrupt_after(6))
    journal = (out / JOURNAL_FILE).read_text().splitlines()
    assert all(json.loads(x)["digest"].startswith("2-") for x in journal if json.loads(x)["kind"] == "episode")
    m = raw / "ep_a" / "measurements" / "000003.json"
    record = json.loads(m.read_text())
    m.write_text(json.dumps(dict(reversed(list(record.items())))))      # same values, keys reversed
    with pytest.raises(ConfigError, match=r"the raw input of 1 episode\(s\) already written changed .*\(ep_a: content"):
        ingest(_cfg(raw, out, val_fraction=0.0, resume=True))
    lines = [json.loads(x) for x in journal]     # a journal of an older datakit: digests without "2-"
    for rec in lines:
        if rec["kind"] == "episode":
            rec["digest"] = rec["digest"].removeprefix("2-")
    (out / JOURNAL_FILE).write_text("".join(json.dumps(rec) + "\n" for rec in lines))
    ingest(_cfg(raw, out, val_fraction=0.0, resume=True))              # not compared, as a journal without digests
    assert load_index(out)["frames_ingested"] == len(EPISODES) * FRAMES


def test_a_damaged_journal_record_is_not_trusted_its_work_is_redone(raw: Path, tmp_path: Path) -> None:
    ref = tmp_path / "ref"
    ingest(_cfg(raw, ref))
    out = tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out), on_shard=_interrupt_after(6))
    lines = (out / JOURNAL_FILE).read_text().splitlines()
    i = next(n for n, x in enumerate(lines) if json.loads(x)["kind"] == "episode")
    rec = json.loads(lines[i])
    rec["samples"] = "many"                                        # parses, but is not a record a resume can use
    lines[i] = json.dumps(rec)
    (out / JOURNAL_FILE).write_text("\n".join(lines) + "\n")
    summary = ingest(_cfg(raw, out, resume=True))
    assert any(f":{i + 1}: damaged journal record (ValueError: samples must be an integer >= 0, got 'many'); it and "
               f"the {len(lines) - i - 1} line(s) after it are ignored, their work is redone" in w
               for w in summary.warnings), summary.warnings
    assert _files(out) == _files(ref)


@pytest.mark.parametrize("where", ["shard", "journal", "parquet"])
def test_disk_full_is_one_error_naming_the_output_and_resume(raw: Path, tmp_path: Path, where: str,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from datakit.ingest import journal as journal_module
    from datakit.store import frames as frames_module, shards as shards_module

    def full(*_: Any, **__: Any) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    target = {"shard": (shards_module.ShardWriter, "add_run"), "journal": (journal_module.Journal, "episode"),
              "parquet": (frames_module, "write_frames")}[where]
    monkeypatch.setattr(*target, full)
    if where == "parquet":
        import datakit.ingest.writer as run_module
        monkeypatch.setattr(run_module, "write_frames", full)
    out = tmp_path / "ds"
    with pytest.raises(OutputNotWritableError, match=rf"{out}: writing the dataset failed \(No space left on device\); "
                                                     r"free space or fix the output, then continue with --resume"):
        ingest(_cfg(raw, out))
    assert not (out / "index.json").exists() and (out / JOURNAL_FILE).exists()
    assert not (out / ".datakit.lock").exists()                        # the lock is released
    monkeypatch.undo()
    ingest(_cfg(raw, out, resume=True))                                # space freed: the run finishes
    assert load_index(out)["frames_ingested"] == len(EPISODES) * FRAMES - 1


def test_episode_metadata_with_huge_or_non_finite_numbers_never_reaches_the_journal(tmp_path: Path) -> None:
    raw = _raw(tmp_path / "raw")
    meta = json.loads((raw / "ep_a" / "episode.json").read_text())
    meta["dt"] = 1e308
    meta["cameras"]["rgb_front"]["fov"] = float("nan")
    meta["extra"] = float("inf")
    (raw / "ep_a" / "episode.json").write_text(json.dumps(meta))
    out = tmp_path / "ds"
    summary = ingest(_cfg(raw, out))
    assert summary.episodes_quarantined == 1
    index = load_index(out)
    entry = index["episodes"]["ep_a"]
    assert "dt must be within ±1e+20, got 1e+308" in entry["quarantined"]
    assert "cameras.rgb_front.fov must be finite, got NaN" in entry["quarantined"]
    assert entry["cameras"] is None and entry["dt"] == 1e308            # NaN: not recorded; 1e308: valid JSON


def test_a_measurement_with_a_huge_array_does_not_become_thousands_of_statistics(tmp_path: Path) -> None:
    raw = _raw(tmp_path / "raw")
    m = raw / "ep_a" / "measurements" / "000001.json"
    record = json.loads(m.read_text())
    record["junk"] = [0.5] * 100_000
    record["many"] = {f"k{i}": float(i) for i in range(2000)}
    m.write_text(json.dumps(record))
    out = tmp_path / "ds"
    ingest(_cfg(raw, out))
    stats = json.loads((out / "stats.json").read_text())
    assert not any(name.startswith("junk") for name in stats["fields"])
    assert sum(name.startswith("many.") for name in stats["fields"]) < 512
    assert (out / "stats.json").stat().st_size < 200_000


def test_an_invalid_episode_id_is_quarantined_with_its_frames_counted(tmp_path: Path) -> None:
    raw = _raw(tmp_path / "raw")
    shutil.copytree(raw / "ep_a", raw / "ep ä")
    meta = json.loads((raw / "ep ä" / "episode.json").read_text())
    meta["episode_id"] = "ep ä"
    (raw / "ep ä" / "episode.json").write_text(json.dumps(meta))
    summary = ingest(_cfg(raw, tmp_path / "ds"))
    index = load_index(tmp_path / "ds")
    assert index["episodes"]["ep ä"]["frames_seen"] == FRAMES and summary.frames_seen == 5 * FRAMES
    assert index["episodes"]["ep ä"]["quarantined"].startswith(
        "ep \\xe4: episode id must be 1 to 72 of A-Z a-z 0-9 _ -")


def test_folder_names_that_are_not_utf8_or_too_long_are_quarantined_not_a_crash(tmp_path: Path) -> None:
    raw = _raw(tmp_path / "raw")
    for name in (os.fsdecode(b"bad\xff"), "x" * 200):
        shutil.copytree(raw / "ep_a", raw / name)
    summary = ingest(_cfg(raw, tmp_path / "ds", format="native"))
    assert summary.episodes_quarantined == 2 and summary.frames_seen == 6 * FRAMES
    reasons = sorted(e["quarantined"][:30] for e in load_index(tmp_path / "ds")["episodes"].values()
                     if e["quarantined"])
    assert reasons == ["bad\\udcff: episode id must be ", "x" * 30]
