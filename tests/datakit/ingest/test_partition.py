"""Plan / part / merge and the append: byte-identical to a one-shot ingest, and what each failure does."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from datakit.errors import ConfigError, IndexMismatchError, InputNotFoundError, RunLockedError
from datakit.ingest import IngestConfig, ingest
from datakit.ingest.config import parse_part
from datakit.ingest.partition import merge_as_committed
from datakit.ingest.parts import commit_part, part_file
from datakit.ingest.plan import balanced_ranges, load_plan, parts_dir
from datakit.outputs import output_lock
from datakit.store.index import load_index
from tests.datakit.factories import corrupt_frame, write_native_episode

SIZE = 16
EXPERT = tuple(f"ep_a{i:02d}" for i in range(5))      # the first ingest
ROUND = tuple(f"ep_r1_e{i:02d}" for i in range(3))    # an on-policy round: sorts after, pinned to train
PINNED = ("ep_r[0-9]*_e*",)


def _episodes(root: Path, names: tuple[str, ...], first_seed: int = 0) -> Path:
    for k, e in enumerate(names):
        write_native_episode(root, e, frames=5 + (first_seed + k) % 4, size=SIZE, seed=first_seed + k,
                             town="Town01" if k % 2 else "Town02")
    return root


def _damage(root: Path) -> None:
    """A quarantined frame in one episode, a whole quarantined episode (no episode.json)."""
    corrupt_frame(root / EXPERT[1], 2, "truncated_jpg")
    (root / EXPERT[3] / "episode.json").unlink()


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = _episodes(tmp_path_factory.mktemp("raw"), EXPERT + ROUND)
    _damage(root)
    return root


@pytest.fixture(scope="module")
def one_shot(raw: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("one") / "ds"
    ingest(_cfg(raw, out))
    return out


def _cfg(raw: Path, out: Path, **kw: Any) -> IngestConfig:
    # 4 samples a shard, ~3 samples' bytes: shards roll by count and by size, across episodes and parts
    kw.setdefault("shard_samples", 4)
    kw.setdefault("shard_bytes", 3 * 8 * 1024)
    kw.setdefault("val_fraction", 0.3)
    kw.setdefault("train_only", PINNED)
    kw.setdefault("fsync", False)
    return IngestConfig(raw=raw, out=out, **kw)


def _files(out: Path) -> dict[str, bytes]:
    """Every file of a dataset (config.json through its runtime-free form: a merge's runtime options differ)."""
    files = {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
             if p.is_file() and p.name != ".datakit.lock"}
    config = json.loads(files.pop("config.json"))
    files["config.json"] = json.dumps({k: v for k, v in config.items()
                                       if k not in ("workers", "prefetch", "fsync", "strict")}).encode()
    return files


def _plan_parts_merge(raw: Path, out: Path, n: int, workers: int = 1, order: list[int] | None = None) -> None:
    ingest(_cfg(raw, out, plan=n))
    for i in (order if order is not None else range(n)):
        ingest(_cfg(raw, out, part=(i, n), workers=workers))
    ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))


def _runtime() -> dict[str, Any]:
    return {"shard_samples": 4, "shard_bytes": 3 * 8 * 1024, "val_fraction": 0.3, "train_only": PINNED,
            "fsync": False}


# ---- identity ----------------------------------------------------------------------------------------

def test_the_fixture_crosses_every_boundary(one_shot: Path) -> None:
    index = load_index(one_shot)
    assert {s["split"] for s in index["shards"]} == {"train", "val"}
    assert index["frames_quarantined"] > 0 and any(e["quarantined"] for e in index["episodes"].values())
    assert any(len(s["episodes"]) > 1 for s in index["shards"])           # shards cross episodes
    assert any(s["samples"] < 4 for s in index["shards"][:-2])            # some roll by bytes, not by count
    assert (one_shot / "episodes.jsonl").read_text().count("\n") == len(EXPERT + ROUND)


@pytest.mark.parametrize("n", [1, 2, 3, len(EXPERT + ROUND) + 3])
def test_parts_and_merge_equal_one_ingest(raw: Path, one_shot: Path, tmp_path: Path, n: int) -> None:
    out = tmp_path / "ds"
    _plan_parts_merge(raw, out, n, order=list(reversed(range(n))))     # parts in any order
    assert _files(out) == _files(one_shot)
    assert not parts_dir(out).exists()                                 # the merge removed the parts


def test_a_part_with_workers_commits_the_same_bytes(raw: Path, one_shot: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    _plan_parts_merge(raw, out, 2, workers=2)
    assert _files(out) == _files(one_shot)


def _journaled_episodes(out: Path) -> int:
    journal = out / ".ingest-journal.jsonl"
    return journal.read_text().count('"kind": "episode"') if journal.exists() else 0


def _wait_for(what: Callable[[], bool], seconds: float = 30.0) -> bool:
    end = time.monotonic() + seconds
    while not what():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def test_merge_as_committed_merges_while_the_parts_run(raw: Path, one_shot: Path, tmp_path: Path) -> None:
    out, n = tmp_path / "ds", 3
    ingest(_cfg(raw, out, plan=n))
    seen: dict[str, Any] = {}

    def engine(committed: Callable[[int], None], stop: Callable[[], BaseException | None]) -> str:
        for i in range(n):
            if i == n - 1:       # the merge copies the first parts before the last one is committed
                seen["overlap"] = _wait_for(lambda: _journaled_episodes(out) > 0)
            ingest(_cfg(raw, out, part=(i, n)))
            committed(i)
        return "report"
    summary, report = merge_as_committed(IngestConfig(raw=raw, out=out, **_runtime()), engine)
    assert seen["overlap"] and report == "report" and summary.episodes == len(EXPERT + ROUND)
    assert _files(out) == _files(one_shot) and not parts_dir(out).exists()


def test_merge_as_committed_takes_parts_in_plan_order_whatever_order_they_commit(raw: Path, one_shot: Path,
                                                                                 tmp_path: Path) -> None:
    out, n = tmp_path / "ds", len(EXPERT + ROUND) + 2           # more parts than episodes: some are empty
    ingest(_cfg(raw, out, plan=n))

    def engine(committed: Callable[[int], None], stop: Callable[[], BaseException | None]) -> None:
        for i in reversed(range(n)):
            ingest(_cfg(raw, out, part=(i, n)))
            committed(i)
    merge_as_committed(IngestConfig(raw=raw, out=out, **_runtime()), engine)
    assert _files(out) == _files(one_shot)


def test_a_failed_part_stops_the_merge_and_leaves_the_output_as_before(raw: Path, one_shot: Path,
                                                                       tmp_path: Path) -> None:
    out, n = tmp_path / "ds", 3
    ingest(_cfg(raw, out, plan=n))
    before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if ".parts" not in p.parts)

    def failing(committed: Callable[[int], None], stop: Callable[[], BaseException | None]) -> None:
        ingest(_cfg(raw, out, part=(0, n)))
        committed(0)
        assert _wait_for(lambda: _journaled_episodes(out) > 0)     # the merge has written part 0's episodes
        raise ConfigError("part 1 of 3: the raw input is broken")
    with pytest.raises(ConfigError, match="part 1 of 3: the raw input is broken"):
        merge_as_committed(IngestConfig(raw=raw, out=out, **_runtime()), failing)
    after = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if ".parts" not in p.parts)
    assert after == before                                          # no journal, no shard: the same command again

    def engine(committed: Callable[[int], None], stop: Callable[[], BaseException | None]) -> None:
        for i in range(n):
            ingest(_cfg(raw, out, part=(i, n)))                     # part 0: already committed, a no-op
            committed(i)
    merge_as_committed(IngestConfig(raw=raw, out=out, **_runtime()), engine)
    assert _files(out) == _files(one_shot)


def test_a_failed_merge_stops_the_parts(raw: Path, tmp_path: Path) -> None:
    out, n = tmp_path / "ds", 3
    ingest(_cfg(raw, out, plan=n))
    ingest(_cfg(raw, out, part=(0, n)))
    doc = json.loads(part_file(out, 0).read_text())
    data = parts_dir(out) / doc["files"]["samples"]["name"]
    blob = bytearray(data.read_bytes())
    blob[100] ^= 1                                                 # found by the merge's hash as it copies
    data.write_bytes(bytes(blob))
    told: list[BaseException | None] = []

    def engine(committed: Callable[[int], None], stop: Callable[[], BaseException | None]) -> None:
        committed(0)                                                # parts 1 and 2 never come: stop() must say so
        assert _wait_for(lambda: stop() is not None)
        told.append(stop())
        raise told[0]                                               # type: ignore[misc]
    with pytest.raises(IndexMismatchError, match=r"part-000000\.json: its samples file .*: sha256 differs") as e:
        merge_as_committed(IngestConfig(raw=raw, out=out, **_runtime()), engine)
    assert told == [e.value] and not (out / "index.json").exists()  # the engine was told the merge's own error
    assert (out / ".ingest-journal.jsonl").exists()                # the merge's own failure: kept for --resume


def test_balanced_ranges_tile_in_order() -> None:
    assert balanced_ranges([1, 1, 1, 1], 2) == [(0, 2), (2, 4)]
    assert balanced_ranges([10, 1, 1, 1], 2) == [(0, 1), (1, 4)]
    assert balanced_ranges([1, 1], 4) == [(0, 1), (1, 1), (1, 2), (2, 2)]
    assert balanced_ranges([], 3) == [(0, 0), (0, 0), (0, 0)]


def test_parse_part() -> None:
    assert parse_part("3/8") == (3, 8)
    for bad in ("8/8", "a/2", "1", "-1/2"):
        with pytest.raises(ConfigError, match="part must be i/N"):
            parse_part(bad)


# ---- the append ------------------------------------------------------------------------------------------

@pytest.fixture()
def base(tmp_path: Path) -> tuple[Path, Path]:
    """The expert episodes ingested; the round's episodes then added to the same raw folder."""
    root = _episodes(tmp_path / "raw", EXPERT)
    _damage(root)
    out = tmp_path / "ds"
    ingest(_cfg(root, out))
    _episodes(root, ROUND, first_seed=len(EXPERT))
    return root, out


def test_append_equals_a_one_shot_ingest_and_leaves_full_shards_untouched(base: tuple[Path, Path],
                                                                          tmp_path: Path) -> None:
    root, out = base
    before = load_index(out)
    full = {s["path"]: os.stat(out / s["path"]) for s in before["shards"]}
    last = {s["split"]: s["path"] for s in before["shards"]}            # each split's last shard
    s = ingest(_cfg(root, out, append=True))
    one = tmp_path / "one"
    ingest(_cfg(root, one))
    assert _files(out) == _files(one)
    assert s.episodes == len(EXPERT + ROUND)
    assert not parts_dir(out).exists()
    for path, st in full.items():
        if path not in last.values():                                  # a full shard: the very same file
            now = os.stat(out / path)
            assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns), path
    assert any(os.stat(out / p).st_ino != full[p].st_ino for p in last.values())   # an open one was extended


def test_append_with_nothing_new_is_a_no_op(base: tuple[Path, Path]) -> None:
    root, out = base
    ingest(_cfg(root, out, append=True))
    files = _files(out)
    s = ingest(_cfg(root, out, append=True))
    assert "nothing appended" in s.warnings[0] and _files(out) == files


def test_append_refuses_an_episode_sorting_before_the_last(base: tuple[Path, Path]) -> None:
    root, out = base
    write_native_episode(root, "ep_a00x", frames=4, size=SIZE)
    files = _files(out)
    with pytest.raises(ConfigError, match=r"episode 'ep_a00x' sorts before the dataset's last episode 'ep_a04'"):
        ingest(_cfg(root, out, append=True))
    assert _files(out) == files


def test_append_refuses_new_episodes_that_move_an_old_one(tmp_path: Path) -> None:
    from datakit.ingest.splits import split_by_fraction

    # unpinned, new episodes take part in the fraction split: pick a fraction at which they change its ranks
    fraction = next(f for f in (0.2, 0.3, 0.4, 0.5, 0.6) if any(
        split_by_fraction(EXPERT, f, 0)[e] != split_by_fraction(EXPERT + ROUND, f, 0)[e] for e in EXPERT))
    root = _episodes(tmp_path / "raw", EXPERT)
    out = tmp_path / "ds"
    ingest(_cfg(root, out, train_only=(), val_fraction=fraction))
    _episodes(root, ROUND, first_seed=len(EXPERT))
    files = _files(out)
    with pytest.raises(ConfigError, match=r"the fraction split would move episode 'ep_a\d\d' from (train|val) to "
                                          r"(train|val) .* pin the new episodes to train with train_only"):
        ingest(_cfg(root, out, train_only=(), val_fraction=fraction, append=True))
    assert _files(out) == files
    with pytest.raises(ConfigError, match=r"options differ from the dataset's \(train_only\)"):
        ingest(_cfg(root, out, val_fraction=fraction, append=True))


def test_append_refuses_other_options_and_a_folder_without_dataset(base: tuple[Path, Path], tmp_path: Path) -> None:
    root, out = base
    with pytest.raises(ConfigError, match=r"options differ from the dataset's \(shard_samples\)"):
        ingest(_cfg(root, out, append=True, shard_samples=9))
    with pytest.raises(InputNotFoundError, match="no dataset to append to"):
        ingest(_cfg(root, tmp_path / "empty", append=True))


def test_an_append_killed_in_its_merge_resumes_to_the_same_bytes(base: tuple[Path, Path], tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from datakit.ingest import writer

    root, out = base
    real, calls = writer.DatasetWriter.write_record, {"n": 0}

    def dying(self: Any, *a: Any, **kw: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        real(self, *a, **kw)
    monkeypatch.setattr(writer.DatasetWriter, "write_record", dying)
    with pytest.raises(KeyboardInterrupt):
        ingest(_cfg(root, out, append=True))
    monkeypatch.undo()
    with pytest.raises(InputNotFoundError, match="an ingest run is unfinished"):
        load_index(out)                       # no half-appended dataset is ever readable
    ingest(_cfg(root, out, append=True))      # the same command goes on
    one = tmp_path / "one"
    ingest(_cfg(root, one))
    assert _files(out) == _files(one)


# ---- failures of parts and merges ---------------------------------------------------------------------------

def test_merge_names_a_missing_part_and_a_tampered_one(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=3))
    ingest(_cfg(raw, out, part=(0, 3)))
    ingest(_cfg(raw, out, part=(2, 3)))
    merge = IngestConfig(raw=raw, out=out, merge=True, **_runtime())
    with pytest.raises(InputNotFoundError, match=r"part-000001\.json: part 1 of 3 is not committed; run "
                                                 r"`datakit ingest RAW --out .* --part 1/3` first"):
        ingest(merge)
    ingest(_cfg(raw, out, part=(1, 3)))
    doc = json.loads(part_file(out, 1).read_text())
    data = parts_dir(out) / doc["files"]["samples"]["name"]
    blob = bytearray(data.read_bytes())
    blob[100] ^= 1
    data.write_bytes(bytes(blob))
    with pytest.raises(IndexMismatchError, match=r"part-000001\.json: its samples file .*: sha256 differs"):
        ingest(merge)
    assert not (out / "index.json").exists()
    doc["range"] = [0, 1]
    part_file(out, 1).write_text(json.dumps(doc))
    with pytest.raises(IndexMismatchError, match=r"part-000001\.json: range \[0, 1\] of 3 parts"):
        ingest(merge)
    part_file(out, 1).write_text("{")
    with pytest.raises(IndexMismatchError, match=r"part-000001\.json"):
        ingest(merge)


def test_duplicate_attempts_are_a_no_op_or_a_loud_error(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=2))
    first = ingest(_cfg(raw, out, part=(0, 2)))
    assert first.committed and "committed part 0/2" in first.line()
    again = ingest(_cfg(raw, out, part=(0, 2)))                       # a rerun after the commit
    assert not again.committed and "already committed" in again.line()
    plan = load_plan(out)
    doc = json.loads(part_file(out, 0).read_text())
    records = (parts_dir(out) / doc["files"]["records"]["name"]).read_text().splitlines()
    items = [(json.loads(line)["record"], []) for line in records]
    listed = sorted(p.name for p in parts_dir(out).iterdir())
    # a late duplicate of other content (another platform, changed raw input): loud, nothing of it kept
    with pytest.raises(ConfigError, match=r"part-000000\.json: part 0 of 2 was committed by another attempt with "
                                          r"other content \(raw input changed or platform differs\)"):
        commit_part(out, plan, 0, items, fsync=False)
    assert sorted(p.name for p in parts_dir(out).iterdir()) == listed


def test_leftovers_of_a_killed_attempt_are_ignored_then_removed(raw: Path, one_shot: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=2))
    (parts_dir(out) / "part-000001.0123456789abcdef.samples").write_bytes(b"half written")
    (parts_dir(out) / "part-000001.0123456789abcdef.records.jsonl").write_text('{"record": ')
    for i in range(2):
        ingest(_cfg(raw, out, part=(i, 2)))
    ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))
    assert _files(out) == _files(one_shot) and not parts_dir(out).exists()


def test_parts_of_another_platform_need_allow_mixed_platforms(raw: Path, one_shot: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=2))
    for i in range(2):
        ingest(_cfg(raw, out, part=(i, 2)))
    doc = json.loads(part_file(out, 1).read_text())
    doc["platform"]["numpy_dispatch"] = ["SOMEWHERE_ELSE"]
    part_file(out, 1).write_text(json.dumps(doc))
    with pytest.raises(IndexMismatchError, match=r"part-000001\.json: made on another platform than part 0 .* "
                                                 r"pass --allow-mixed-platforms"):
        ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))
    ingest(IngestConfig(raw=raw, out=out, merge=True, allow_mixed_platforms=True, **_runtime()))
    assert _files(out) == _files(one_shot)


def test_a_merge_killed_and_resumed_is_byte_identical(raw: Path, one_shot: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from datakit.ingest import writer

    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=3))
    for i in range(3):
        ingest(_cfg(raw, out, part=(i, 3)))
    real, calls = writer.DatasetWriter.write_record, {"n": 0}

    def dying(self: Any, *a: Any, **kw: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        real(self, *a, **kw)
    monkeypatch.setattr(writer.DatasetWriter, "write_record", dying)
    with pytest.raises(KeyboardInterrupt):
        ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))
    monkeypatch.undo()
    s = ingest(IngestConfig(raw=raw, out=out, merge=True, resume=True, **_runtime()))
    assert s.resumed_from is not None and s.resumed_from > 0
    assert _files(out) == _files(one_shot)


def test_two_mergers_at_once_one_wins(raw: Path, one_shot: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=2))
    for i in range(2):
        ingest(_cfg(raw, out, part=(i, 2)))
    with output_lock(out, "ingest --merge"):
        with pytest.raises(RunLockedError, match="another datakit run holds its lock"):
            ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))
    ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))
    assert _files(out) == _files(one_shot)
    with pytest.raises(Exception, match="no plan"):                   # the loser, late: nothing left to merge
        ingest(IngestConfig(raw=raw, out=out, merge=True, **_runtime()))


def test_plan_is_created_once(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert ingest(_cfg(raw, out, plan=2)).created
    assert not ingest(_cfg(raw, out, plan=2)).created               # the same plan again: a no-op
    with pytest.raises(ConfigError, match=r"plan\.json: another plan is there \(.*parts"):
        ingest(_cfg(raw, out, plan=3))
    with pytest.raises(ConfigError, match=r"the plan has 2 parts, not 3"):
        ingest(_cfg(raw, out, part=(0, 3)))
    with pytest.raises(ConfigError, match=r"the plan was made with other options \(shard_samples\)"):
        ingest(_cfg(raw, out, part=(0, 2), shard_samples=9))


def test_a_part_changes_nothing_outside_parts(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ingest(_cfg(raw, out, plan=2))
    ingest(_cfg(raw, out, part=(1, 2)))
    assert sorted(p.name for p in out.iterdir() if p.name != ".datakit.lock") == [".parts", "shards"]
    shutil.rmtree(parts_dir(out))


# ---- the command ------------------------------------------------------------------------------------------

def test_cli_plan_parts_merge_and_append(raw: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from pipelines.cli import app

    runner = CliRunner()
    out = tmp_path / "ds"
    shaping = ["--shard-samples", "4", "--shard-bytes", str(3 * 8 * 1024), "--val-fraction", "0.3",
               "--train-only", PINNED[0], "--no-progress"]
    r = runner.invoke(app, ["ingest", str(raw), "--out", str(out), "--plan", "2", *shaping])
    assert r.exit_code == 0 and "planned 8 episodes in 2 part(s)" in r.output, r.output
    r = runner.invoke(app, ["ingest", str(raw), "--out", str(out), "--part", "0/2", "--shard-samples", "9"])
    assert r.exit_code == 1 and "--shard-samples: a part and the merge take the plan's options" in r.output, r.output
    for i in range(2):
        r = runner.invoke(app, ["ingest", str(raw), "--out", str(out), "--part", f"{i}/2", "--no-progress"])
        assert r.exit_code == 0 and f"committed part {i}/2" in r.output, r.output
    r = runner.invoke(app, ["ingest", "--merge", str(out), "--no-progress"])
    assert r.exit_code == 0 and "ingested" in r.output, r.output
    one = tmp_path / "one"
    assert runner.invoke(app, ["ingest", str(raw), "--out", str(one), *shaping]).exit_code == 0
    assert _files(out) == _files(one)
    r = runner.invoke(app, ["ingest", str(raw), "--out", str(out), "--append", *shaping])
    assert r.exit_code == 0 and "ingested" in r.output, r.output
    r = runner.invoke(app, ["ingest", str(raw), "--part", "0/2"])
    assert r.exit_code == 2 and "--out DATASET is required" in r.output


def test_with_fsync_full_shards_close_beside_the_writing_and_a_resume_still_matches(
        raw: Path, one_shot: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from datakit.ingest import writer

    out = tmp_path / "ds"
    ingest(_cfg(raw, out, fsync=True))                    # full shards close in the closing thread
    assert _files(out) == _files(one_shot)
    real, calls = writer.DatasetWriter.write_record, {"n": 0}

    def dying(self: Any, *a: Any, **kw: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        real(self, *a, **kw)
    monkeypatch.setattr(writer.DatasetWriter, "write_record", dying)
    again = tmp_path / "again"
    with pytest.raises(KeyboardInterrupt):
        ingest(_cfg(raw, again, fsync=True))
    monkeypatch.undo()
    journal = (again / ".ingest-journal.jsonl").read_text()
    assert '"kind": "shard"' in journal                    # shards closed by the thread were journaled
    ingest(_cfg(raw, again, fsync=True, resume=True))
    assert _files(again) == _files(one_shot)
