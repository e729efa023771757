"""Outputs never overwrite inputs, and datakit deletes only what it can prove it wrote."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datakit.errors import ConfigError, OutputNotWritableError
from datakit.ingest import IngestConfig, ingest
from datakit.outputs import append_bytes, check_apart, remove_own, write_failures
from datakit.store.zarrstore import ZarrExportConfig, export_zarr
from pipelines.cli import app
from tests.datakit.factories import write_native_root

USER_FILE = "my-notes.txt"
USER_BYTES = b"the user's own data, never ours to delete\n"


def _snapshot(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _raw(where: Path) -> Path:
    root = write_native_root(where, episodes=2, frames=4)
    (root / USER_FILE).write_bytes(USER_BYTES)
    return root


def _cfg(raw: Path, out: Path, **kw: object) -> IngestConfig:
    return IngestConfig(raw=raw, out=out, fsync=False, val_fraction=0.0, **kw)


# ---- the check itself ----------------------------------------------------------------------------

@pytest.mark.parametrize("out, how", [
    ("in", "is the raw input itself"),
    ("in/sub", "lies inside the raw input"),
    (".", "lies inside --out"),
])
def test_check_apart_names_the_overlap(tmp_path: Path, out: str, how: str) -> None:
    (tmp_path / "in").mkdir()
    with pytest.raises(ConfigError, match=how):
        check_apart(tmp_path / out, {"the raw input": tmp_path / "in"})


def test_check_apart_follows_symlinks_and_allows_siblings(tmp_path: Path) -> None:
    (tmp_path / "in").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "in")
    with pytest.raises(ConfigError, match="is the raw input itself"):
        check_apart(tmp_path / "alias", {"the raw input": tmp_path / "in"})
    check_apart(tmp_path / "in-dataset", {"the raw input": tmp_path / "in"})   # a prefix, not a parent


# ---- appends, deletions and failed writes never go through a link (issue 20 §1, §5) --------------------

def test_append_bytes_appends_and_refuses_links_and_fifos(tmp_path: Path) -> None:
    import os

    log = tmp_path / "metrics.jsonl"
    append_bytes(log, b"a\n")
    append_bytes(log, b"b\n")
    assert log.read_bytes() == b"a\nb\n"
    victim = tmp_path / "victim"
    victim.write_bytes(USER_BYTES)
    (tmp_path / "link").symlink_to(victim)
    with pytest.raises(OutputNotWritableError, match="symbolic link or not a regular file"):
        append_bytes(tmp_path / "link", b"x")
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(OutputNotWritableError, match="not a regular file"):
        append_bytes(tmp_path / "fifo", b"x")
    assert victim.read_bytes() == USER_BYTES


def test_remove_own_never_follows_a_link(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / USER_FILE).write_bytes(USER_BYTES)
    (tmp_path / "link").symlink_to(victim)
    assert remove_own(tmp_path / "link") is False and (tmp_path / "link").is_symlink()
    own = tmp_path / "own"
    own.mkdir()
    (own / "inner").symlink_to(victim)            # a link inside a folder of ours: removed as a link
    assert remove_own(own) is True and not own.exists()
    assert (victim / USER_FILE).read_bytes() == USER_BYTES and remove_own(tmp_path / "absent") is False


def test_write_failures_says_what_ingest_says(tmp_path: Path) -> None:
    import errno

    with pytest.raises(OutputNotWritableError, match=r"^OUT: writing the cache failed \(No space left on device: "
                                                     r"f\.npy\); free space or fix the output, then rerun$"):
        with write_failures(Path("OUT"), "the cache", "rerun"):
            raise OSError(errno.ENOSPC, "No space left on device", "f.npy")
    with pytest.raises(ConfigError):                 # datakit's own errors pass unchanged
        with write_failures(Path("OUT"), "the cache", "rerun"):
            raise ConfigError("x")


# ---- ingest: every overlap, with a user's file that must survive ---------------------------------

@pytest.mark.parametrize("layout", ["out_is_raw", "out_inside_raw", "raw_inside_out", "raw_is_out_shards"])
@pytest.mark.parametrize("flag", ["", "--resume", "--overwrite"])
def test_ingest_refuses_every_overlap_and_the_raw_survives(tmp_path: Path, layout: str, flag: str) -> None:
    x = tmp_path / "X"
    raw, out = {"out_is_raw": (x, x), "out_inside_raw": (x, x / "dataset"),
                "raw_inside_out": (x / "raw", x), "raw_is_out_shards": (x / "shards", x)}[layout]
    _raw(raw)
    before = _snapshot(raw)
    args = ["ingest", str(raw), "--out", str(out), "--no-progress", *([flag] if flag else [])]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1, result.output
    assert "choose an --out outside the raw input" in result.output
    assert _snapshot(raw) == before
    assert (raw / USER_FILE).read_bytes() == USER_BYTES


def test_overwrite_keeps_a_users_file_in_shards_and_refuses(tmp_path: Path) -> None:
    raw, out = _raw(tmp_path / "raw"), tmp_path / "ds"
    ingest(_cfg(raw, out))
    (out / "shards" / USER_FILE).write_bytes(USER_BYTES)
    before = _snapshot(out)
    with pytest.raises(OutputNotWritableError, match=f"replace the dataset there: it holds 1 file.*{USER_FILE}"):
        ingest(_cfg(raw, out, overwrite=True))
    assert _snapshot(out) == before


class _Kill(Exception):
    pass


def _kill(info: object) -> None:
    raise _Kill


def test_resume_keeps_a_users_file_in_shards_and_refuses(tmp_path: Path) -> None:
    raw, out = _raw(tmp_path / "raw"), tmp_path / "ds"
    with pytest.raises(_Kill):
        ingest(_cfg(raw, out, shard_samples=2), on_shard=_kill)
    (out / "shards" / USER_FILE).write_bytes(USER_BYTES)
    before = _snapshot(out)
    with pytest.raises(OutputNotWritableError, match=f"resume the run there: it holds 1 file.*{USER_FILE}"):
        ingest(_cfg(raw, out, shard_samples=2, resume=True))
    assert _snapshot(out) == before
    (out / "shards" / USER_FILE).unlink()
    ingest(_cfg(raw, out, shard_samples=2, resume=True))           # the user moved it: the run continues
    assert (out / "index.json").exists()


def test_overwrite_removes_exactly_what_the_index_lists(tmp_path: Path) -> None:
    raw, out = _raw(tmp_path / "raw"), tmp_path / "ds"
    ingest(_cfg(raw, out))
    first = _snapshot(out)
    ingest(_cfg(raw, out, overwrite=True))
    assert _snapshot(out) == first


def test_an_edited_index_cannot_make_datakit_delete_elsewhere(tmp_path: Path) -> None:
    raw, out = _raw(tmp_path / "raw"), tmp_path / "ds"
    ingest(_cfg(raw, out))
    victim = tmp_path / "victim.tar"
    victim.write_bytes(USER_BYTES)
    index = json.loads((out / "index.json").read_text())
    index["shards"].append({**index["shards"][0], "path": "../victim.tar", "offsets": "shards/../../victim.tar"})
    (out / "index.json").write_text(json.dumps(index))
    ingest(_cfg(raw, out, overwrite=True))
    assert victim.read_bytes() == USER_BYTES


def test_a_folder_that_is_no_dataset_is_never_cleared(tmp_path: Path) -> None:
    raw, out = _raw(tmp_path / "raw"), tmp_path / "mine"
    (out / "shards").mkdir(parents=True)
    (out / "config.json").write_text('{"mine": true}')
    (out / "shards" / "train-000000.tar").write_bytes(USER_BYTES)
    before = _snapshot(out)
    for kw in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(OutputNotWritableError, match="2 file\\(s\\) datakit did not write"):
            ingest(_cfg(raw, out, **kw))
        assert _snapshot(out) == before


def test_a_plain_folder_of_other_files_is_written_into(tmp_path: Path) -> None:
    raw, out = _raw(tmp_path / "raw"), tmp_path / "mine"
    out.mkdir()
    (out / USER_FILE).write_bytes(USER_BYTES)
    ingest(_cfg(raw, out))
    assert (out / "index.json").exists() and (out / USER_FILE).read_bytes() == USER_BYTES


# ---- export-zarr ---------------------------------------------------------------------------------

@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    out = tmp_path / "ds"
    ingest(_cfg(_raw(tmp_path / "raw"), out))
    return out


def test_export_zarr_keeps_a_users_partial_folder(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    mine = tmp_path / "x.zarr.partial"
    mine.mkdir()
    (mine / USER_FILE).write_bytes(USER_BYTES)
    with pytest.raises(OutputNotWritableError, match="not a datakit zarr store"):
        export_zarr(dataset, out)
    assert (mine / USER_FILE).read_bytes() == USER_BYTES


def test_export_zarr_overwrites_only_its_own_store(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    export_zarr(dataset, out)
    export_zarr(dataset, out, ZarrExportConfig(overwrite=True))        # its own store: replaced
    other = tmp_path / "other"
    other.mkdir()
    (other / USER_FILE).write_bytes(USER_BYTES)
    with pytest.raises(OutputNotWritableError, match="not a datakit zarr store"):
        export_zarr(dataset, other, ZarrExportConfig(overwrite=True))
    assert (other / USER_FILE).read_bytes() == USER_BYTES


def test_export_zarr_refuses_to_write_into_the_dataset(dataset: Path) -> None:
    before = _snapshot(dataset)
    with pytest.raises(ConfigError, match="lies inside the dataset"):
        export_zarr(dataset, dataset / "x.zarr")
    assert _snapshot(dataset) == before


def test_a_second_writer_of_one_output_is_refused_naming_the_first(tmp_path: Path) -> None:
    import os

    from datakit.errors import RunLockedError
    from datakit.outputs import LOCK_FILE, output_lock

    out = tmp_path / "ds"
    out.mkdir()
    with output_lock(out, "ingest"):
        assert (out / LOCK_FILE).read_text() == f"pid {os.getpid()}, datakit ingest"
        with pytest.raises(RunLockedError, match=rf"another datakit run holds its lock \(pid {os.getpid()}, "
                                                 r"datakit ingest\); wait for it to finish"):
            with output_lock(out, "ingest"):
                pass
        raw = _raw(tmp_path / "raw")
        with pytest.raises(RunLockedError, match="another datakit run holds its lock"):
            ingest(_cfg(raw, out, resume=True))
    assert not (out / LOCK_FILE).exists()               # released and removed
    with output_lock(out, "ingest"):                    # and free again
        pass


# ---- synth ---------------------------------------------------------------------------------------

def test_synth_overwrite_replaces_only_its_own_episodes(tmp_path: Path) -> None:
    from datakit.synth import SynthConfig, episode_id, synthesize

    cfg = dict(out=tmp_path, episodes=2, frames=3, size=32, seed=4)
    synthesize(SynthConfig(**cfg))
    synthesize(SynthConfig(**cfg, overwrite=True))                        # its own episodes: replaced
    theirs = tmp_path / episode_id(4, 1)
    (theirs / USER_FILE).write_bytes(USER_BYTES)                           # now it holds something of the user's
    with pytest.raises(OutputNotWritableError, match="refusing to replace episodes"):
        synthesize(SynthConfig(**cfg, overwrite=True))
    assert (theirs / USER_FILE).read_bytes() == USER_BYTES
    (theirs / USER_FILE).unlink()
    partial = tmp_path / f".{episode_id(4, 0)}.partial"
    partial.mkdir()
    (partial / USER_FILE).write_bytes(USER_BYTES)
    with pytest.raises(OutputNotWritableError, match="refusing to clear unfinished episodes"):
        synthesize(SynthConfig(**cfg, overwrite=True))
    assert (partial / USER_FILE).read_bytes() == USER_BYTES
