"""The partitioned ingest and the append: plan, run a part, merge, append (``docs/scale-out.md``).

A dataset is the merge of parts: ``--plan N`` freezes the episode order and splits
(:mod:`datakit.ingest.plan`), each ``--part i/N`` encodes one range of episodes anywhere
(:mod:`datakit.ingest.parts`), and ``--merge`` streams the committed parts, in order, through the one
dataset writer (:mod:`datakit.ingest.writer`), its journal and its finalise: it copies and hashes,
decodes nothing, and writes what a one-shot ingest of the same episodes writes, byte for byte.

An append (``--append``) is a merge too: the dataset's episodes are kept (their shards untouched,
their records from ``episodes.jsonl``, ``frames.parquet`` and ``quarantine.jsonl``), except those of each
split's last, still open shard, which become part 0 (their bytes copied out of the shard); the new
episodes are the last part; the merge lays the open shards out again, old bytes first, exactly as a
one-shot ingest would have gone on filling them.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from itertools import islice
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from datakit.errors import ConfigError, IndexMismatchError, InputNotFoundError, OutputNotWritableError
from datakit.formats.detect import AUTO, build_reader, detect_format
from datakit.ingest.config import IngestConfig
from datakit.ingest.episode import episode_results
from datakit.ingest.journal import ResumePlan
from datakit.ingest.output import create_output, discard_output, prepare_output
from datakit.ingest.parts import check_part, check_parts, commit_part, committed_part, own_part_files, part_items
from datakit.ingest.plan import PLAN_FILE, episode_bytes, load_plan, make_plan, parts_dir, write_plan
from datakit.ingest.records import LIGHT_KEYS, dataset_records
from datakit.ingest.splits import SPLITS, assign_splits, split_by_field
from datakit.ingest.writer import (
    DatasetWriter,
    IngestSummary,
    Item,
    ProgressFn,
    episode_record,
    finish,
    summary_from_index,
)
from datakit.outputs import atomic_path, fsync_dir, output_lock, write_failures
from datakit.store.frames import Col
from datakit.store.index import DatasetPaths, load_index
from datakit.store.shards import ShardInfo

__all__ = ["PlanSummary", "PartSummary", "episode_order", "live_items", "plan_ingest", "run_part", "merge",
           "merge_as_committed", "append", "config_from_plan"]


@dataclass
class PlanSummary:
    """What ``--plan N`` wrote."""

    out: Path
    parts: int
    episodes: int
    created: bool              # False: the same plan was there already

    def line(self) -> str:
        """The one-line summary the CLI prints."""
        what = "planned" if self.created else "the same plan is already there:"
        return (f"{what} {self.episodes:,} episodes in {self.parts} part(s) → {parts_dir(self.out) / PLAN_FILE}; "
                f"run each with --part i/{self.parts}, then --merge")


@dataclass
class PartSummary:
    """What ``--part i/N`` did."""

    out: Path
    part: int
    parts: int
    counts: dict[str, int]
    committed: bool            # False: an equal commit was there (this run was a no-op)
    seconds: float

    def line(self) -> str:
        """The one-line summary the CLI prints."""
        c = self.counts
        done = "committed" if self.committed else "already committed (same content): nothing to do for"
        return (f"{done} part {self.part}/{self.parts}: {c.get('episodes', 0):,} episodes, {c.get('samples', 0):,} "
                f"samples, {c.get('frames_seen', 0):,} frames seen → {self.out}")


# ---- the input --------------------------------------------------------------------------------

def episode_order(cfg: IngestConfig) -> list[str]:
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


def live_items(cfg: IngestConfig, episodes: list[str], splits: Mapping[str, str | None],
               spill_dir: Path) -> Iterator[Item]:
    """Stage: each episode read from the raw input (in ``cfg.workers`` processes), as the writer takes it."""
    validation = replace(cfg.validation, keep_bytes=True, limits=cfg.limits)
    for res in episode_results(lambda: build_reader(cfg.format, cfg.reader_options, cfg.limits), cfg.raw,
                               episodes, validation, cfg.targets, cfg.workers, cfg.prefetch, spill_dir):
        split = splits[res.episode] or split_by_field(res.meta, cfg.split_by, cfg.holdout)
        yield episode_record(res, split), res.samples, res.joined


def _differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """The options (runtime-free config keys) whose values differ, the raw folder aside."""
    return sorted(k for k in set(a) | set(b) if k != "raw" and a.get(k) != b.get(k))


def config_from_plan(plan: Mapping[str, Any], out: Path, **runtime: Any) -> IngestConfig:
    """The IngestConfig a part or the merge runs with.

    The plan's options, with the ``runtime`` ones (workers, fsync, …) added.
    """
    doc = dict(plan["config"])
    return IngestConfig(out=out, **{**doc, **runtime})


def _check_plan_options(cfg: IngestConfig, plan: Mapping[str, Any]) -> None:
    now = cfg.to_dict(runtime=False)
    if now.get("format") == AUTO:
        now["format"] = plan["config"].get("format")
    differ = _differences(now, plan["config"])
    if differ:
        raise ConfigError(f"{parts_dir(cfg.out) / PLAN_FILE}: the plan was made with other options "
                          f"({', '.join(differ)}); run the parts and the merge with the plan's options")


# ---- plan, part ---------------------------------------------------------------------------------

def plan_ingest(cfg: IngestConfig) -> PlanSummary:
    """``--plan N``: write ``OUT/.parts/plan.json`` (exclusively; the same plan again is a no-op).

    Raises:
        OutputNotWritableError: OUT already holds a dataset (without ``overwrite``).
        ConfigError: another plan is there.
    """
    order = episode_order(cfg)
    paths = DatasetPaths(cfg.out)
    if paths.index.exists() and not cfg.overwrite:
        raise OutputNotWritableError(f"{cfg.out}: already holds a dataset; plan elsewhere, append to it with "
                                     f"--append, or pass --overwrite (the merge then replaces it)")
    create_output(cfg, paths)
    splits = assign_splits(order, cfg.val_fraction, cfg.split_seed, cfg.train_only, cfg.split_by is not None)
    plan = make_plan(cfg.to_dict(runtime=False), order, [splits[e] for e in order],
                     [episode_bytes(cfg.raw, e) for e in order], cfg.plan)
    with output_lock(cfg.out, "ingest --plan"):
        created = write_plan(cfg.out, plan)
    return PlanSummary(out=cfg.out, parts=cfg.plan, episodes=len(order), created=created)


def run_part(cfg: IngestConfig, plan: Mapping[str, Any] | None = None) -> PartSummary:
    """``--part i/N``: encode part i of the plan's episodes and commit it (a pure, idempotent job).

    Raises:
        InputNotFoundError: no plan, or the raw folder is missing.
        ConfigError: N is not the plan's, options differ from the plan's, or another attempt committed other
            content (raw input changed or platform differs).
    """
    t0 = time.perf_counter()
    assert cfg.part is not None
    i, n = cfg.part
    plan = plan if plan is not None else load_plan(cfg.out)
    if n != len(plan["parts"]):
        raise ConfigError(f"{parts_dir(cfg.out) / PLAN_FILE}: the plan has {len(plan['parts'])} parts, not {n}; "
                          f"run --part i/{len(plan['parts'])}")
    _check_plan_options(cfg, plan)
    cfg = replace(cfg, format=plan["config"]["format"])
    there = committed_part(cfg.out, plan, i)
    if there is not None:
        return PartSummary(cfg.out, i, n, there["counts"], False, time.perf_counter() - t0)
    if not cfg.raw.exists():
        raise InputNotFoundError(f"{cfg.raw}: raw-log folder does not exist")
    start, end = plan["parts"][i]
    episodes = plan["episodes"][start:end]
    splits = dict(zip(plan["episodes"][start:end], plan["splits"][start:end]))
    with tempfile.TemporaryDirectory(prefix="datakit-part-") as spill:   # workers' spill files: this machine's own
        items = ((rec, samples) for rec, samples, _ in live_items(cfg, episodes, splits, Path(spill)))
        doc, committed = commit_part(cfg.out, plan, i, items, fsync=cfg.fsync)
    return PartSummary(cfg.out, i, n, doc["counts"], committed, time.perf_counter() - t0)


# ---- merge ----------------------------------------------------------------------------------------

def _part_stream(out: Path, plan: Mapping[str, Any], part: Callable[[int], dict[str, Any]],
                 start: int) -> Iterator[Item]:
    """Stage: the episodes of every part from episode ``start`` on, in plan order, each part's samples hashed
    as they are handed out; ``part(i)`` gives part i's checked commit (waiting for it while it runs)."""
    for i, (a, b) in enumerate(plan["parts"]):
        doc = part(i)       # also those before ``start``: every part is committed before the merge removes them
        if b > start:
            yield from part_items(out, doc, skip=max(0, start - a), verify=True)


def _remove_parts(out: Path) -> None:
    """After a merge: the plan, the commits and every attempt's files (a killed attempt's leftovers too)."""
    for p in own_part_files(out):
        p.unlink()
    try:
        parts_dir(out).rmdir()
    except OSError:
        pass                   # something else is there: it is the user's


def merge(cfg: IngestConfig, progress: ProgressFn | None = None,
          on_shard: Callable[[ShardInfo], None] | None = None,
          arrivals: Callable[[int], None] | None = None) -> IngestSummary:
    """``--merge``: check every committed part of the plan, then write the dataset from them.

    Args:
        arrivals: for a merge that runs while the parts do (:func:`merge_as_committed`): ``arrivals(i)``
            returns once part i is committed (raising when the parts failed), and each part is checked as it
            arrives; without it every part is checked before anything is written.

    Raises:
        InputNotFoundError: no plan, or a part is not committed (named).
        IndexMismatchError: a part is damaged, tampered or of another plan or platform (named).
        OutputNotWritableError: OUT already holds a dataset (without ``resume``/``overwrite``).
    """
    t0 = time.perf_counter()
    plan = load_plan(cfg.out)
    _check_plan_options(cfg, plan)
    cfg = replace(cfg, format=plan["config"]["format"], raw=Path(plan["config"]["raw"]))
    paths = DatasetPaths(cfg.out)
    if cfg.resume and paths.index.exists() and not paths.journal.exists():   # finished already
        return summary_from_index(cfg.out, load_index(cfg.out), time.perf_counter() - t0)
    create_output(cfg, paths)
    with output_lock(cfg.out, "ingest --merge"):
        with write_failures(cfg.out, "the dataset", "continue with --merge --resume"):
            return _merge_locked(cfg, paths, plan, t0, progress, on_shard, arrivals)


def _merge_locked(cfg: IngestConfig, paths: DatasetPaths, plan: Mapping[str, Any], t0: float,
                  progress: ProgressFn | None, on_shard: Callable[[ShardInfo], None] | None,
                  arrivals: Callable[[int], None] | None = None) -> IngestSummary:
    mixed = cfg.allow_mixed_platforms
    docs = [] if arrivals is not None else check_parts(cfg.out, plan, mixed, hash_samples=False)   # hashed as copied
    order = plan["episodes"]
    if plan["base"] is not None and not paths.journal.exists():
        resume = _open_append(paths, plan)
    else:
        if plan["base"] is not None:
            cfg = replace(cfg, resume=True)        # an append's merge that was interrupted goes on
        resume = prepare_output(cfg, paths, order, merging=True)

    def part(i: int) -> dict[str, Any]:
        a, b = plan["parts"][i]
        inside = a < resume.start < b              # a part the resume starts inside: hashed whole, first
        if arrivals is None:
            if inside:
                check_part(cfg.out, plan, i, docs[0]["platform"], mixed, hash_samples=True)
            return docs[i]
        arrivals(i)
        docs.append(check_part(cfg.out, plan, i, docs[0]["platform"] if docs else None, mixed, hash_samples=inside))
        return docs[i]

    run = DatasetWriter(cfg, paths, resume, on_shard, hash_in_thread=True)   # a serial phase: the other cores idle
    run.write_all(_part_stream(cfg.out, plan, part, resume.start), resume.start, len(order), progress)
    summary = finish(run, t0, resume.warnings, resume.start if cfg.resume else None)
    _remove_parts(cfg.out)
    return summary


class _Arrivals:
    """The parts an engine has reported committed; a merge waits here for the next one in plan order."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._committed: set[int] = set()
        self._failed = False

    def committed(self, i: int) -> None:
        with self._cond:
            self._committed.add(i)
            self._cond.notify_all()

    def fail(self) -> None:
        with self._cond:
            self._failed = True
            self._cond.notify_all()

    def wait(self, i: int) -> None:
        with self._cond:
            self._cond.wait_for(lambda: i in self._committed or self._failed)
            if self._failed:
                raise _PartsFailed(f"part {i}: the parts' run failed")


class _PartsFailed(Exception):
    """The merge stops: the run of the parts it waits for failed (that run raises the reason)."""


RunParts = Callable[[Callable[[int], None], Callable[[], BaseException | None]], Any]


def merge_as_committed(cfg: IngestConfig, run_parts: RunParts, progress: ProgressFn | None = None,
                       on_shard: Callable[[ShardInfo], None] | None = None) -> tuple[IngestSummary, Any]:
    """Run the plan's parts and merge them while they run: each part is merged as soon as it and every part
    before it are committed (the merge copies part 0 while the others still encode), in a thread of this
    process. The dataset is the one :func:`merge` writes after the parts, byte for byte.

    Args:
        run_parts: the engine, ``run_parts(committed, stop)``: runs every part, calls ``committed(i)`` when
            part i is committed (once its duplicates are stopped), and raises ``stop()``'s exception as soon
            as ``stop()`` returns one (the merge failed: the parts need not go on). What it returns is returned.

    Returns:
        The merge's summary and what ``run_parts`` returned.

    Raises:
        what ``run_parts`` raised (a part failed: a merge that began in an empty output is removed again, so
        running the same command again starts clean; one that resumed keeps its journal), else what the merge
        raised (its output stays, for ``--merge --resume``).
    """
    paths = DatasetPaths(cfg.out)
    fresh = cfg.overwrite or not (paths.journal.exists() or paths.index.exists())
    arrivals = _Arrivals()
    result: dict[str, Any] = {}

    def merging() -> None:
        try:
            result["summary"] = merge(replace(cfg, merge=True), progress, on_shard, arrivals.wait)
        except BaseException as e:  # noqa: BLE001 - handed to the calling thread
            result["error"] = e

    thread = threading.Thread(target=merging, name="datakit-merge", daemon=True)
    thread.start()
    try:
        report = run_parts(arrivals.committed, lambda: result.get("error"))
    except BaseException as e:
        arrivals.fail()
        thread.join()
        if e is result.get("error"):
            raise
        if fresh and "summary" not in result:
            with output_lock(cfg.out, "ingest"):
                discard_output(paths)
        raise
    thread.join()
    if "error" in result:
        raise result["error"]
    return result["summary"], report


# ---- append -----------------------------------------------------------------------------------------

def _open_shards(index: Mapping[str, Any], max_samples: int) -> list[ShardInfo]:
    """Each split's last shard when it is not full: a one-shot ingest would still be filling it."""
    out = []
    for split in SPLITS:
        shards = [s for s in index["shards"] if s["split"] == split]
        if shards and shards[-1]["samples"] < max_samples:
            out.append(ShardInfo.from_dict(shards[-1]))
    return out


def _open_append(paths: DatasetPaths, plan: Mapping[str, Any]) -> ResumePlan:
    """Turn the dataset into the start of its merge: the journal holds its kept shards and the records of
    the episodes before the first re-laid one, the open shards are named as the run's own, then
    ``index.json`` goes (the folder is an unfinished run from here, finished by ``--append`` or ``--resume``)
    and the open shards' files (their bytes are in part 0)."""
    base = plan["base"]
    data = paths.index.read_bytes()
    if hashlib.sha256(data).hexdigest() != base["index_sha256"]:
        raise IndexMismatchError(f"{paths.index}: the dataset changed since the append was planned; "
                                 f"append again (remove {parts_dir(paths.root)} first)")
    index = load_index(paths.root)
    reopened = [ShardInfo.from_dict(s) for s in index["shards"] if s["path"] not in set(base["kept"])]
    kept = {split: [ShardInfo.from_dict(s) for s in index["shards"] if s["split"] == split and s["path"] in
                    set(base["kept"])] for split in SPLITS}
    start = base["start"]
    light: list[dict[str, Any]] = []
    with atomic_path(paths.journal) as tmp, open(tmp, "w") as f:
        for s in (s for v in kept.values() for s in v):
            f.write(json.dumps({"kind": "shard", "shard": s.to_dict()}) + "\n")
        for s in reopened:
            f.write(json.dumps({"kind": "open", "path": s.path}) + "\n")
        for rec, _ in islice(dataset_records(paths.root, index, len(index["episodes"])), start):
            f.write(json.dumps({"kind": "episode", **rec}, allow_nan=False) + "\n")
            light.append({k: rec.get(k) for k in (*LIGHT_KEYS, "entry")})
    paths.index.unlink()
    fsync_dir(paths.root)
    for s in reopened:          # their samples are in part 0; the merge writes them again, old bytes first
        for rel in (s.path, s.offsets):
            own = paths.own_shard_file(rel)
            if own is not None:
                own.unlink(missing_ok=True)
    return ResumePlan(start=start, episodes=light, shards=kept)


def append(cfg: IngestConfig, progress: ProgressFn | None = None,
           on_shard: Callable[[ShardInfo], None] | None = None) -> IngestSummary:
    """``--append``: add the episodes of RAW that the dataset in OUT lacks, as a one-shot ingest of all would.

    Raises:
        InputNotFoundError: OUT holds no dataset (ingest it first), or RAW is missing.
        ConfigError: options differ from the dataset's, a new episode sorts before the dataset's last one,
            or the new episodes would move an episode of the dataset to another split (each named).
    """
    t0 = time.perf_counter()
    paths = DatasetPaths(cfg.out)
    if paths.journal.exists() and (parts_dir(cfg.out) / PLAN_FILE).exists():   # an append killed in its merge
        plan = load_plan(cfg.out)
        if plan["base"] is not None:
            return merge(config_from_plan(plan, cfg.out, workers=cfg.workers, fsync=cfg.fsync, strict=cfg.strict,
                                          resume=True), progress, on_shard)
    if not paths.index.exists():
        raise InputNotFoundError(f"{paths.index}: no dataset to append to in {cfg.out}"
                                 + (" (an ingest run is unfinished: rerun it with --resume)"
                                    if paths.journal.exists() else "; ingest it first (without --append)"))
    index = load_index(cfg.out)
    order_raw = episode_order(cfg)
    differ = _differences(cfg.to_dict(runtime=False), index["config"])
    if differ:
        raise ConfigError(f"cannot append to {cfg.out}: options differ from the dataset's ({', '.join(differ)}); "
                          f"append with the options it was ingested with (its index.json config)")
    base_order = list(index["episodes"])
    new = [e for e in order_raw if e not in index["episodes"]]
    if not new:
        summary = summary_from_index(cfg.out, index, time.perf_counter() - t0)
        summary.warnings = [f"{cfg.raw}: no episode the dataset lacks; nothing appended"]
        return summary
    _check_order(cfg, base_order, new)
    order = base_order + new
    splits = assign_splits(order, cfg.val_fraction, cfg.split_seed, cfg.train_only, cfg.split_by is not None)
    _check_splits(cfg, index, splits)
    opened = _open_shards(index, cfg.shard_samples)
    start = min((base_order.index(s.episodes[0]) for s in opened), default=len(base_order))
    base = {"index_sha256": hashlib.sha256(paths.index.read_bytes()).hexdigest(), "episodes": len(base_order),
            "start": start, "kept": [s["path"] for s in index["shards"] if s["path"] not in {o.path for o in opened}]}
    ranges = ([(start, len(base_order))] if start < len(base_order) else []) + [(len(base_order), len(order))]
    plan = make_plan(cfg.to_dict(runtime=False), order, [splits[e] for e in order],
                     [1] * len(base_order) + [episode_bytes(cfg.raw, e) for e in new], len(ranges), base,
                     ranges=ranges)
    create_output(cfg, paths)
    with output_lock(cfg.out, "ingest --append"):
        with write_failures(cfg.out, "the dataset", "continue with --append"):
            if (parts_dir(cfg.out) / PLAN_FILE).exists() and load_plan(cfg.out)["digest"] != plan["digest"]:
                _remove_parts(cfg.out)        # a killed append of other input: the dataset is intact
            write_plan(cfg.out, plan)
            if start < len(base_order) and committed_part(cfg.out, plan, 0) is None:
                commit_part(cfg.out, plan, 0, _tail_items(cfg.out, index, start), fsync=cfg.fsync)
            last = len(ranges) - 1
            run_part(replace(cfg, append=False, part=(last, len(ranges))), plan)
            return _merge_locked(cfg, paths, plan, t0, progress, on_shard)


def _tail_items(out: Path, index: Mapping[str, Any], start: int) -> Iterator[tuple[dict[str, Any], list[Any]]]:
    """The dataset's episodes from ``start`` on as part records: rows without where they were placed."""
    for rec, samples in islice(dataset_records(out, index, start), start, None):
        rows = [{k: v for k, v in r.items() if k not in (Col.SHARD, Col.POSITION)} for r in rec["rows"]]
        yield {**{k: rec[k] for k in (*LIGHT_KEYS, "entry", "quarantine")}, "rows": rows}, samples or []


def _check_order(cfg: IngestConfig, base_order: list[str], new: list[str]) -> None:
    last = base_order[-1]
    early = next((e for e in new if e <= last), None)
    if early is not None:
        raise ConfigError(f"{cfg.raw / early}: episode {early!r} sorts before the dataset's last episode {last!r}, "
                          f"so no append can equal a one-shot ingest (episodes are written in sorted order); "
                          f"ingest everything again with --overwrite")
    if new != sorted(new):
        raise ConfigError(f"{cfg.raw}: the new episodes are not listed in sorted order; ingest everything again "
                          f"with --overwrite")


def _check_splits(cfg: IngestConfig, index: Mapping[str, Any], splits: Mapping[str, str | None]) -> None:
    for e, entry in index["episodes"].items():
        now = splits.get(e)
        if now is not None and now != entry["split"]:
            raise ConfigError(f"cannot append to {cfg.out}: with the new episodes the fraction split would move "
                              f"episode {e!r} from {entry['split']} to {now} (it ranks every episode); pin the "
                              f"new episodes to train with train_only glob patterns, or ingest everything again "
                              f"with --overwrite")
