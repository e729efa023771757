"""Tests of datakit.store.index (index, frames, stats, quarantine files) and datakit.ingest.splits."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import IndexMismatchError, InputNotFoundError, SchemaError
from datakit.ingest.splits import split_by_field, split_by_fraction
from datakit.safejson import write_json_atomic
from datakit.schema import T
from datakit.store.frames import FRAME_COLUMNS, load_frames, write_frames
from datakit.store.index import JOURNAL_FILE, DatasetPaths, load_index
from datakit.store.quarantine import Quarantine, load_quarantine
from datakit.store.stats import StatsAccumulator, sample_numeric_fields

_INDEX = {"schema_version": "1.0", "frames_seen": 0, "frames_ingested": 0, "frames_quarantined": 0,
          "episodes": {}, "splits": {}, "shards": []}


def test_load_index_errors_say_what_and_where(tmp_path: Path) -> None:
    with pytest.raises(InputNotFoundError, match=f"{tmp_path}/index.json: no index.json, .* is not a datakit dataset$"):
        load_index(tmp_path)
    (tmp_path / JOURNAL_FILE).write_text("")
    with pytest.raises(InputNotFoundError, match="unfinished: rerun it with --resume"):
        load_index(tmp_path)
    (tmp_path / "index.json").write_text("{")
    with pytest.raises(IndexMismatchError, match="index.json: not valid JSON"):
        load_index(tmp_path)
    write_json_atomic(tmp_path / "index.json", {"schema_version": "1.0"})
    with pytest.raises(IndexMismatchError, match="missing keys frames_seen, frames_ingested"):
        load_index(tmp_path)
    write_json_atomic(tmp_path / "index.json", {**_INDEX, "schema_version": "0.1"})
    with pytest.raises(SchemaError, match="schema_version '0.1', this datakit reads '1.0'"):
        load_index(tmp_path)
    write_json_atomic(tmp_path / "index.json", _INDEX)
    assert load_index(tmp_path) == _INDEX


def test_frames_round_trip_with_nulls(tmp_path: Path) -> None:
    rows = [{"key": "e_000000", "episode": "e", "frame": 0, "split": "train", "town": "T", "weather": "W",
             "command": 4, "branch": 0, "speed": 1.5, "light": None, "lead_class": 4,
             "shard": "shards/train-000000.tar", "position": 0}]
    paths = DatasetPaths(tmp_path)
    write_frames(paths.frames, rows)
    table = load_frames(tmp_path)
    assert table.column_names == list(FRAME_COLUMNS)
    assert table.to_pylist() == rows
    assert pq.read_table(paths.frames).to_pylist() == rows   # plain pyarrow


def test_quarantine_records_and_counts(tmp_path: Path) -> None:
    records = [Quarantine.frame_record("e", 3, "e/rgb_front/000003.jpg", "why", ["why"]),
               Quarantine.episode_record("f", "f/episode.json", "gone", ["gone"], frames=7)]
    with Quarantine(tmp_path / "quarantine.jsonl") as q:
        for r in records:
            q.add(r)
        assert not (tmp_path / "quarantine.jsonl").exists()   # temporary name until closed
    assert (q.records, q.frames) == (2, 8)
    assert list(load_quarantine(tmp_path)) == records
    with Quarantine(tmp_path / "quarantine.jsonl"):
        pass
    assert (tmp_path / "quarantine.jsonl").read_text() == ""


def test_frames_are_streamed_in_row_groups(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import datakit.store.frames as dataset

    monkeypatch.setattr(dataset, "_ROWS_PER_GROUP", 4)
    rows = [{c: None for c in FRAME_COLUMNS} | {"key": f"e_{i:06d}", "frame": i} for i in range(10)]
    assert write_frames(tmp_path / "frames.parquet", iter(rows)) == 10
    f = pq.ParquetFile(tmp_path / "frames.parquet")
    assert f.metadata.num_row_groups == 3 and f.read().to_pylist() == rows
    assert write_frames(tmp_path / "empty.parquet", []) == 0
    assert pq.read_table(tmp_path / "empty.parquet").column_names == list(FRAME_COLUMNS)


def test_numeric_fields_skip_identifiers_and_invalid_waypoints() -> None:
    m = {"frame": 3, "speed": 2.0, "command": 4, "route": [[1, 2, 3]], "control": {"steer": 0.1},
         "imu": {"accelerometer": [0.0, 1.0, 9.8]}, "events": {"collision": False},
         "lead_vehicle": {"distance": None}}
    t = {T.WAYPOINTS: [[1.0, 0.5], [0.0, 0.0]], T.WAYPOINTS_VALID: [True, False], T.BRANCH: 0,
         T.SPEED: 2.0, T.EGO_STATE: [0.1, 0.2], T.LIGHT: 1, T.LEAD_CLASS: 4}
    assert sample_numeric_fields(m, t) == {
        "speed": 2.0, "control.steer": 0.1, "imu.accelerometer[0]": 0.0, "imu.accelerometer[1]": 1.0,
        "imu.accelerometer[2]": 9.8, "targets.speed": 2.0, "targets.ego_state[0]": 0.1,
        "targets.ego_state[1]": 0.2, "targets.waypoints[0][0]": 1.0, "targets.waypoints[0][1]": 0.5}


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.floats(-1e3, 1e3), min_size=0, max_size=8), min_size=1, max_size=5))
def test_stats_merge_equals_one_pass(chunks: list[list[float]]) -> None:
    total = StatsAccumulator()
    for chunk in chunks:   # one accumulator per episode, merged in order, as ingest does
        part = StatsAccumulator()
        for x in chunk:
            part.add({"v": x}, {"branch": int(abs(x)) % 4})
        total.merge(StatsAccumulator.from_state(json.loads(json.dumps(part.to_state()))))
    values = [x for c in chunks for x in c]
    summary = total.summary()
    assert summary["frames"] == len(values)
    assert sum(summary["histograms"]["branch"].values()) == len(values)
    if values:
        s = summary["fields"]["v"]
        assert s["count"] == len(values) and s["min"] == min(values) and s["max"] == max(values)
        assert math.isclose(s["mean"], float(np.mean(values)), rel_tol=1e-9, abs_tol=1e-9)
        assert math.isclose(s["std"], float(np.std(values)), rel_tol=1e-6, abs_tol=1e-6)
    else:
        assert "v" not in summary["fields"]


def test_absent_class_counts_as_absent() -> None:
    acc = StatsAccumulator()
    acc.add({}, {"branch": 1, "command": 3, "light": None, "lead_class": None})
    assert acc.summary()["histograms"] == {"branch": {"1": 1}, "command": {"3": 1},
                                           "lead_class": {"absent": 1}, "light": {"absent": 1}}


def test_split_by_fraction_is_deterministic_and_exact() -> None:
    eps = [f"ep{i:03d}" for i in range(20)]
    a = split_by_fraction(eps, 0.25, seed=1)
    assert a == split_by_fraction(list(reversed(eps)), 0.25, seed=1)
    assert sum(v == "val" for v in a.values()) == 5
    assert a != split_by_fraction(eps, 0.25, seed=2)
    assert set(split_by_fraction(eps, 0.0, 0).values()) == {"train"}
    assert sorted(split_by_fraction(["a", "b"], 0.01, 0).values()) == ["train", "val"]   # ≥ 1 each
    assert split_by_fraction(["a"], 0.5, 0) == {"a": "train"}


def test_split_by_field() -> None:
    assert split_by_field({"town": "Town02"}, "town", ("Town02", "Town05")) == "val"
    assert split_by_field({"town": "Town01"}, "town", ("Town02",)) == "train"


# ---- an edited or damaged index is refused naming the field ----------------------------

@pytest.mark.parametrize("change, message", [
    ({"shards": "oops"}, "shards must be a list of shard entries, got a string 'oops'"),
    ({"frames_seen": float("nan")}, "frames_seen must be an integer >= 0, got a number nan"),
    ({"frames_ingested": -3}, "frames_ingested must be an integer >= 0, got an integer -3"),
    ({"episodes": []}, "episodes must be an object, got a list"),
    ({"episodes": {"e": {"split": "train", "frames_seen": 1, "frames_ingested": 5}}},
     "episodes\\['e'\\] needs split \\(a string\\) and frames_seen >= frames_ingested"),
    ({"shards": [{"path": "/etc/passwd", "split": "train", "samples": 1, "bytes": 1, "sha256": "x",
                  "episodes": [], "offsets": "../x"}]},
     "shards\\[0\\] has a missing or wrong-typed path \\('/etc/passwd' is not a path inside the dataset\\), "
     "offsets \\('../x' is not a path inside the dataset\\)"),
    ({"shards": [{"path": "shards/a.tar"}]}, "shards\\[0\\] has a missing or wrong-typed split, sha256, offsets, "
                                             "samples, bytes, episodes"),
])
def test_wrong_types_in_index_are_refused_naming_the_field(tmp_path: Path, change: dict, message: str) -> None:
    text = json.dumps({**_INDEX, **change})
    (tmp_path / "index.json").write_text(text)
    with pytest.raises(IndexMismatchError, match=f"index.json: {message}"):
        load_index(tmp_path)


def test_deep_or_huge_index_is_refused(tmp_path: Path) -> None:
    (tmp_path / "index.json").write_text('{"a": ' * 5000 + "1" + "}" * 5000)
    with pytest.raises(IndexMismatchError, match="index.json: nests deeper than max_json_depth"):
        load_index(tmp_path)


def test_unreadable_frames_parquet_and_wrong_columns(tmp_path: Path) -> None:
    import pyarrow as pa

    (tmp_path / "frames.parquet").write_bytes(b"PAR1 not really PAR1")
    with pytest.raises(IndexMismatchError, match=r"frames.parquet: not a readable parquet file \("):
        load_frames(tmp_path)
    pq.write_table(pa.table({"key": ["a"], "frame": ["zero"]}), tmp_path / "frames.parquet")
    with pytest.raises(IndexMismatchError, match=r"columns not as documented: episode \(missing\), frame \(string, "
                                                 r"expected int64\)"):
        load_frames(tmp_path)


def test_stats_leaves_are_bounded(tmp_path: Path) -> None:
    m = {"speed": 1.0, "junk": list(range(100)), "many": {f"k{i}": i for i in range(50)}}
    fields = sample_numeric_fields(m, {"speed": 1.0}, max_leaves=20)
    assert len(fields) == 20 and "targets.speed" in fields and not any(k.startswith("junk") for k in fields)
