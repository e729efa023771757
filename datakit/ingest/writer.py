"""The dataset writer: every sample of an ingest run, a merge of parts or an append goes into the shards here.

:class:`DatasetWriter` holds the journal, each split's shard sequence (:class:`SplitShards`, rolling by
:mod:`datakit.ingest.rolling`), the per-episode entries and the statistics, and :meth:`DatasetWriter.finalise`
writes ``quarantine.jsonl``, ``frames.parquet``, ``episodes.jsonl``, ``stats.json`` and, last, ``index.json``.
An episode reaches it as its :func:`episode_record` (everything recorded about it but where its samples
went) with its encoded samples — read live from the raw input, or from a committed part
(:mod:`datakit.ingest.parts`): one path, so one ingest and a merge of any number of parts write the
same bytes.
"""

from __future__ import annotations

import threading
import time
from bisect import bisect_right
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from datakit.errors import StrictModeError
from datakit.formats.base import NOT_READ_KEYS
from datakit.ingest.config import IngestConfig
from datakit.ingest.episode import EpisodeResult
from datakit.ingest.journal import Journal, ResumePlan, iter_journal, restart_journal
from datakit.ingest.records import episode_records_writer
from datakit.ingest.rolling import fits, full
from datakit.ingest.splits import SPLITS
from datakit.outputs import fsync_dir
from datakit.safejson import write_json_atomic
from datakit.schema import CAMERAS, DATASET_SCHEMA_VERSION
from datakit.store.frames import Col, write_frames
from datakit.store.index import DatasetPaths, EpisodeEntry
from datakit.store.quarantine import Quarantine
from datakit.store.shards import EncodedSample, ShardInfo, ShardWriter, close_shards
from datakit.store.stats import StatsAccumulator

__all__ = ["DatasetWriter", "SplitShards", "episode_record", "IngestSummary", "summary_from_index", "finish",
           "ProgressFn", "Item"]

ProgressFn = Callable[[int, int, int], None]   # (frames seen so far, episodes done, episodes total)
Item = tuple[dict[str, Any], list[EncodedSample], "memoryview | None"]   # (episode_record, samples, joined)



def episode_record(res: EpisodeResult, split: str) -> dict[str, Any]:
    """The journal's record of one episode, without where its samples go (``rows`` lack ``shard``/``position``).

    Args:
        res: the episode as :func:`datakit.ingest.episode.process_episode` returned it.
        split: the split the whole episode goes to.

    Returns:
        ``{"episode", "split", "samples", "digest", "entry", "stats", "rows", "quarantine"}``, JSON-ready.
    """
    town, weather = res.meta.get("town"), res.meta.get("weather")
    rows = [{**row, Col.SPLIT: split, Col.TOWN: town, Col.WEATHER: weather} for row in res.rows]
    entry = EpisodeEntry(split=split, town=town if isinstance(town, str) else None,
                         weather=weather if isinstance(weather, str) else None, source=res.source,
                         frames_seen=res.frames_seen, frames_ingested=len(res.samples),
                         quarantined="; ".join(res.problems) or None, missing=res.missing,
                         cameras=res.meta.get("cameras"), dt=res.meta.get("dt"),
                         geo_reference=res.meta.get("geo_reference"),
                         # say exactly what was not used
                         not_read={k: res.meta[k] for k in NOT_READ_KEYS if res.meta.get(k)})
    return {"episode": res.episode, "split": split, "samples": len(res.samples), "digest": res.digest,
            "entry": entry.to_dict(), "stats": res.stats, "rows": rows, "quarantine": res.quarantine}


# ---- shards of one split ------------------------------------------------------------------------
class SplitShards:
    """The shard sequence of one split: skips samples already in complete shards (resume), writes
    the rest, rolls to a new shard at the limits, and journals every finished shard."""

    def __init__(self, paths: DatasetPaths, split: str, completed: list[ShardInfo], cursor: int,
                 on_open: Callable[[str], None], on_done: Callable[[ShardInfo], None], max_samples: int,
                 max_bytes: int, fsync: bool, hash_in_thread: bool = False) -> None:
        self.paths, self.split, self.on_open, self.on_done = paths, split, on_open, on_done
        self.max_samples, self.max_bytes, self.fsync = max_samples, max_bytes, fsync
        self.hash_in_thread = hash_in_thread      # ShardWriter.hash_in_thread
        self.shards = list(completed)
        self._starts = [0]
        for s in completed:
            self._starts.append(self._starts[-1] + s.samples)
        self.cursor = cursor               # samples of this split seen so far (written or skipped)
        self._writer: ShardWriter | None = None
        self._current = ""
        self._number = len(self.shards)    # the next shard's number
        # full shards close (fsync, sidecar, rename) in a thread of their own while the next one is written;
        # they are journaled here, in order, as they finish (the merge of parts is bound by the disk otherwise)
        self._closer = ThreadPoolExecutor(1, thread_name_prefix=f"datakit-close-{split}") if fsync else None
        self._closing: deque[Future[list[ShardInfo]]] = deque()

    def add(self, samples: list[EncodedSample], episode: str,
            joined: memoryview | None = None) -> list[tuple[str, int]]:
        """Append an episode's samples; returns each one's (shard path relative to the dataset, position in
        the shard). The samples that go into one shard are written with one call; ``joined``
        is their blobs as one buffer when they came in one (EpisodeResult.joined)."""
        self._drain(block=False)
        placed: list[tuple[str, int]] = []
        i, n = 0, len(samples)
        offsets = [0]
        if joined is not None:
            for sample in samples:
                offsets.append(offsets[-1] + len(sample.blob))
        while i < n and self.cursor < self._starts[-1]:      # already in a complete shard (resume)
            j = bisect_right(self._starts, self.cursor) - 1
            placed.append((self.shards[j].path, self.cursor - self._starts[j]))
            self.cursor += 1
            i += 1
        while i < n:
            w = self._writer
            if w is not None and not fits(w.samples, w.bytes, len(samples[i].blob), self.max_samples, self.max_bytes):
                self.finish()
                w = None
            if w is None:
                path = self.paths.shard(self.split, self._number)
                self._number += 1
                self._current = path.relative_to(self.paths.root).as_posix()
                self.on_open(self._current)          # journaled before its first byte exists
                w = self._writer = ShardWriter(path, split=self.split, root=self.paths.root, fsync=self.fsync,
                                               hash_in_thread=self.hash_in_thread)
            start, size, end = w.samples, w.bytes, i   # the run that fits (datakit.ingest.rolling: the one rule)
            while end < n and (end == i or fits(start + end - i, size, len(samples[end].blob), self.max_samples,
                                                self.max_bytes)):
                size += len(samples[end].blob)
                end += 1
            w.add_run(samples[i:end], episode, None if joined is None else joined[offsets[i]:offsets[end]])
            placed += [(self._current, start + k) for k in range(end - i)]
            self.cursor += end - i
            i = end
            if full(w.samples, self.max_samples):
                self.finish()
        return placed

    def finish(self) -> None:
        """Close the open shard, if any (in the closing thread when there is one)."""
        if self._writer is None:
            return
        writer = self.detach()
        if self._closer is None:
            self.finished(close_shards([writer], sync_dir=False)[0])
        else:
            self._closing.append(self._closer.submit(close_shards, [writer], sync_dir=False))

    def _drain(self, block: bool) -> None:
        """Journal the shards the closing thread finished, in order (all of them when ``block``)."""
        while self._closing and (block or self._closing[0].done()):
            self.finished(self._closing.popleft().result()[0])

    def settle(self) -> None:
        """Wait for every full shard being closed and journal it; raises what closing raised."""
        self._drain(block=True)

    @property
    def writing(self) -> bool:
        """A shard is open."""
        return self._writer is not None

    def detach(self) -> ShardWriter:
        """Hand over the open shard to be closed elsewhere; :meth:`finished` takes its entry back."""
        writer, self._writer = self._writer, None
        assert writer is not None
        return writer

    def finished(self, info: ShardInfo) -> None:
        """Record a closed shard (journaled as complete)."""
        self.shards.append(info)
        self.on_done(info)

    def abandon(self) -> None:
        """Drop the open shard unfinished (after a write error); raises nothing. Full shards being closed
        finish (and are journaled) or fail (their ``.partial`` files stay, named by the journal for ``--resume``)."""
        while self._closing:
            try:
                self.finished(self._closing.popleft().result()[0])
            except Exception:  # noqa: BLE001 - the first error is the one reported
                pass
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.abort()
            except OSError:
                pass


class DatasetWriter:
    """The state of one run: the journal, each split's shard sequence, per-episode entries, statistics.

    In memory only what stays small per episode; frame rows and quarantine records go to the
    journal and are streamed into ``frames.parquet`` / ``quarantine.jsonl`` by :meth:`finalise`.
    """

    def __init__(self, cfg: IngestConfig, paths: DatasetPaths, plan: ResumePlan,
                 on_shard: Callable[[ShardInfo], None] | None, hash_in_thread: bool | None = None) -> None:
        """``hash_in_thread``: the shards' sha256 in threads beside the writes (None: with workers, whose main
        process is the serial part of the run; a merge, serial too, passes True)."""
        self.cfg, self.paths, self.on_shard = cfg, paths, on_shard
        self.episodes: dict[str, EpisodeEntry] = {}
        self.stats = {"all": StatsAccumulator(), **{s: StatsAccumulator() for s in SPLITS}}
        cursor = {s: 0 for s in SPLITS}
        for rec in plan.episodes:          # what a resumed run keeps
            self._absorb(rec)
            cursor[rec["split"]] += rec["samples"]
        restart_journal(paths, plan)     # before anything else is written: it marks the folder as ours
        write_json_atomic(paths.config, cfg.to_dict(), nan="refuse", fsync=cfg.fsync)
        self.journal = Journal(paths.journal)
        # with workers this process is the serial part of the run: its hashing may use another core;
        # with --workers 1 the whole run stays on one
        threaded = cfg.workers > 1 if hash_in_thread is None else hash_in_thread
        self.writers = {s: SplitShards(paths, s, plan.shards[s], cursor[s], self.journal.open_shard,
                                        self._shard_done, cfg.shard_samples, cfg.shard_bytes, cfg.fsync,
                                        hash_in_thread=threaded)
                        for s in SPLITS}
        self.frames_seen = sum(e.frames_seen for e in self.episodes.values())

    def _absorb(self, rec: dict[str, Any]) -> None:
        self.episodes[rec["episode"]] = EpisodeEntry.from_dict(rec["entry"])
        part = StatsAccumulator.from_state(rec["stats"])
        self.stats["all"].merge(part)
        self.stats[rec["split"]].merge(part)

    def _shard_done(self, info: ShardInfo) -> None:
        self.journal.shard(info)
        if self.on_shard is not None:
            self.on_shard(info)

    def write_episode(self, res: EpisodeResult, split: str) -> None:
        """Append one episode's samples to its split's shards and journal it."""
        self.write_record(episode_record(res, split), res.samples, res.joined)

    def write_record(self, rec: dict[str, Any], samples: list[EncodedSample],
                     joined: memoryview | None = None) -> None:
        """Append one episode (its :func:`episode_record` and samples, from a live read or a part) and journal it:
        the one path every sample takes into the shards, so one ingest and a merge of parts write the same bytes."""
        where = self.writers[rec["split"]].add(samples, rec["episode"], joined)
        rows = [{**row, Col.SHARD: shard, Col.POSITION: position} for row, (shard, position) in zip(rec["rows"], where)]
        rec = {**rec, "rows": rows}
        self.journal.episode(rec)
        self._absorb(rec)
        self.frames_seen += rec["entry"]["frames_seen"]

    def write_all(self, items: Iterator[Item], start: int, total: int, progress: ProgressFn | None) -> None:
        """Write episodes ``start``, ``start + 1``, … in order; on a failure (an error, Ctrl-C) drop the open
        shards, then raise: the journal names them, so ``--resume`` writes them again in full. (Closing them would
        journal a short shard as complete, and the resumed dataset would differ from an uninterrupted one.)"""
        if progress is not None:
            progress(self.frames_seen, start, total)
        try:
            for n, (rec, samples, joined) in enumerate(items, start + 1):
                self.write_record(rec, samples, joined)
                if progress is not None:
                    progress(self.frames_seen, n, total)
        except BaseException:
            self.close_shards(quiet=True)          # the disk may be full: nothing here masks the error
            raise

    def close_shards(self, quiet: bool = False) -> None:
        """Finish every split's open shard and close the journal (also after a failure; idempotent).

        Args:
            quiet: after a write error: drop the open shards (their ``.partial`` files are removed;
                the journal lists them, so ``--resume`` writes them again) and raise nothing.
        """
        try:
            if quiet:
                for w in self.writers.values():
                    w.abandon()
            else:   # every split's last shard at once: one wait for the disk (close_shards)
                for w in self.writers.values():
                    w.settle()
                open_ = [w for w in self.writers.values() if w.writing]
                for w, info in zip(open_, close_shards([w.detach() for w in open_])):
                    w.finished(info)
        except OSError:
            if not quiet:
                raise
        finally:
            try:
                self.journal.close()
            except OSError:
                if not quiet:
                    raise

    def close_shards_behind(self) -> Callable[[], None]:
        """Start closing every split's last shard in a thread (their fsyncs wait for the disk while
        :meth:`finalise` writes the other files); the function returned waits for it,
        journals the shards and closes the journal, raising what closing raised."""
        for w in self.writers.values():      # the full shards still closing come first in the journal
            w.settle()
        splits = [w for w in self.writers.values() if w.writing]
        writers = [w.detach() for w in splits]
        outcome: dict[str, Any] = {}

        def close() -> None:
            try:
                outcome["infos"] = close_shards(writers, sync_dir=False)
            except BaseException as e:  # noqa: BLE001 - re-raised by the caller's wait
                outcome["error"] = e
        thread = threading.Thread(target=close, name="datakit-close-shards")
        thread.start()

        def wait() -> None:
            thread.join()
            try:
                if "error" in outcome:
                    raise outcome["error"]
                for w, info in zip(splits, outcome["infos"]):
                    w.finished(info)
            finally:
                self.journal.close()
        return wait

    def finalise(self, shards_closed: Callable[[], None] = lambda: None) -> tuple[dict[str, Any], int]:
        """Write quarantine.jsonl, frames.parquet, stats.json and, last, index.json; drop the journal.

        Args:
            shards_closed: waits for the shards to be complete (:meth:`close_shards_behind`), called
                before ``index.json`` is written (and when writing the other files fails).

        Returns:
            The index, and the number of quarantine records.
        """
        paths = self.paths
        try:
            # one pass over the journal, in episode order: quarantine records, episodes.jsonl, frame rows
            with Quarantine(paths.quarantine) as quarantine, episode_records_writer(paths.episodes) as add_episode:
                def frame_rows() -> Iterator[dict[str, Any]]:
                    for _, rec in iter_journal(paths.journal):
                        if rec.get("kind") == "episode":
                            for q in rec["quarantine"]:
                                quarantine.add(q)
                            add_episode(rec)
                            yield from rec["rows"]
                ingested = write_frames(paths.frames, frame_rows())
            write_json_atomic(paths.stats, {"schema_version": DATASET_SCHEMA_VERSION, **self.stats["all"].summary(),
                                     "splits": {s: self.stats[s].summary() for s in SPLITS}},
                              nan="refuse", fsync=self.cfg.fsync)
        except BaseException:
            try:
                shards_closed()           # the shards stay complete (and journaled) for --resume
            except OSError:
                pass                      # the first error is the one to report
            raise
        shards_closed()
        entries = self.episodes.values()
        seen = sum(e.frames_seen for e in entries)
        assert seen == ingested + quarantine.frames, (seen, ingested, quarantine.frames)
        assert ingested == sum(e.frames_ingested for e in entries)
        shards = [s for split in SPLITS for s in self.writers[split].shards]
        splits = {s: {"episodes": sum(1 for e in entries if e.split == s),
                      "frames": sum(e.frames_ingested for e in entries if e.split == s)} for s in SPLITS}
        index = {"schema_version": DATASET_SCHEMA_VERSION, "config": self.cfg.to_dict(runtime=False),
                 "frames_seen": seen, "frames_ingested": ingested, "frames_quarantined": quarantine.frames,
                 "episodes": {k: e.to_dict() for k, e in self.episodes.items()}, "splits": splits,
                 "shards": [s.to_dict() for s in shards]}
        if self.cfg.fsync:       # the shards' renames, durable before the index that lists them
            fsync_dir(paths.shards)
        # last: its presence marks a complete dataset
        write_json_atomic(paths.index, index, nan="refuse", fsync=self.cfg.fsync)
        paths.journal.unlink()
        return index, quarantine.records


# ---- the end of a run -----------------------------------------------------------------------------


@dataclass
class IngestSummary:
    """What one ingest run produced."""

    out: Path
    frames_seen: int
    frames_ingested: int
    frames_quarantined: int
    episodes: int
    episodes_quarantined: int            # whole episodes quarantined
    shards: int
    splits: dict[str, dict[str, int]]    # split → {"episodes", "frames"}
    seconds: float
    resumed_from: int | None = None      # episode index a resumed run restarted at
    warnings: list[str] = field(default_factory=list)

    def line(self) -> str:
        """The one-line summary the CLI prints."""
        q = self.frames_quarantined
        where = f" (see {self.out / 'quarantine.jsonl'})" if q else ""
        return (f"ingested {self.frames_ingested:,} frames, quarantined {q:,}{where}; "
                f"seen {self.frames_seen:,} = {self.frames_ingested:,} + {q:,} in {self.episodes:,} "
                f"episodes, {self.shards:,} shards → {self.out}")


def summary_from_index(out: Path, index: dict[str, Any], seconds: float) -> IngestSummary:
    """The summary of a finished dataset (what its ``index.json`` counts)."""
    eps = index["episodes"]
    return IngestSummary(out=out, frames_seen=index["frames_seen"], frames_ingested=index["frames_ingested"],
                         frames_quarantined=index["frames_quarantined"], episodes=len(eps),
                         episodes_quarantined=sum(1 for e in eps.values() if e["quarantined"]),
                         shards=len(index["shards"]), splits=index["splits"], seconds=seconds)


def finish(run: DatasetWriter, t0: float, warnings: list[str], resumed_from: int | None) -> IngestSummary:
    """Finalise the run (the last shards close while the other files are written, then the index) and summarise it.

    Raises:
        StrictModeError: ``strict`` and something was quarantined (everything is written first).
    """
    cfg = run.cfg
    index, quarantined = run.finalise(run.close_shards_behind())
    summary = summary_from_index(cfg.out, index, time.perf_counter() - t0)
    summary.resumed_from = resumed_from
    summary.warnings = warnings + _holdout_warnings(cfg, index["episodes"]) + _nominal_warnings(index["episodes"])
    if cfg.strict and quarantined:
        raise StrictModeError(f"--strict: {index['frames_quarantined']:,} frame(s) quarantined "
                              f"({summary.episodes_quarantined} whole episode(s)); see {run.paths.quarantine}")
    return summary


def _nominal_warnings(episodes: dict[str, dict[str, Any]]) -> list[str]:
    """Kept episodes whose front camera mount is nominal: said now, not first when ``drive`` refuses them."""
    from datakit.formats.cameras import PRESETS, is_nominal

    front = CAMERAS[0]
    n = sum(1 for e in episodes.values() if not e.get("quarantined")
            and isinstance((e.get("cameras") or {}).get(front), dict) and is_nominal(e["cameras"][front]))
    if not n:
        return []
    return [f"{n} episode(s) have a nominal {front} mount (the raw format does not log it): datakit show, drive "
            f"and the CARLA agent refuse them; ingest with --camera-preset {'|'.join(PRESETS)} or --camera "
            f"{front}:x,y,z,roll,pitch,yaw,fov for the producer's mount (docs/formats.md § Camera mounts)"]


def _holdout_warnings(cfg: IngestConfig, episodes: dict[str, dict[str, Any]]) -> list[str]:
    """Held-out values that matched no episode (likely a typo: val would miss them)."""
    if cfg.split_by is None:
        return []
    seen = {str(e[cfg.split_by]) for e in episodes.values() if e.get(cfg.split_by) is not None}
    return [f"--holdout {v!r} matched no episode's {cfg.split_by} (found: {', '.join(sorted(seen))})"
            for v in cfg.holdout if v not in seen]
