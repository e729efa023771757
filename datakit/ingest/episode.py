"""One episode of an ingest run: read, validate, label and encode it (in a worker process or in place).

:func:`process_episode` is pure (same input → same result); :func:`episode_results` yields the
results of many episodes in order, from a process pool when there is more than one worker.
"""

from __future__ import annotations

import gc
import hashlib
import json
import mmap
import multiprocessing as mp
import os
import re
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from datakit.errors import ConfigError, DatakitError, SchemaError, WorkerCrashError
from datakit.formats.base import RawEpisode, Reader
from datakit.ingest.targets import TargetsConfig, compute_targets
from datakit.ingest.validation import ValidationConfig, validate_episode
from datakit.limits import DEFAULT_LIMITS, MAX_EPISODE_ID, LimitExceeded, Limits
from datakit.safejson import finite_json
from datakit.schema import DATASET_SCHEMA_VERSION, IMAGE_MEMBERS, JSON_MEMBER, F, S, T, sample_key
from datakit.store.frames import Col
from datakit.store.quarantine import Quarantine
from datakit.store.shards import PARTIAL_SUFFIX, EncodedSample, encode_sample, write_all
from datakit.store.stats import StatsAccumulator, sample_numeric_fields

__all__ = ["EpisodeResult", "process_episode", "episode_results", "content_digest", "record_json", "DIGEST_PREFIX",
           "episode_id_problem", "safe_meta"]

_SAMPLE_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False)   # compact, NaN refused
_RECORD_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=True)    # record_json: NaN written as NaN
_RECORD_JSON_ANY = json.JSONEncoder(separators=(",", ":"), allow_nan=True, default=repr)
# the sample document's keys in their order, with the separators around them (_sample_json)
_HEAD = "{" + _SAMPLE_JSON.encode(S.SCHEMA_VERSION) + ":" + _SAMPLE_JSON.encode(DATASET_SCHEMA_VERSION) + "," \
    + _SAMPLE_JSON.encode(S.KEY) + ":"
_SEP = {k: "," + _SAMPLE_JSON.encode(k) + ":" for k in (S.EPISODE, S.FRAME, S.MEASUREMENT, S.TARGETS)}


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
    digest: str = ""                      # content_digest of the raw input (the journal keeps it for --resume)
    joined: memoryview | None = None      # the samples' blobs in one buffer, when they came from a spill file


# ---- one episode (runs in a worker) -------------------------------------------------------------

def _episode_dt(meta: dict[str, Any]) -> float:
    dt = meta.get("dt")
    if dt is None and meta.get("fps"):
        dt = 1.0 / float(meta["fps"])
    return dt  # type: ignore[return-value]  # validated by compute_targets


_EPISODE_ID = re.compile(r"[A-Za-z0-9_-]{1,%d}" % MAX_EPISODE_ID)   # schemas/episode.schema.json episode_id


def _relative(root: Path, source: str) -> str:
    """``source`` relative to the raw root when it lies inside it (the ``file`` of quarantine records)."""
    try:
        return Path(source).resolve().relative_to(Path(root).resolve()).as_posix()
    except (ValueError, OSError):
        return source


def _quarantined_episode(root: Path, episode: str, source: str, meta: dict[str, Any], frames: int,
                         problems: list[str], digest: str = "") -> EpisodeResult:
    record = Quarantine.episode_record(episode, _relative(Path(root), source), "; ".join(problems), problems,
                                       frames)
    return EpisodeResult(episode=episode, source=source, meta=meta, frames_seen=frames, samples=[],
                         rows=[], quarantine=[record], stats=StatsAccumulator().to_state(),
                         problems=problems, digest=digest)


def safe_meta(meta: Any) -> dict[str, Any]:
    """The episode metadata later stages may record (index.json, the journal): only JSON with finite
    numbers, names as strings — whatever an unvalidated ``episode.json`` held."""
    if not isinstance(meta, dict):
        return {}
    out: dict[str, Any] = {}
    for k, v in meta.items():
        if k in ("town", "weather"):
            if isinstance(v, str):
                out[k] = v
        elif finite_json(v):
            try:
                json.dumps(v, allow_nan=False)
            except (TypeError, ValueError, RecursionError):
                continue
            out[k] = v
    return out


def episode_id_problem(episode: str) -> str | None:
    """Why an id taken from the input cannot name an episode (schema: ``[A-Za-z0-9_-]{1,72}``); None if it can."""
    if _EPISODE_ID.fullmatch(episode):
        return None
    shown = episode.encode("ascii", "backslashreplace").decode("ascii")
    shown = shown if len(shown) <= 80 else shown[:77] + "..."
    return (f"{shown}: episode id must be 1 to {MAX_EPISODE_ID} of A-Z a-z 0-9 _ - (it becomes part of WebDataset "
            f"keys and tar member names); rename the folder")


DIGEST_PREFIX = "2-"    # content digests hashing measurements in record order; older ones are not compared


def record_json(measurement: Any) -> str:
    """A measurement's compact JSON in record order, as the sample JSON holds it (NaN, and a value JSON
    has no type for, written anyway: this is also what the content digest hashes of quarantined frames)."""
    return _record_json(measurement)[0]


def _record_json(measurement: Any) -> tuple[str, bool]:
    """:func:`record_json`, and whether it is the sample JSON's own encoding (no ``repr`` of a foreign value)."""
    try:
        return _RECORD_JSON.encode(measurement), True
    except TypeError:
        return _RECORD_JSON_ANY.encode(measurement), False


def content_digest(ep: RawEpisode, data: list[dict[str, bytes]] | None = None,
                   limits: Limits = DEFAULT_LIMITS, records: list[str] | None = None) -> str:
    """A sha256 of everything ingest took from one episode's raw input: metadata, each frame's
    measurement (its compact JSON in record order), problems and image bytes (``data[i]`` when
    already read, else read here; ``records[i]`` the frame's :func:`record_json` when already made).

    Equal raw input gives an equal digest whatever the workers; ``--resume`` compares it with the
    journal's to refuse input that changed since the interrupted run. Whitespace
    edits of a JSON file do not change it; reordering its keys does (the sample JSON keeps the
    record's order). The value starts with :data:`DIGEST_PREFIX`.
    """
    h = hashlib.sha256()

    def put(value: Any) -> None:
        h.update(json.dumps(value, sort_keys=True, default=repr, allow_nan=True).encode("utf-8", "surrogatepass"))
        h.update(b"\0")

    put([ep.episode, ep.meta, ep.problems, ep.missing])
    for i, f in enumerate(ep.frames):
        put([f.frame, f.source, f.problems, sorted(f.images)])
        h.update((records[i] if records is not None else record_json(f.measurement)).encode("ascii"))
        h.update(b"\0")
        for member in sorted(f.images):
            blob = (data[i] if data is not None and i < len(data) else {}).get(member)
            if blob is None:
                try:
                    blob = f.images[member].read(limits.max_member_bytes)
                except (LimitExceeded, OSError) as e:
                    blob = f"unreadable: {e}".encode("utf-8", "backslashreplace")
            h.update(hashlib.sha256(blob).digest())
    return DIGEST_PREFIX + h.hexdigest()


def _sample_json(key: str, episode: str, frame: int, record: str, targets: dict[str, Any]) -> bytes:
    """The sample JSON document, byte-identical to ``_SAMPLE_JSON.encode`` of the whole document, with the
    measurement's :func:`record_json` spliced in: each frame's measurement is encoded once.

    Raises:
        ValueError: a number in the document is not finite (the frame is quarantined, not the run).
    """
    if "NaN" in record or "Infinity" in record:
        record = _SAMPLE_JSON.encode(json.loads(record))   # raises for a non-finite number; a string "NaN" passes
    enc = _SAMPLE_JSON.encode
    return "".join((_HEAD, enc(key), _SEP[S.EPISODE], enc(episode), _SEP[S.FRAME], enc(frame),
                    _SEP[S.MEASUREMENT], record, _SEP[S.TARGETS], enc(targets), "}")).encode("ascii")


def process_episode(reader: Reader, root: Path, episode: str, validation: ValidationConfig,
                    targets_cfg: TargetsConfig) -> EpisodeResult:
    """Read, validate, label and encode one episode (pure: same input → same result).

    Targets are computed over the sequence of *valid* frames in frame order: a quarantined frame
    in the middle of an episode simply is not a point of the future path; a timestamp gap longer
    than ``targets_cfg.max_gap_frames`` frame periods ends the path there (waypoints beyond it are
    masked invalid), and time-based waypoints use the logged timestamps, so gaps are exact.

    Nothing the input holds makes this raise: a failure of reading, validating or labelling the
    episode quarantines it with the reason, a failure of encoding a frame quarantines that frame.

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
    where = str(Path(root) / episode)
    try:
        ep: RawEpisode = reader.read_episode(root, episode)
    except (DatakitError, OSError) as e:
        return _quarantined_episode(root, episode, where, {}, 0, [f"{episode}: cannot be read ({e})"])
    except Exception as e:  # noqa: BLE001 - no input may stop the run; the reason is recorded
        return _quarantined_episode(root, episode, where, {}, 0,
                                    [f"{episode}: cannot be read ({type(e).__name__}: {e}); "
                                     f"this is a datakit bug: please report it"])
    meta = safe_meta(ep.meta)
    try:
        return _process(Path(root), ep, episode, meta, validation, targets_cfg)
    except Exception as e:  # noqa: BLE001 - the episode's failure becomes its quarantine record
        return _quarantined_episode(root, episode, ep.source, meta, len(ep.frames),
                                    [f"{episode}: could not be processed ({type(e).__name__}: {e}); "
                                     f"if the input is valid, this is a datakit bug: please report it"],
                                    content_digest(ep, None, validation.limits))


def _process(root: Path, ep: RawEpisode, episode: str, meta: dict[str, Any], validation: ValidationConfig,
             targets_cfg: TargetsConfig) -> EpisodeResult:
    limits = validation.limits
    bad_id = episode_id_problem(episode)
    if bad_id is not None:
        return _quarantined_episode(root, episode, ep.source, meta, len(ep.frames), [bad_id],
                                    content_digest(ep, None, limits))
    verdict = validate_episode(ep, validation)
    if not verdict.ok:
        # the frames' own reading problems are often the cause (an unreadable shard leaves no image at
        # all): say them too, or the record would name only the symptom
        frame_problems = list(dict.fromkeys(p for f in ep.frames for p in f.problems))
        extra = frame_problems[:5] + ([f"… and {len(frame_problems) - 5} more frame problem(s)"]
                                      if len(frame_problems) > 5 else [])
        return _quarantined_episode(root, episode, ep.source, meta, verdict.frames_seen, verdict.problems + extra,
                                    content_digest(ep, None, limits))
    encoded = [_record_json(raw.measurement) for raw in ep.frames]    # once per frame: digest and sample JSON
    digest = content_digest(ep, [v.data for v in verdict.frames], limits, [text for text, _ in encoded])
    quarantine: list[dict[str, Any]] = []
    valid = []
    keys: set[str] = set()
    for raw, v, record in zip(ep.frames, verdict.frames, encoded):
        key = sample_key(episode, raw.frame)
        if v.ok and key in keys:   # the reader yields one frame per index; guard the tar anyway
            v.add(raw.source, f"frame index {raw.frame} occurs twice in the episode")
        if not v.ok:
            quarantine.append(Quarantine.frame_record(episode, raw.frame, v.file, v.reason, v.problems))
            continue
        keys.add(key)
        valid.append((key, raw, v, record))
    try:
        targets = compute_targets([raw.measurement for _, raw, _, _ in valid], _episode_dt(meta),
                                  targets_cfg, meta.get("geo_reference"))
    except (SchemaError, ConfigError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        return _quarantined_episode(root, episode, ep.source, meta, verdict.frames_seen,
                                    [f"{ep.source}: targets cannot be derived ({e})"], digest)

    samples, rows, stats = [], [], StatsAccumulator()
    for (key, raw, v, record), tgt in zip(valid, targets):
        m = raw.measurement
        members = [(f"{name}.{raw.images[name].ext.lower().replace('jpeg', 'jpg')}", v.data[name])
                   for name in IMAGE_MEMBERS if name in v.data]
        try:
            if record[1]:
                document = _sample_json(key, episode, raw.frame, record[0], tgt)
            else:                      # a value JSON has no type for: the encoder says so, as it always did
                document = _SAMPLE_JSON.encode({S.SCHEMA_VERSION: DATASET_SCHEMA_VERSION, S.KEY: key,
                                                S.EPISODE: episode, S.FRAME: raw.frame, S.MEASUREMENT: m,
                                                S.TARGETS: tgt}).encode()
            members.append((JSON_MEMBER, document))
            sample = encode_sample(key, members)
        except ValueError as e:        # e.g. a target that came out non-finite: the frame, not the run
            v.add(raw.source, f"sample cannot be written ({e})")
            quarantine.append(Quarantine.frame_record(episode, raw.frame, v.file, v.reason, v.problems))
            continue
        samples.append(sample)
        classes = {Col.BRANCH: tgt[T.BRANCH], Col.COMMAND: m[F.COMMAND], Col.LIGHT: tgt.get(T.LIGHT),
                   Col.LEAD_CLASS: tgt.get(T.LEAD_CLASS)}
        rows.append({Col.KEY: key, Col.EPISODE: episode, Col.FRAME: raw.frame, Col.SPEED: tgt[T.SPEED], **classes})
        stats.add(sample_numeric_fields(m, tgt, validation.limits.max_numeric_leaves), classes)
    quarantine.sort(key=lambda r: r["frame"])
    return EpisodeResult(episode=episode, source=ep.source, meta=meta, frames_seen=verdict.frames_seen,
                         samples=samples, rows=rows, quarantine=quarantine, stats=stats.to_state(),
                         missing=list(ep.missing), digest=digest)


_WORKER: dict[str, Any] = {}


def _init_worker(reader: Reader, root: Path, validation: ValidationConfig, targets_cfg: TargetsConfig,
                 spill_dir: Path) -> None:
    _WORKER.update(reader=reader, root=root, validation=validation, targets=targets_cfg,
                   spill_dir=spill_dir)


def _work(episode: str) -> EpisodeResult:
    """One episode in a worker. The sample bytes travel through a spill file, not the result
    pipe: one write here and one mapping in the main process cost far less CPU than pickling
    megabytes through a 64 KiB pipe, and the main process is the serial part of the run."""
    w = _WORKER
    res = process_episode(w["reader"], w["root"], episode, w["validation"], w["targets"])
    if res.samples:
        path = w["spill_dir"] / f".spill-{os.getpid()}-{episode}{PARTIAL_SUFFIX}"
        index, offset = [], 0
        for sample in res.samples:
            index.append((sample.key, offset, len(sample.blob), sample.members))
            offset += len(sample.blob)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            write_all(fd, [sample.blob for sample in res.samples])    # one writev per episode
        finally:
            os.close(fd)
        res.samples, res.spill = [], (str(path), index)
    return res


def _unspill(res: EpisodeResult) -> EpisodeResult:
    """Map a worker's spill file into ``res.samples`` (views of its pages, nothing copied) and delete it."""
    if res.spill is not None:
        path, index = res.spill
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            populate = getattr(mmap, "MAP_POPULATE", 0)  # Linux: map every page at once, not one fault each
            data = memoryview(mmap.mmap(f.fileno(), size, flags=mmap.MAP_SHARED | populate, prot=mmap.PROT_READ)
                              if size else b"")
        os.unlink(path)                # the mapping keeps the pages until the samples are written
        res.samples = [EncodedSample(key, data[o:o + n], members) for key, o, n, members in index]
        res.spill, res.joined = None, data
    return res


def episode_results(make_reader: Callable[[], Reader], root: Path, episodes: list[str],
                    validation: ValidationConfig, targets_cfg: TargetsConfig, workers: int = 1,
                    prefetch: int = 2, spill_dir: Path | None = None) -> Iterator[EpisodeResult]:
    """Stage: the result of each episode, in the order given.

    Args:
        make_reader: builds the raw-format reader (called once here, or once for the pool).
        root: the raw root.
        episodes: episode ids, in output order.
        validation: validation options (``keep_bytes`` on: the bytes validated are the bytes written).
        targets_cfg: how targets are derived.
        workers: processes; 1 reads in this process.
        prefetch: episodes in flight per worker (bounds memory).
        spill_dir: where workers leave each result's sample bytes (``.spill-*.partial`` files,
            removed as they are consumed); required with more than one worker.

    Raises:
        WorkerCrashError: a worker process died (killed, out of memory).
    """
    if workers == 1 or len(episodes) <= 1:
        reader = make_reader()
        for e in episodes:
            yield process_episode(reader, root, e, validation, targets_cfg)
        return
    assert spill_dir is not None, "workers need a spill directory"
    methods = mp.get_all_start_methods()
    ctx = mp.get_context("fork" if "fork" in methods else "spawn")
    # ProcessPoolExecutor rather than Pool: a worker that dies (OOM killer) breaks the pool with an
    # error instead of leaving the run waiting forever for its result
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(make_reader(), root, validation, targets_cfg, spill_dir))
    try:
        todo = iter(episodes)
        pending: deque[tuple[str, Future[EpisodeResult]]] = deque()
        gc.freeze()      # forked workers: the collector must not write to every inherited page (copy-on-write)
        try:
            for e in todo:
                pending.append((e, pool.submit(_work, e)))
                if len(pending) >= workers * prefetch:
                    break
        finally:
            gc.unfreeze()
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
            elif not pending:
                pool.shutdown(wait=False)    # nothing more for the workers: they exit while the last result is written
            yield result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
