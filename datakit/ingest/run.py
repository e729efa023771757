"""`datakit ingest`: raw logs → validated frames, quarantine, derived targets, WebDataset shards and index.

The run, top-down (``docs/dataset-format.md`` describes the output):

1. list the episodes of the raw root with a :class:`~datakit.formats.base.Reader`, assign each to
   train or val (:mod:`datakit.ingest.splits`) — whole episodes, never split;
2. per episode, possibly in a worker process (:func:`process_episode`): read it, validate every
   frame (:func:`datakit.ingest.validation.validate_episode`), quarantine the bad frames (or the whole
   episode), derive targets from the valid frames in order (:func:`datakit.ingest.targets.compute_targets`),
   and lay each sample out as tar bytes (:func:`datakit.store.shards.encode_sample`);
3. in the main process, in episode order: append samples to the split's shard, rolling to a new
   shard at ``shard_samples`` samples or about ``shard_bytes`` bytes, and journal progress;
4. write ``quarantine.jsonl``, ``frames.parquet``, ``stats.json`` and, last, ``index.json``.

Because episodes are consumed in a fixed order and every byte of a sample is a function of the
input, shards are byte-identical whatever ``workers`` is. Shards appear under their final name
only when complete; the journal (``.ingest-journal.jsonl``) records finished episodes and shards,
so ``resume`` keeps every complete shard, restarts from the episode that began the first
incomplete shard of any split, and ends with exactly the output of an uninterrupted run.
"""

from __future__ import annotations

import fnmatch
import json
import threading
import time
from bisect import bisect_right
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

from datakit.logs import logs_summary
from datakit.errors import ConfigError, DatakitError, InputNotFoundError, OutputNotWritableError, StrictModeError
from datakit.formats.base import NOT_READ_KEYS
from datakit.formats.detect import AUTO, build_reader, detect_format
from datakit.ingest.config import IngestConfig
from datakit.ingest.episode import DIGEST_PREFIX, EpisodeResult, content_digest, episode_results
from datakit.ingest.journal import (Journal, ResumePlan, clean_shards_dir, iter_journal, journal_files, plan_resume,
                                    restart_journal)
from datakit.limits import Limits
from datakit.outputs import check_apart, output_lock, refuse_foreign, temporaries, write_failures
from datakit.safejson import JSONDecodeProblem, read_json_file, write_json_atomic
from datakit.ingest.splits import SPLITS, TRAIN, split_by_field, split_by_fraction
from datakit.schema import CAMERAS, DATASET_SCHEMA_VERSION
from datakit.store.frames import Col, write_frames
from datakit.store.index import DatasetPaths, EpisodeEntry, load_index
from datakit.store.quarantine import Quarantine
from datakit.store.shards import PARTIAL_SUFFIX, EncodedSample, ShardInfo, ShardWriter, close_shards
from datakit.store.stats import StatsAccumulator

__all__ = ["IngestSummary", "ingest"]

ProgressFn = Callable[[int, int, int], None]   # (frames seen so far, episodes done, episodes total)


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


# ---- shards of one split ------------------------------------------------------------------------

class _SplitShards:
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

    def add(self, samples: list[EncodedSample], episode: str,
            joined: memoryview | None = None) -> list[tuple[str, int]]:
        """Append an episode's samples; returns each one's (shard path relative to the dataset, position in
        the shard). The samples that go into one shard are written with one call; ``joined``
        is their blobs as one buffer when they came in one (EpisodeResult.joined)."""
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
            if w is not None and w.samples and w.bytes + len(samples[i].blob) > self.max_bytes:
                self.finish()
                w = None
            if w is None:
                path = self.paths.shard(self.split, len(self.shards))
                self._current = path.relative_to(self.paths.root).as_posix()
                self.on_open(self._current)          # journaled before its first byte exists
                w = self._writer = ShardWriter(path, split=self.split, root=self.paths.root, fsync=self.fsync,
                                               hash_in_thread=self.hash_in_thread)
            start, size, end = w.samples, w.bytes, i   # the run that fits: up to max_samples and about max_bytes
            while end < n and start + end - i < self.max_samples and (end == i or size + len(samples[end].blob)
                                                                        <= self.max_bytes):
                size += len(samples[end].blob)
                end += 1
            w.add_run(samples[i:end], episode, None if joined is None else joined[offsets[i]:offsets[end]])
            placed += [(self._current, start + k) for k in range(end - i)]
            self.cursor += end - i
            i = end
            if w.samples >= self.max_samples:
                self.finish()
        return placed

    def finish(self) -> None:
        """Close the open shard, if any."""
        if self._writer is not None:
            self.finished(self.detach().close())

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
        """Drop the open shard unfinished (after a write error); raises nothing."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.abort()
            except OSError:
                pass


def _owned_files(paths: DatasetPaths) -> set[Path] | None:
    """The files at ``paths`` datakit can prove it wrote, or None when nothing marks the folder as
    one of its datasets (delete only what is listed in our own index or journal, under
    our own names)."""
    marked, owned = False, set()
    if paths.index.exists():
        try:   # the raw document, not load_index: an edited index still marks the folder, its names are checked below
            index = read_json_file(paths.index, str(paths.index))
            listed = [rel for s in index["shards"] for rel in (s.get("path"), s.get("offsets"))]
        except (JSONDecodeProblem, OSError, AttributeError, TypeError, KeyError):
            listed = []      # an unreadable index proves nothing about the shards
        else:
            marked = True
        for rel in listed:
            own = paths.own_shard_file(rel) if isinstance(rel, str) else None
            if own is not None:
                owned |= {own, own.with_name(own.name + PARTIAL_SUFFIX)}
    if paths.journal.exists():
        marked = True
        owned |= journal_files(paths)
    if not marked:
        return None
    owned |= {q for p in paths.fixed for q in (p, *temporaries(p))}
    if paths.shards.is_dir():    # a worker's spill file of a killed run (episode.py, `.spill-<pid>-<episode>`)
        owned |= {p for p in paths.shards.glob(".spill-*" + PARTIAL_SUFFIX)}
    return owned


def _create_output(cfg: IngestConfig, paths: DatasetPaths) -> None:
    """Check the output against the input and create it (before anything else touches it)."""
    out = cfg.out
    check_apart(out, {"the raw input": cfg.raw})
    if out.exists() and not out.is_dir():
        raise OutputNotWritableError(f"{out}: exists and is not a directory; choose another --out")
    try:
        paths.shards.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test{PARTIAL_SUFFIX}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OutputNotWritableError(f"{out}: cannot write the dataset here ({e.strerror or e}); "
                                     f"choose a writable --out") from e


def _prepare_output(cfg: IngestConfig, paths: DatasetPaths, order: list[str]) -> ResumePlan:
    """Clear or resume what datakit wrote in the (created, locked) output.

    Returns:
        The resume plan (empty for a fresh run).
    """
    out = cfg.out
    present, owned = paths.present(), _owned_files(paths)
    if owned is None:       # not one of our datasets: anything where we would write is the user's
        refuse_foreign(out, present, "write a dataset there")
        return ResumePlan()
    action = "resume the run there" if cfg.resume else "replace the dataset there"
    refuse_foreign(out, [p for p in present if p not in owned], action)
    if cfg.overwrite:
        for p in present:
            p.unlink()
        return ResumePlan()
    if cfg.resume and paths.journal.exists():
        try:
            stored = json.loads(paths.config.read_text()) if paths.config.exists() else None
        except (OSError, ValueError, RecursionError) as e:
            raise ConfigError(f"cannot resume {out}: {paths.config.name} is unreadable ({e}); use --overwrite") from e
        now = cfg.to_dict(runtime=False)
        if isinstance(stored, dict) and "limits" not in stored:      # written before limits existed: the defaults
            stored = {**stored, "limits": Limits().to_dict()}
        if not isinstance(stored, dict) or {k: stored.get(k) for k in now} != now:
            changed = sorted(k for k in now if not isinstance(stored, dict) or stored.get(k) != now[k])
            raise ConfigError(f"cannot resume {out}: options differ from the interrupted run "
                              f"({', '.join(changed)}); rerun with the same options or use --overwrite")
        plan = plan_resume(paths, order)
        _check_unchanged(cfg, plan)
        clean_shards_dir([p for p in present if p.parent == paths.shards],
                         [s for v in plan.shards.values() for s in v], paths.root)
        return plan
    what = "an unfinished ingest run" if paths.journal.exists() else "a dataset"
    raise OutputNotWritableError(f"{out}: already holds {what}; pass --resume to continue it "
                                 f"or --overwrite to replace it")


def _check_unchanged(cfg: IngestConfig, plan: ResumePlan) -> None:
    """Refuse a resume whose kept episodes' raw input changed since the interrupted run (their
    content digests differ from the journal's): the kept shards would be stale."""
    reader = build_reader(cfg.format, cfg.reader_options, cfg.limits)
    changed = []
    for rec in plan.episodes:
        if not str(rec.get("digest") or "").startswith(DIGEST_PREFIX):
            continue                      # no digest, or one of a datakit before DIGEST_PREFIX: nothing to compare
        try:
            now = content_digest(reader.read_episode(cfg.raw, rec["episode"]), None, cfg.limits)
        except Exception:  # noqa: BLE001 - unreadable now: it changed (it was read before)
            now = ""
        if now != rec["digest"]:
            changed.append(rec["episode"])
    if changed:
        shown = ", ".join(changed[:5]) + (f" … ({len(changed)} in all)" if len(changed) > 5 else "")
        raise ConfigError(f"cannot resume {cfg.out}: the raw input of {len(changed)} episode(s) already written "
                          f"changed since the interrupted run ({shown}: content digest differs); "
                          f"rerun with --overwrite to ingest the input as it is now")


# ---- the run ------------------------------------------------------------------------------------

class _Run:
    """The state of one run: the journal, each split's shard sequence, per-episode entries, statistics.

    In memory only what stays small per episode; frame rows and quarantine records go to the
    journal and are streamed into ``frames.parquet`` / ``quarantine.jsonl`` by :meth:`finalise`.
    """

    def __init__(self, cfg: IngestConfig, paths: DatasetPaths, plan: ResumePlan,
                 on_shard: Callable[[ShardInfo], None] | None) -> None:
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
        self.writers = {s: _SplitShards(paths, s, plan.shards[s], cursor[s], self.journal.open_shard,
                                        self._shard_done, cfg.shard_samples, cfg.shard_bytes, cfg.fsync,
                                        hash_in_thread=cfg.workers > 1)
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
        town, weather = res.meta.get("town"), res.meta.get("weather")
        where = self.writers[split].add(res.samples, res.episode, res.joined)
        rows = [{**row, Col.SPLIT: split, Col.TOWN: town, Col.WEATHER: weather, Col.SHARD: shard,
                 Col.POSITION: position} for row, (shard, position) in zip(res.rows, where)]
        entry = EpisodeEntry(split=split, town=town if isinstance(town, str) else None,
                             weather=weather if isinstance(weather, str) else None, source=res.source,
                             frames_seen=res.frames_seen, frames_ingested=len(res.samples),
                             quarantined="; ".join(res.problems) or None, missing=res.missing,
                             cameras=res.meta.get("cameras"), dt=res.meta.get("dt"),
                             geo_reference=res.meta.get("geo_reference"),
                             # say exactly what was not used
                             not_read={k: res.meta[k] for k in NOT_READ_KEYS if res.meta.get(k)})
        rec = {"episode": res.episode, "split": split, "samples": len(res.samples), "digest": res.digest,
               "entry": entry.to_dict(), "stats": res.stats, "rows": rows, "quarantine": res.quarantine}
        self.journal.episode(rec)
        self._absorb(rec)
        self.frames_seen += res.frames_seen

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
        splits = [w for w in self.writers.values() if w.writing]
        writers = [w.detach() for w in splits]
        outcome: dict[str, Any] = {}

        def close() -> None:
            try:
                outcome["infos"] = close_shards(writers)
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
            with Quarantine(paths.quarantine) as quarantine:    # streamed from the journal, episode order
                def frame_rows() -> Iterator[dict[str, Any]]:
                    for _, rec in iter_journal(paths.journal):
                        if rec.get("kind") == "episode":
                            for q in rec["quarantine"]:
                                quarantine.add(q)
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
        write_json_atomic(paths.index, index, nan="refuse", fsync=self.cfg.fsync)   # last: its presence marks a complete dataset
        paths.journal.unlink()
        return index, quarantine.records


def _summary_from_index(out: Path, index: dict[str, Any], seconds: float) -> IngestSummary:
    eps = index["episodes"]
    return IngestSummary(out=out, frames_seen=index["frames_seen"], frames_ingested=index["frames_ingested"],
                         frames_quarantined=index["frames_quarantined"], episodes=len(eps),
                         episodes_quarantined=sum(1 for e in eps.values() if e["quarantined"]),
                         shards=len(index["shards"]), splits=index["splits"], seconds=seconds)


def _episode_order(cfg: IngestConfig) -> list[str]:
    """Resolve ``format=auto`` and list the episodes of the raw root, in output order."""
    if not cfg.raw.exists():
        raise InputNotFoundError(f"{cfg.raw}: raw-log folder does not exist")
    if cfg.format == AUTO:   # resolved before config.json is written, so a resume compares formats
        cfg.format = detect_format(cfg.raw, AUTO)[1].format
    reader = build_reader(cfg.format, cfg.reader_options, cfg.limits)
    order = reader.list_episodes(cfg.raw)
    if not order:
        raise InputNotFoundError(f"{cfg.raw}: no episodes found for format {cfg.format!r} "
                                 f"({reader.detect(cfg.raw).reason})")
    return order


@logs_summary
def ingest(cfg: IngestConfig, progress: ProgressFn | None = None,
           on_shard: Callable[[ShardInfo], None] | None = None) -> IngestSummary:
    """Run ingest: raw logs in ``cfg.raw`` → a dataset directory in ``cfg.out``.

    Args:
        cfg: the run's options.
        progress: called once at the start (with what a resume restored) and after each episode,
            with (frames seen, episodes done, episodes total).
        on_shard: called after each shard is complete under its final name.

    Returns:
        The counts of the run (also stored in ``index.json``).

    Raises:
        InputNotFoundError: ``cfg.raw`` is missing or holds no episode.
        OutputNotWritableError: ``cfg.out`` cannot be written, or already holds a dataset
            (without ``resume``/``overwrite``).
        ConfigError: ``resume`` with options or input different from the interrupted run.
        StrictModeError: ``cfg.strict`` and something was quarantined (the dataset and its
            quarantine file are written first).
    """
    t0 = time.perf_counter()
    order = _episode_order(cfg)
    paths = DatasetPaths(cfg.out)
    if cfg.resume and paths.index.exists() and not paths.journal.exists():   # finished already
        return _summary_from_index(cfg.out, load_index(cfg.out), time.perf_counter() - t0)
    _create_output(cfg, paths)
    with output_lock(cfg.out, "ingest"):      # a second run of the same --out fails here, naming this one
        with write_failures(cfg.out, "the dataset", "continue with --resume"):   # disk full, quota, permissions
            return _ingest_locked(cfg, paths, order, t0, progress, on_shard)


def _ingest_locked(cfg: IngestConfig, paths: DatasetPaths, order: list[str], t0: float,
                   progress: ProgressFn | None, on_shard: Callable[[ShardInfo], None] | None) -> IngestSummary:
    # open the run: output cleared or resumed, config written, journal restarted
    plan = _prepare_output(cfg, paths, order)
    run = _Run(cfg, paths, plan, on_shard)
    pinned = {e for e in order if any(fnmatch.fnmatchcase(e, p) for p in cfg.train_only)}
    by_fraction = split_by_fraction([e for e in order if e not in pinned], cfg.val_fraction, cfg.split_seed) \
        if cfg.split_by is None else {}
    by_fraction.update({e: TRAIN for e in pinned})
    if progress is not None:
        progress(run.frames_seen, plan.start, len(order))

    # write the episodes, in order, as the readers (maybe in workers) finish them
    validation = replace(cfg.validation, keep_bytes=True, limits=cfg.limits)
    results = episode_results(lambda: build_reader(cfg.format, cfg.reader_options, cfg.limits), cfg.raw,
                              order[plan.start:], validation, cfg.targets, cfg.workers, cfg.prefetch,
                              paths.shards)
    try:
        for n, res in enumerate(results, plan.start + 1):
            split = (split_by_field(res.meta, cfg.split_by, cfg.holdout)
                     if cfg.split_by is not None and res.episode not in pinned else by_fraction[res.episode])
            run.write_episode(res, split)
            if progress is not None:
                progress(run.frames_seen, n, len(order))
    except OSError as e:
        if not isinstance(e, DatakitError):
            run.close_shards(quiet=True)      # the disk may be full: do not let closing mask the error
        run.close_shards()
        raise
    except BaseException:
        run.close_shards()
        raise

    # finalise: frames, quarantine, stats while the last shards close, then the index that marks the dataset complete
    index, quarantined = run.finalise(run.close_shards_behind())
    summary = _summary_from_index(cfg.out, index, time.perf_counter() - t0)
    summary.resumed_from = plan.start if cfg.resume else None
    summary.warnings = plan.warnings + _holdout_warnings(cfg, index["episodes"]) + _nominal_warnings(index["episodes"])
    if cfg.strict and quarantined:
        raise StrictModeError(f"--strict: {index['frames_quarantined']:,} frame(s) quarantined "
                              f"({summary.episodes_quarantined} whole episode(s)); see {paths.quarantine}")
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
