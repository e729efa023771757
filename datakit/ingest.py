"""`datakit ingest`: raw logs → validated frames, quarantine, derived targets, WebDataset shards and index.

The run, top-down (``docs/dataset-format.md`` describes the output):

1. list the episodes of the raw root with a :class:`~datakit.formats.base.Reader`, assign each to
   train or val (:mod:`datakit.splits`) — whole episodes, never split;
2. per episode, possibly in a worker process (:func:`process_episode`): read it, validate every
   frame (:func:`datakit.validation.validate_episode`), quarantine the bad frames (or the whole
   episode), derive targets from the valid frames in order (:func:`datakit.targets.compute_targets`),
   and lay each sample out as tar bytes (:func:`datakit.shards.encode_sample`);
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

import json
import multiprocessing as mp
import os
import time
from bisect import bisect_right
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterator

from datakit.dataset import (
    DatasetPaths,
    Quarantine,
    StatsAccumulator,
    load_index,
    sample_numeric_fields,
    write_frames,
    write_json,
)
from datakit.errors import (
    ConfigError,
    DatakitError,
    InputNotFoundError,
    OutputNotWritableError,
    SchemaError,
    StrictModeError,
    WorkerCrashError,
)
from datakit.formats import READERS
from datakit.formats.detect import AUTO, build_reader, detect_format, reader_config
from datakit.formats.base import Reader, RawEpisode
from datakit.journal import Journal, ResumePlan, clean_shards_dir, iter_journal, plan_resume, restart_journal
from datakit.schema import DATASET_SCHEMA_VERSION, IMAGE_MEMBERS, JSON_MEMBER, F, S, T, sample_key
from datakit.shards import (
    PARTIAL_SUFFIX,
    EncodedSample,
    ShardInfo,
    ShardWriter,
    encode_sample,
)
from datakit.splits import SPLIT_FIELDS, SPLITS, split_by_field, split_by_fraction
from datakit.targets import TargetsConfig, compute_targets
from datakit.validation import ValidationConfig, validate_episode

__all__ = ["IngestConfig", "IngestSummary", "EpisodeResult", "process_episode", "ingest", "parse_bytes"]

# Options that change how a run goes, not what it writes: left out of index.json's config.
_RUNTIME_FIELDS = ("workers", "prefetch", "fsync", "strict", "resume", "overwrite")
_ACTION_FIELDS = ("resume", "overwrite")             # not even recorded in config.json
_SAMPLE_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False)   # compact, NaN refused
# Reader metadata listing source content that has no place in the dataset (docs/formats.md).
NOT_READ_KEYS = ("unmapped_sensors", "unmapped_keys", "ignored_files")


@dataclass
class IngestConfig:
    """Options of one ingest run (``datakit ingest RAW --out DATASET``)."""

    raw: Path                            # raw-log root (a folder of episode folders, or one episode)
    out: Path                            # dataset directory to write
    format: str = "native"               # raw layout, a key of datakit.formats.READERS, or "auto" (detect)
    workers: int = 1                     # processes reading/validating episodes (1 = in-process)
    prefetch: int = 2                    # episodes in flight per worker (bounds memory)
    shard_samples: int = 1000            # samples per shard, at most
    shard_bytes: int = 512 * 2**20       # bytes per shard, about (a sample never straddles shards)
    val_fraction: float = 0.1            # share of episodes in val (seeded hash rank), in [0, 1)
    split_seed: int = 0                  # seed of the fraction split
    split_by: str | None = None          # "town" | "weather": hold out episodes by this episode.json field
    holdout: tuple[str, ...] = ()        # values of split_by that go to val
    strict: bool = False                 # any quarantine makes the run fail (after writing everything)
    resume: bool = False                 # continue an interrupted run in `out`
    overwrite: bool = False              # replace an existing dataset in `out`
    fsync: bool = True                   # fsync each shard before renaming it (crash safety)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    # options of the raw reader by format, e.g. {"collector": {"rotate_images": 90}} (docs/formats.md)
    reader_options: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.raw, self.out = Path(self.raw), Path(self.out)
        if isinstance(self.validation, dict):
            self.validation = ValidationConfig(**self.validation)
        if isinstance(self.targets, dict):
            self.targets = TargetsConfig(**self.targets)
        if isinstance(self.holdout, str):
            self.holdout = tuple(v.strip() for v in self.holdout.split(",") if v.strip())
        self.holdout = tuple(str(v) for v in self.holdout)
        if self.format != AUTO and self.format not in READERS:
            raise ConfigError(f"format must be one of {AUTO}, {', '.join(sorted(READERS))}, got {self.format!r}")
        for name, options in self.reader_options.items():
            reader_config(name, options)   # raises ConfigError naming a bad option
        for name in ("workers", "prefetch", "shard_samples", "shard_bytes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
        if not (isinstance(self.val_fraction, (int, float)) and 0 <= self.val_fraction < 1):
            raise ConfigError(f"val_fraction must be a number in [0, 1), got {self.val_fraction!r}")
        if not isinstance(self.split_seed, int) or isinstance(self.split_seed, bool):
            raise ConfigError(f"split_seed must be an integer, got {self.split_seed!r}")
        if self.split_by is not None and self.split_by not in SPLIT_FIELDS:
            raise ConfigError(f"split_by must be one of {', '.join(SPLIT_FIELDS)}, got {self.split_by!r}")
        if self.split_by is not None and not self.holdout:
            raise ConfigError(f"split_by={self.split_by!r} needs holdout values (e.g. --holdout Town02)")
        if self.holdout and self.split_by is None:
            raise ConfigError("holdout needs split_by (town or weather) to say which field it names")
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite exclude each other: continue a run, or replace it")

    def to_dict(self, runtime: bool = True) -> dict[str, Any]:
        """The resolved config as JSON-ready data; ``runtime=False`` keeps only what shapes the output."""
        d: dict[str, Any] = {}
        for f in fields(self):
            if f.name in _ACTION_FIELDS or (not runtime and f.name in _RUNTIME_FIELDS) or f.name == "out":
                continue
            value = getattr(self, f.name)
            if f.name == "raw":
                value = str(value.resolve())
            elif f.name == "validation":
                value = {k: v for k, v in asdict(value).items() if k not in ("keep_bytes", "keep_segmentation")}
            elif f.name == "targets":
                value = value.to_dict()
            d[f.name] = value
        return json.loads(json.dumps(d))   # tuples → lists, exactly as it reads back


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


@dataclass
class EpisodeResult:
    """One episode ready to be written: samples in frame order plus everything recorded about it."""

    episode: str
    source: str
    meta: dict[str, Any]
    frames_seen: int
    samples: list[EncodedSample]          # valid frames, laid out as tar bytes
    rows: list[dict[str, Any]]            # frames.parquet fields known here, aligned with samples
    quarantine: list[dict[str, Any]]      # frame records, or one episode record
    stats: dict[str, Any]                 # StatsAccumulator state of the valid frames
    problems: list[str] = field(default_factory=list)   # episode-level: quarantined whole
    missing: list[str] = field(default_factory=list)    # sensors the source lacks (RawEpisode.missing)
    spill: tuple[str, list[tuple[str, int, int, dict[str, tuple[int, int]]]]] | None = None
    # ^ set by a worker: the samples' bytes are in this file, (key, offset, size, members) each


# ---- one episode (runs in a worker) -------------------------------------------------------------

def _episode_dt(meta: dict[str, Any]) -> float:
    dt = meta.get("dt")
    if dt is None and meta.get("fps"):
        dt = 1.0 / float(meta["fps"])
    return dt  # type: ignore[return-value]  # validated by compute_targets


def _quarantined_episode(episode: str, source: str, meta: dict[str, Any], frames: int,
                         problems: list[str]) -> EpisodeResult:
    record = Quarantine.episode_record(episode, source, "; ".join(problems), problems, frames)
    return EpisodeResult(episode=episode, source=source, meta=meta, frames_seen=frames, samples=[],
                         rows=[], quarantine=[record], stats=StatsAccumulator().to_state(),
                         problems=problems)


def process_episode(reader: Reader, root: Path, episode: str, validation: ValidationConfig,
                    targets_cfg: TargetsConfig) -> EpisodeResult:
    """Read, validate, label and encode one episode (pure: same input → same result).

    Targets are computed over the sequence of *valid* frames in frame order: a quarantined frame
    in the middle of an episode simply is not a point of the future path; a timestamp gap longer
    than ``targets_cfg.max_gap_frames`` frame periods ends the path there (waypoints beyond it are
    masked invalid), and time-based waypoints use the logged timestamps, so gaps are exact.

    Args:
        reader: the raw-format reader.
        root: the raw root given to ``reader.list_episodes``.
        episode: the episode id.
        validation: validation options (``keep_bytes`` is forced on: the bytes validated are the
            bytes written).
        targets_cfg: how targets are derived.

    Returns:
        The episode's samples, frame rows, quarantine records and statistics.
    """
    if "." in episode:
        return _quarantined_episode(episode, str(Path(root) / episode), {}, 0,
                                    [f"{episode}: episode id must not contain '.' (WebDataset splits keys at dots)"])
    try:
        ep: RawEpisode = reader.read_episode(root, episode)
    except (DatakitError, OSError) as e:
        return _quarantined_episode(episode, str(Path(root) / episode), {}, 0,
                                    [f"{episode}: cannot be read ({e})"])
    meta = ep.meta if isinstance(ep.meta, dict) else {}
    verdict = validate_episode(ep, validation)
    if not verdict.ok:
        return _quarantined_episode(episode, ep.source, meta, verdict.frames_seen, verdict.problems)

    quarantine: list[dict[str, Any]] = []
    valid = []
    keys: set[str] = set()
    for raw, v in zip(ep.frames, verdict.frames):
        key = sample_key(episode, raw.frame)
        if v.ok and key in keys:   # the reader yields one frame per index; guard the tar anyway
            v.add(raw.source, f"frame index {raw.frame} occurs twice in the episode")
        if not v.ok:
            quarantine.append(Quarantine.frame_record(episode, raw.frame, v.file, v.reason, v.problems))
            continue
        keys.add(key)
        valid.append((key, raw, v))
    try:
        targets = compute_targets([raw.measurement for _, raw, _ in valid], _episode_dt(meta),
                                  targets_cfg, meta.get("geo_reference"))
    except (SchemaError, ConfigError) as e:
        return _quarantined_episode(episode, ep.source, meta, verdict.frames_seen,
                                    [f"{ep.source}: targets cannot be derived ({e})"])

    samples, rows, stats = [], [], StatsAccumulator()
    for (key, raw, v), tgt in zip(valid, targets):
        m = raw.measurement
        members = [(f"{name}.{raw.images[name].ext.lower().replace('jpeg', 'jpg')}", v.data[name])
                   for name in IMAGE_MEMBERS if name in v.data]
        doc = {S.SCHEMA_VERSION: DATASET_SCHEMA_VERSION, S.KEY: key, S.EPISODE: episode,
               S.FRAME: raw.frame, S.MEASUREMENT: m, S.TARGETS: tgt}
        members.append((JSON_MEMBER, _SAMPLE_JSON.encode(doc).encode()))
        samples.append(encode_sample(key, members))
        classes = {"branch": tgt[T.BRANCH], "command": m[F.COMMAND], "light": tgt.get(T.LIGHT),
                   "lead_class": tgt.get(T.LEAD_CLASS)}
        rows.append({"key": key, "episode": episode, "frame": raw.frame, "speed": tgt[T.SPEED], **classes})
        stats.add(sample_numeric_fields(m, tgt), classes)
    return EpisodeResult(episode=episode, source=ep.source, meta=meta, frames_seen=verdict.frames_seen,
                         samples=samples, rows=rows, quarantine=quarantine, stats=stats.to_state(),
                         missing=list(ep.missing))


_WORKER: dict[str, Any] = {}


def _init_worker(reader: Reader, root: Path, validation: ValidationConfig, targets_cfg: TargetsConfig,
                 spill_dir: Path) -> None:
    _WORKER.update(reader=reader, root=root, validation=validation, targets=targets_cfg,
                   spill_dir=spill_dir)


def _work(episode: str) -> EpisodeResult:
    """One episode in a worker. The sample bytes travel through a spill file, not the result
    pipe: one write here and one read in the main process cost far less CPU than pickling
    megabytes through a 64 KiB pipe, and the main process is the serial part of the run."""
    w = _WORKER
    res = process_episode(w["reader"], w["root"], episode, w["validation"], w["targets"])
    if res.samples:
        path = w["spill_dir"] / f".spill-{os.getpid()}-{episode}{PARTIAL_SUFFIX}"
        index, offset = [], 0
        with open(path, "wb") as f:
            for sample in res.samples:
                f.write(sample.blob)
                index.append((sample.key, offset, len(sample.blob), sample.members))
                offset += len(sample.blob)
        res.samples, res.spill = [], (str(path), index)
    return res


def _unspill(res: EpisodeResult) -> EpisodeResult:
    """Load a worker's spill file back into ``res.samples`` (views into one buffer) and delete it."""
    if res.spill is not None:
        path, index = res.spill
        data = memoryview(Path(path).read_bytes())
        os.unlink(path)
        res.samples = [EncodedSample(key, data[o:o + n], members) for key, o, n, members in index]
        res.spill = None
    return res


def _results(cfg: IngestConfig, validation: ValidationConfig, episodes: list[str],
             spill_dir: Path) -> Iterator[EpisodeResult]:
    """Episode results in the order given; with workers, at most workers × prefetch in flight
    (their spill files, ``*.partial`` in ``spill_dir``, are removed as they are consumed)."""
    if cfg.workers == 1 or len(episodes) <= 1:
        reader = build_reader(cfg.format, cfg.reader_options)
        for e in episodes:
            yield process_episode(reader, cfg.raw, e, validation, cfg.targets)
        return
    methods = mp.get_all_start_methods()
    ctx = mp.get_context("fork" if "fork" in methods else "spawn")
    # ProcessPoolExecutor rather than Pool: a worker that dies (OOM killer) breaks the pool with an
    # error instead of leaving the run waiting forever for its result
    pool = ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(build_reader(cfg.format, cfg.reader_options), cfg.raw, validation,
                                         cfg.targets, spill_dir))
    try:
        todo = iter(episodes)
        pending: deque[tuple[str, Future[EpisodeResult]]] = deque()
        for e in todo:
            pending.append((e, pool.submit(_work, e)))
            if len(pending) >= cfg.workers * cfg.prefetch:
                break
        import pyarrow.parquet  # noqa: F401  (needed at the end; imported while the workers start)
        while pending:
            episode, future = pending.popleft()
            try:
                result = _unspill(future.result())
            except BrokenProcessPool as e:
                raise WorkerCrashError(f"a worker process died while reading episode {episode!r} (killed, or "
                                       f"out of memory: try fewer --workers); continue with --resume") from e
            nxt = next(todo, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(_work, nxt)))
            yield result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


# ---- shards of one split ------------------------------------------------------------------------

class _SplitShards:
    """The shard sequence of one split: skips samples already in complete shards (resume), writes
    the rest, rolls to a new shard at the limits, and journals every finished shard."""

    def __init__(self, cfg: IngestConfig, paths: DatasetPaths, split: str, completed: list[ShardInfo],
                 cursor: int, on_done: Callable[[ShardInfo], None]) -> None:
        self.cfg, self.paths, self.split, self.on_done = cfg, paths, split, on_done
        self.shards = list(completed)
        self._starts = [0]
        for s in completed:
            self._starts.append(self._starts[-1] + s.samples)
        self.cursor = cursor               # samples of this split seen so far (written or skipped)
        self._writer: ShardWriter | None = None
        self._current = ""

    def add(self, sample: EncodedSample, episode: str) -> tuple[str, int]:
        """Append a sample; returns (shard path relative to the dataset, position in the shard)."""
        if self.cursor < self._starts[-1]:           # already in a complete shard (resume)
            j = bisect_right(self._starts, self.cursor) - 1
            self.cursor += 1
            return self.shards[j].path, self.cursor - 1 - self._starts[j]
        w = self._writer
        if w is not None and w.samples and w.bytes + len(sample.blob) > self.cfg.shard_bytes:
            self.finish()
            w = None
        if w is None:
            path = self.paths.shard(self.split, len(self.shards))
            w = self._writer = ShardWriter(path, split=self.split, root=self.paths.root, fsync=self.cfg.fsync)
            self._current = path.relative_to(self.paths.root).as_posix()
        position = w.samples
        w.add(sample, episode)
        self.cursor += 1
        current = self._current
        if w.samples >= self.cfg.shard_samples:
            self.finish()
        return current, position

    def finish(self) -> None:
        """Close the open shard, if any."""
        if self._writer is not None:
            info = self._writer.close()
            self._writer = None
            self.shards.append(info)
            self.on_done(info)


def _prepare_output(cfg: IngestConfig, paths: DatasetPaths, order: list[str]) -> ResumePlan:
    """Create (or check, or clear) the output directory; returns the resume plan."""
    out = cfg.out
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
    existing = paths.outputs()
    if cfg.overwrite:
        for p in existing:
            p.unlink()
        existing = []
    plan = ResumePlan()
    if cfg.resume and paths.journal.exists():
        stored = json.loads(paths.config.read_text()) if paths.config.exists() else None
        now = cfg.to_dict(runtime=False)
        if stored is None or {k: stored.get(k) for k in now} != now:
            changed = sorted(k for k in now if stored is None or stored.get(k) != now[k])
            raise ConfigError(f"cannot resume {out}: options differ from the interrupted run "
                              f"({', '.join(changed)}); rerun with the same options or use --overwrite")
        plan = plan_resume(paths, order)
    elif cfg.resume:   # nothing to resume (killed before the journal existed): start afresh
        for p in existing:
            p.unlink()
    elif existing:
        what = "an unfinished ingest run" if paths.journal.exists() else "a dataset"
        raise OutputNotWritableError(f"{out}: already holds {what}; pass --resume to continue it "
                                     f"or --overwrite to replace it")
    clean_shards_dir(paths, [s for v in plan.shards.values() for s in v])
    return plan


# ---- the run ------------------------------------------------------------------------------------

ProgressFn = Callable[[int, int, int], None]   # (frames seen so far, episodes done, episodes total)


def _summary_from_index(out: Path, index: dict[str, Any], seconds: float) -> IngestSummary:
    eps = index["episodes"]
    return IngestSummary(out=out, frames_seen=index["frames_seen"], frames_ingested=index["frames_ingested"],
                         frames_quarantined=index["frames_quarantined"], episodes=len(eps),
                         episodes_quarantined=sum(1 for e in eps.values() if e["quarantined"]),
                         shards=len(index["shards"]), splits=index["splits"], seconds=seconds)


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
    if not cfg.raw.exists():
        raise InputNotFoundError(f"{cfg.raw}: raw-log folder does not exist")
    if cfg.format == AUTO:   # resolved before config.json is written, so a resume compares formats
        cfg.format = detect_format(cfg.raw, AUTO)[1].format
    reader = build_reader(cfg.format, cfg.reader_options)
    order = reader.list_episodes(cfg.raw)
    if not order:
        raise InputNotFoundError(f"{cfg.raw}: no episodes found for format {cfg.format!r} "
                                 f"({reader.detect(cfg.raw).reason})")
    paths = DatasetPaths(cfg.out)
    if cfg.resume and paths.index.exists() and not paths.journal.exists():
        return _summary_from_index(cfg.out, load_index(cfg.out), time.perf_counter() - t0)
    plan = _prepare_output(cfg, paths, order)
    by_fraction = split_by_fraction(order, cfg.val_fraction, cfg.split_seed) if cfg.split_by is None else {}
    write_json(paths.config, cfg.to_dict())

    # in memory only what stays small per episode; frame rows and quarantine records go to the
    # journal and are streamed into frames.parquet / quarantine.jsonl at the end
    episodes: dict[str, dict[str, Any]] = {}
    stats = {"all": StatsAccumulator(), **{s: StatsAccumulator() for s in SPLITS}}
    cursor = {s: 0 for s in SPLITS}

    def absorb(rec: dict[str, Any]) -> None:
        episodes[rec["episode"]] = rec["entry"]
        part = StatsAccumulator.from_state(rec["stats"])
        stats["all"].merge(part)
        stats[rec["split"]].merge(part)
        cursor[rec["split"]] += rec["samples"]

    for rec in plan.episodes:
        absorb(rec)
    restart_journal(paths, plan)
    journal = Journal(paths.journal)

    def shard_done(info: ShardInfo) -> None:
        journal.shard(info)
        if on_shard is not None:
            on_shard(info)

    writers = {s: _SplitShards(cfg, paths, s, plan.shards[s], cursor[s], shard_done) for s in SPLITS}
    validation = ValidationConfig(**{**asdict(cfg.validation), "keep_bytes": True})
    frames_done = sum(e["frames_seen"] for e in episodes.values())
    if progress is not None:
        progress(frames_done, len(plan.episodes), len(order))
    try:
        for n, res in enumerate(_results(cfg, validation, order[plan.start:], paths.shards), plan.start + 1):
            split = (split_by_field(res.meta, cfg.split_by, cfg.holdout) if cfg.split_by is not None
                     else by_fraction[res.episode])
            town, weather = res.meta.get("town"), res.meta.get("weather")
            rows = []
            for sample, row in zip(res.samples, res.rows):
                shard, position = writers[split].add(sample, res.episode)
                rows.append({**row, "split": split, "town": town, "weather": weather,
                             "shard": shard, "position": position})
            ingested = len(res.samples)
            entry = {"split": split, "town": town, "weather": weather, "source": res.source,
                     "frames_seen": res.frames_seen, "frames_ingested": ingested,
                     "frames_quarantined": res.frames_seen - ingested,
                     "quarantined": "; ".join(res.problems) or None, "missing": res.missing,
                     # what later stages need from episode.json: camera intrinsics/mounts (show,
                     # closed-loop eval), frame period and the GNSS origin (EKF)
                     "cameras": res.meta.get("cameras"), "dt": res.meta.get("dt"),
                     "geo_reference": res.meta.get("geo_reference"),
                     # what the reader found but could not use (issue 5: say exactly what was not used)
                     "not_read": {k: res.meta[k] for k in NOT_READ_KEYS if res.meta.get(k)}}
            rec = {"episode": res.episode, "split": split, "samples": ingested,
                   "entry": entry, "stats": res.stats, "rows": rows, "quarantine": res.quarantine}
            journal.episode(rec)
            absorb(rec)
            frames_done += res.frames_seen
            if progress is not None:
                progress(frames_done, n, len(order))
        for w in writers.values():
            w.finish()
    finally:
        journal.close()

    # stream the journal (episode order) into quarantine.jsonl and frames.parquet
    with Quarantine(paths.quarantine) as quarantine:
        def frame_rows() -> Iterator[dict[str, Any]]:
            for _, rec in iter_journal(paths.journal):
                if rec.get("kind") == "episode":
                    for q in rec["quarantine"]:
                        quarantine.add(q)
                    yield from rec["rows"]
        ingested = write_frames(paths.frames, frame_rows())
    seen = sum(e["frames_seen"] for e in episodes.values())
    assert seen == ingested + quarantine.frames, (seen, ingested, quarantine.frames)
    assert ingested == sum(e["frames_ingested"] for e in episodes.values())
    shards = [s for split in SPLITS for s in writers[split].shards]
    splits = {s: {"episodes": sum(1 for e in episodes.values() if e["split"] == s),
                  "frames": sum(e["frames_ingested"] for e in episodes.values() if e["split"] == s)}
              for s in SPLITS}
    write_json(paths.stats, {"schema_version": DATASET_SCHEMA_VERSION, **stats["all"].summary(),
                             "splits": {s: stats[s].summary() for s in SPLITS}})
    index = {"schema_version": DATASET_SCHEMA_VERSION, "config": cfg.to_dict(runtime=False),
             "frames_seen": seen, "frames_ingested": ingested, "frames_quarantined": quarantine.frames,
             "episodes": episodes, "splits": splits, "shards": [s.to_dict() for s in shards]}
    write_json(paths.index, index)   # last: its presence marks a complete dataset
    paths.journal.unlink()

    summary = _summary_from_index(cfg.out, index, time.perf_counter() - t0)
    summary.resumed_from = plan.start if cfg.resume else None
    summary.warnings = _holdout_warnings(cfg, episodes)
    if cfg.strict and quarantine.records:
        whole = sum(1 for e in episodes.values() if e["quarantined"])
        raise StrictModeError(f"--strict: {quarantine.frames:,} frame(s) quarantined ({whole} whole "
                              f"episode(s)); see {paths.quarantine}")
    return summary


def _holdout_warnings(cfg: IngestConfig, episodes: dict[str, dict[str, Any]]) -> list[str]:
    """Held-out values that matched no episode (likely a typo: val would miss them)."""
    if cfg.split_by is None:
        return []
    seen = {str(e[cfg.split_by]) for e in episodes.values() if e.get(cfg.split_by) is not None}
    return [f"--holdout {v!r} matched no episode's {cfg.split_by} (found: {', '.join(sorted(seen))})"
            for v in cfg.holdout if v not in seen]


_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def parse_bytes(text: str | int) -> int:
    """A byte count from ``"512M"``, ``"1G"``, ``"300K"`` or a plain integer (binary units).

    Raises:
        ConfigError: the text is not a positive size.
    """
    if isinstance(text, int):
        return text
    s = str(text).strip().upper().removesuffix("IB").removesuffix("B")
    unit = s[-1:] if s[-1:] in _UNITS and s[-1:] else ""
    number = s[: len(s) - len(unit)]
    try:
        value = float(number) * _UNITS[unit]
    except ValueError:
        value = -1.0
    if not 1 <= value < float("inf"):   # also refuses NaN and "inf", which int() cannot hold
        raise ConfigError(f"shard_bytes must be a positive size like 512M, 1G or 300000, got {text!r}")
    return int(value)
