"""Tests of datakit.ingest.journal: the resume journal's reading, shard checks and restart planning."""

from __future__ import annotations

from pathlib import Path

import pytest

from datakit.errors import ConfigError
from datakit.ingest.journal import Journal, iter_journal, plan_resume, restart_journal, shard_intact
from datakit.store.index import DatasetPaths
from datakit.store.shards import write_shard


def _episode(name: str, split: str, samples: int) -> dict:
    return {"episode": name, "split": split, "samples": samples, "entry": {}, "stats": {},
            "rows": [], "quarantine": []}


def test_reading_stops_at_a_cut_line(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    j.episode(_episode("a", "train", 3))
    j.close()
    with open(path, "a") as f:
        f.write('{"kind": "episode", "epi')
    problems: list[str] = []
    assert [rec["episode"] for _, rec in iter_journal(path, problems)] == ["a"]
    assert problems == []                    # a cut last line is what a crash leaves: nothing to report


@pytest.mark.parametrize("bad", ['{"kind": "episode", "epi', "[1, 2]", "\x00\x00\x00"])
def test_a_damaged_line_in_the_middle_is_reported(tmp_path: Path, bad: str) -> None:
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    j.episode(_episode("a", "train", 3))
    j.close()
    with open(path, "a") as f:
        f.write(bad + "\n")
    j = Journal(path)
    j.episode(_episode("b", "train", 3))
    j.episode(_episode("c", "train", 3))
    j.close()
    problems: list[str] = []
    assert [rec["episode"] for _, rec in iter_journal(path, problems)] == ["a"]
    assert len(problems) == 1 and f"{path}:2: unparsable journal line" in problems[0]
    assert "the 2 line(s) after it are ignored, their work is redone" in problems[0]


def test_shard_intact_checks_size_hash_and_sidecar(tmp_path: Path) -> None:
    info = write_shard(tmp_path / "train-000000.tar", [("k", [("json", b"{}")])], split="train")
    info.path, info.offsets = "train-000000.tar", "train-000000.offsets.json"
    assert shard_intact(tmp_path, info)
    data = bytearray((tmp_path / info.path).read_bytes())
    data[10] ^= 1
    (tmp_path / info.path).write_bytes(bytes(data))
    assert not shard_intact(tmp_path, info)
    (tmp_path / info.path).unlink()
    assert not shard_intact(tmp_path, info)


def test_plan_restarts_at_first_episode_not_in_complete_shards(tmp_path: Path) -> None:
    paths = DatasetPaths(tmp_path)
    paths.shards.mkdir()
    # train shard 0 holds a (3 samples) and the first 2 of c; b (val) has no complete shard
    info = write_shard(paths.shard("train", 0), [(f"s{i}", [("json", b"{}")]) for i in range(5)], split="train")
    info.path, info.offsets = "shards/train-000000.tar", "shards/train-000000.offsets.json"
    j = Journal(paths.journal)
    for rec in (_episode("a", "train", 3), _episode("b", "val", 0), _episode("c", "train", 4)):
        j.episode(rec)
    j.shard(info)
    j.close()
    plan = plan_resume(paths, ["a", "b", "c", "d"])
    assert plan.start == 2 and [e["episode"] for e in plan.episodes] == ["a", "b"]
    assert [s.path for s in plan.shards["train"]] == [info.path] and plan.shards["val"] == []
    restart_journal(paths, plan)
    kinds = [(rec["kind"], rec.get("episode")) for _, rec in iter_journal(paths.journal)]
    assert kinds == [("shard", None), ("episode", "a"), ("episode", "b")]
    with pytest.raises(ConfigError, match=r"the raw input changed .* \(episode 1 was 'b', now 'x'\)"):
        plan_resume(paths, ["a", "x"])
