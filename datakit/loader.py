"""The streaming loader: windows of frames of a processed dataset as batches of tensors (``docs/loader.md``).

Every training and caching stage reads data through :class:`Loader`, configured by one
:class:`LoaderConfig`. The order of an epoch is a pure function of the index and
``(seed, epoch, rank)`` (:mod:`datakit.windows`); batch ``j`` of a rank is built by DataLoader
worker ``(j - first) % workers``, and PyTorch hands batches back round-robin, so a rank's batch
sequence is the same whatever the number of workers, and resuming at batch ``k`` needs nothing
but ``(epoch, k)``. Each frame's members are read with one ``pread`` each at the offsets the
shard sidecars record, from whichever shard holds them, and only the members asked for are
decoded (:mod:`datakit.preprocess`), straight into reused shared-memory batch buffers.

Batch keys (``B`` windows, ``L = history + future`` frames per window, oldest first)::

    key                  list[str] (B,)   sample key of each window's current frame (index history-1)
    index                int64 (B,)       window id (0 … N-1 over the split, ``datakit.windows``)
    frame                int64 (B, L)     frame numbers
    rgb_front …          uint8 (B, L, C, H, W), float32 when preprocess has mean/std
    seg_front            uint8 (B, L, H, W) CARLA tags
    measurement.<path>   float32 (B, L, D) numeric leaves of the measurement record; NaN if absent
    targets.<name>       (B, L, ...) derived targets; absent class labels are IGNORE_INDEX
    <side name>          (B, L, D) vectors from a SideData store, by sample key
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping, Protocol, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datakit.dataset import INDEX_FILE, FRAMES_FILE, STATS_FILE, load_index, load_stats
from datakit.errors import ConfigError, DatakitError, LoaderError, MissingKeyError, SchemaError, ShardCorruptError
from datakit.preprocess import Preprocess
from datakit.schema import CAMERAS, JSON_MEMBER, SEG_MEMBER, T
from datakit.windows import (UNEVEN, DatasetSource, OrderConfig, ShardFiles, WindowIndex, epoch_order,
                             load_frame_table, member_offsets, num_batches)

__all__ = ["KEY", "INDEX", "FRAME", "MEASUREMENT_PREFIX", "TARGET_PREFIX", "IGNORE_INDEX", "TARGETS",
           "LoaderConfig", "SideData", "ArraySideData", "Loader"]

KEY, INDEX, FRAME = "key", "index", "frame"     # batch keys of the window bookkeeping
MEASUREMENT_PREFIX = "measurement."             # batch key of a measurement field: "measurement.speed"
TARGET_PREFIX = "targets."                      # batch key of a target: "targets.waypoints"
IGNORE_INDEX = -100                             # absent class label (torch cross_entropy's default)
# Derived targets the loader can batch: name → (dtype, fill when absent).
TARGETS: dict[str, tuple[Any, Any]] = {
    T.WAYPOINTS: (np.float32, np.nan), T.WAYPOINTS_VALID: (np.bool_, False),
    T.LEAD_CLASS: (np.int64, IGNORE_INDEX), T.LIGHT: (np.int64, IGNORE_INDEX),
    T.BRANCH: (np.int64, IGNORE_INDEX), T.EGO_STATE: (np.float32, np.nan), T.SPEED: (np.float32, np.nan),
}
_MIN_CHUNKS_PER_BLOCK = 8      # fewer episode chunks per shuffle block leave batches correlated
_SKIPPED = "__skipped__"        # batch entry carrying skipped samples from a worker to the main process
_ERROR = "__error__"            # item carrying a worker's DatakitError to the main process


@dataclass
class LoaderConfig:
    """Options of one loader; ``fingerprint()`` hashes the preprocessing only."""

    dataset: str = ""                               # dataset directory or fsspec URL (s3://…, memory://…)
    split: str = "train"                            # split of the dataset to read
    cameras: tuple[str, ...] = (CAMERAS[0],)        # camera members to decode (schema.CAMERAS)
    seg: bool = False                               # also decode the segmentation (seg_front)
    measurements: tuple[str, ...] = ()              # measurement fields, dotted paths ("speed", "imu.gyroscope")
    targets: tuple[str, ...] = ()                   # derived targets (keys of TARGETS)
    preprocess: Preprocess = field(default_factory=Preprocess)   # applied to every camera (and seg geometry)
    history: int = 1                                # frames T up to and including the current one
    future: int = 0                                 # frames after the current one (MPN next-frame target)
    batch_size: int = 64                            # windows per batch
    drop_last: bool = False                         # drop each rank's final partial batch
    shuffle: bool = True                            # shuffle chunk order and samples (seeded by seed, epoch)
    seed: int = 0                                   # seed of every permutation
    epoch: int = 0                                  # first epoch to read (advanced after each full pass)
    chunk_windows: int = 16                         # windows per episode chunk, the unit of the order shuffle
    shuffle_buffer: int = 1024                      # windows per shuffle block (rounded up to whole batches)
    uneven: str = "pad"                             # equal ranks: "pad" (repeat windows) | "drop" (truncate)
    workers: int = 0                                # DataLoader worker processes (0 = in this process)
    prefetch: int = 2                               # batches in flight per worker
    infinite: bool = False                          # never stop: epoch after epoch, each re-shuffled
    skip_corrupt: bool = False                      # skip unreadable samples (counted, reported) instead of raising
    cache_mb: float = 64.0                          # MiB of decoded frames kept per worker when windows overlap
    cache_dir: str = ""                             # local mirror of a remote dataset ("" → ~/.cache/datakit)
    rank: int | None = None                         # None → torch.distributed's rank (0 when not initialised)
    world_size: int | None = None                   # None → torch.distributed's world size (1 when not)
    pin_memory: bool = False                        # pin batches (for CUDA training)
    persistent_workers: bool = True                 # keep worker processes from epoch to epoch
    start_method: str = ""                          # worker start: "fork" | "spawn" | "forkserver";
    #                                                 "" → fork where the OS has it (starts in ms, even
    #                                                 inside torch.multiprocessing.spawn'ed ranks)

    def __post_init__(self) -> None:
        self.dataset = str(self.dataset)
        if not self.dataset:
            raise ConfigError("dataset: give a dataset directory or URL")
        if isinstance(self.preprocess, Mapping):
            self.preprocess = Preprocess.from_dict(self.preprocess)
        if not isinstance(self.preprocess, Preprocess):
            raise ConfigError(f"preprocess: expected a Preprocess, got {type(self.preprocess).__name__}")
        for name in ("cameras", "measurements", "targets"):
            value = getattr(self, name)
            value = (value,) if isinstance(value, str) else tuple(value)
            if len(set(value)) != len(value) or not all(isinstance(v, str) and v for v in value):
                raise ConfigError(f"{name}: expected distinct non-empty names, got {list(value)}")
            setattr(self, name, value)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad:
            raise ConfigError(f"cameras: {', '.join(bad)} unknown; choose from {', '.join(CAMERAS)}")
        bad = [t for t in self.targets if t not in TARGETS]
        if bad:
            raise ConfigError(f"targets: {', '.join(bad)} unknown; choose from {', '.join(TARGETS)}")
        if not (self.cameras or self.seg or self.measurements or self.targets):
            raise ConfigError("cameras/seg/measurements/targets: nothing to load; ask for at least one member")
        for name, low in (("history", 1), ("future", 0), ("batch_size", 1), ("chunk_windows", 1),
                          ("shuffle_buffer", 1), ("workers", 0), ("prefetch", 1), ("epoch", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ConfigError(f"{name}: expected an integer ≥ {low}, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed: expected an integer ≥ 0, got {self.seed!r}")
        if self.uneven not in UNEVEN:
            raise ConfigError(f"uneven: expected one of {', '.join(UNEVEN)}, got {self.uneven!r}")
        if not (isinstance(self.cache_mb, (int, float)) and math.isfinite(self.cache_mb) and self.cache_mb >= 0):
            raise ConfigError(f"cache_mb: expected MiB ≥ 0, got {self.cache_mb!r}")
        if self.start_method and self.start_method not in mp.get_all_start_methods():
            raise ConfigError(f"start_method: expected one of {', '.join(mp.get_all_start_methods())}, "
                              f"got {self.start_method!r}")
        if (self.rank is None) != (self.world_size is None):
            raise ConfigError("rank/world_size: give both or neither (neither → torch.distributed)")
        if self.world_size is not None and not (isinstance(self.world_size, int) and self.world_size >= 1
                                                and isinstance(self.rank, int) and 0 <= self.rank < self.world_size):
            raise ConfigError(f"rank/world_size: need 0 ≤ rank < world_size, got {self.rank!r}/{self.world_size!r}")
        if self.shuffle and self.shuffle_buffer < _MIN_CHUNKS_PER_BLOCK * self.chunk_windows:
            warnings.warn(f"shuffle_buffer={self.shuffle_buffer} holds fewer than {_MIN_CHUNKS_PER_BLOCK} "
                          f"episode chunks of chunk_windows={self.chunk_windows}: neighbouring frames stay "
                          f"correlated inside batches; raise shuffle_buffer to ≥ "
                          f"{_MIN_CHUNKS_PER_BLOCK * self.chunk_windows} or lower chunk_windows",
                          UserWarning, stacklevel=3)

    @property
    def window(self) -> int:
        """Frames per window, ``history + future``."""
        return self.history + self.future

    def order(self) -> OrderConfig:
        """The options that fix the epoch order."""
        return OrderConfig(batch_size=self.batch_size, shuffle=self.shuffle, seed=self.seed,
                           chunk_windows=self.chunk_windows, shuffle_buffer=self.shuffle_buffer,
                           uneven=self.uneven, drop_last=self.drop_last)

    def fingerprint(self) -> str:
        """Stable hash of the preprocessing config only (keys caches of preprocessed inputs)."""
        return self.preprocess.fingerprint()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for ``config.json`` next to a stage's outputs)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["preprocess"] = self.preprocess.to_dict()
        return json.loads(json.dumps(d))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LoaderConfig":
        """Inverse of :meth:`to_dict`; unknown keys are a :class:`ConfigError`."""
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ConfigError(f"loader: unknown option(s) {', '.join(unknown)}")
        return cls(**dict(d))


class SideData(Protocol):
    """A store of per-sample vectors (e.g. the embedding cache) joined into batches by sample key."""

    def get(self, keys: Sequence[str]) -> np.ndarray:
        """Return ``(len(keys), D)`` vectors in key order; raise MissingKeyError naming an absent key."""
        ...


class ArraySideData:
    """An in-memory :class:`SideData`: ``vectors[i]`` belongs to ``keys[i]``."""

    def __init__(self, keys: Sequence[str], vectors: np.ndarray, name: str = "side data") -> None:
        vectors = np.asarray(vectors)
        if vectors.ndim != 2 or len(vectors) != len(keys):
            raise ValueError(f"{name}: expected ({len(keys)}, D) vectors for {len(keys)} keys, got {vectors.shape}")
        self.name = name
        self.vectors = vectors
        self._row = {k: i for i, k in enumerate(keys)}

    def get(self, keys: Sequence[str]) -> np.ndarray:
        try:
            return self.vectors[[self._row[k] for k in keys]]
        except KeyError as e:
            raise MissingKeyError(f"{self.name}: no vector for sample key {e.args[0]!r} "
                                  f"({len(self._row)} keys stored)") from None


# ---- members and their offsets ------------------------------------------------------------------

@dataclass(frozen=True)
class _Members:
    """Which members a loader reads, and their data offsets per frame row."""

    images: tuple[str, ...]                 # cameras, then seg_front when asked for
    json: bool                              # measurements or targets asked for
    offsets: dict[str, np.ndarray]          # member → (N, 2) int64 [offset, size] per frame row

    @property
    def names(self) -> tuple[str, ...]:
        return (*self.images, *((JSON_MEMBER,) if self.json else ()))


def _measurement_widths(source: DatasetSource, paths: Sequence[str]) -> dict[str, int]:
    """Vector width of each requested measurement field, from the numeric leaves in ``stats.json``."""
    if not paths:
        return {}
    source.fetch(STATS_FILE)
    names = set(load_stats(source.root)["fields"])
    widths = {}
    for p in paths:
        if p in names:
            widths[p] = 1
            continue
        idx = [n[len(p) + 1:-1] for n in names if n.startswith(p + "[") and n.endswith("]")]
        idx = [int(i) for i in idx if i.isdigit()]
        if idx:
            widths[p] = max(idx) + 1
            continue
        leaves = sorted(n for n in names if n.startswith(p + "."))
        hint = f"; give a numeric leaf such as {', '.join(leaves[:4])}" if leaves else ""
        raise ConfigError(f"measurements: {p!r} is not a numeric field of this dataset{hint}")
    return widths


def _field(record: Mapping[str, Any], path: str) -> Any:
    value: Any = record
    for part in path.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    return value


# ---- the worker-side pipeline -------------------------------------------------------------------

@dataclass
class _Plan:
    """Everything a worker needs to build its batches (picklable; shared by fork)."""

    cfg: LoaderConfig
    source: DatasetSource
    windows: WindowIndex
    members: _Members
    widths: dict[str, int]
    target_shapes: dict[str, tuple[int, ...]]
    side: dict[str, SideData]
    rank: int
    world_size: int
    files: ShardFiles

    @property
    def batches(self) -> int:
        return num_batches(len(self.windows), self.cfg.order(), self.world_size)

    def key(self, row: int) -> str:
        return self.windows.table.key(row)

    def read(self, row: int, member: str) -> bytes:
        """One member's bytes of one frame row; errors name the shard URL and the sample."""
        table = self.windows.table
        rel = table.shards[table.shard[row]]
        offset, size = self.members.offsets[member][row]
        try:
            return self.files.read(int(table.shard[row]), int(offset), int(size))
        except (ShardCorruptError, OSError) as e:
            raise ShardCorruptError(f"{self.source.where(rel)}: sample {self.key(row)} member {member}: "
                                    f"{e}; run `datakit verify`") from e


@dataclass
class _Job:
    epoch: int
    batch: int                  # batch number inside the epoch
    ids: np.ndarray             # (n,) window ids
    rows: np.ndarray            # (n, L) frame rows


def _jobs(plan: _Plan, epoch: int, first: int, worker: int, workers: int) -> Iterator[_Job]:
    """The batches this worker builds: stream positions ``worker, worker + workers, …`` from batch
    ``first`` of ``epoch`` (the stream runs on into later epochs when ``infinite``)."""
    bs, nb = plan.cfg.batch_size, plan.batches
    current, order = -1, np.zeros(0, np.int64)
    p = worker
    while plan.cfg.infinite or first + p < nb:
        e, j = divmod(first + p, nb)
        if epoch + e != current:
            current = epoch + e
            order = epoch_order(plan.windows, plan.cfg.order(), current, plan.rank, plan.world_size)
        ids = order[j * bs:(j + 1) * bs]
        yield _Job(current, j, ids, plan.windows.rows(ids))
        p += workers


class _FrameCache:
    """LRU of decoded frames by row, bounded in bytes (0 disables it); windows that overlap share frames."""

    def __init__(self, budget: float) -> None:
        self.budget = budget
        self.used = 0
        self._items: OrderedDict[int, tuple[dict[str, Any], int]] = OrderedDict()

    def get(self, row: int) -> dict[str, Any] | None:
        hit = self._items.get(row)
        if hit is None:
            return None
        self._items.move_to_end(row)
        return hit[0]

    def put(self, row: int, frame: dict[str, Any]) -> None:
        if self.budget <= 0:
            return
        size = sum(v.nbytes for v in frame.values() if isinstance(v, np.ndarray))
        self._items[row] = (frame, size)
        self.used += size
        while self.used > self.budget and self._items:
            _, (_, dropped) = self._items.popitem(last=False)
            self.used -= dropped


_LIST_TARGETS = (T.WAYPOINTS, T.WAYPOINTS_VALID, T.EGO_STATE)


def _json_fields(plan: _Plan, doc: Any, key: str) -> dict[str, np.ndarray]:
    """The requested measurement fields and targets of one sample JSON, as fixed-shape arrays."""
    out: dict[str, np.ndarray] = {}
    try:
        measurement, targets = doc["measurement"], doc["targets"]
    except (KeyError, TypeError) as e:
        raise SchemaError(f"sample {key}: JSON lacks 'measurement'/'targets' ({e!r})") from None
    for path, width in plan.widths.items():
        value = _field(measurement, path)
        vec = np.full(width, np.nan, np.float32)
        if value is not None:
            flat = np.asarray(value, np.float32).reshape(-1)
            if len(flat) != width:
                raise SchemaError(f"sample {key}: measurement {path} has {len(flat)} values, expected {width}")
            vec[:] = flat
        out[MEASUREMENT_PREFIX + path] = vec
    for name, shape in plan.target_shapes.items():
        dtype, fill = TARGETS[name]
        value = targets.get(name)
        arr = np.full(shape, fill, dtype)
        if value is not None:
            got = np.asarray(value, dtype)
            if got.shape != shape:
                raise SchemaError(f"sample {key}: target {name} has shape {got.shape}, expected {shape}")
            arr[...] = got
        out[TARGET_PREFIX + name] = arr
    return out


def _load_frame(plan: _Plan, row: int) -> dict[str, Any]:
    """Read and decode the wanted members of one frame row."""
    pre, out = plan.cfg.preprocess, {}
    for m in plan.members.images:
        data = plan.read(row, m)
        try:
            out[m] = pre.seg(data) if m == SEG_MEMBER else pre.image(data)
        except ValueError as e:
            rel = plan.windows.table.shards[plan.windows.table.shard[row]]
            raise ShardCorruptError(f"{plan.source.where(rel)}: sample {plan.key(row)} member {m}: {e}; "
                                    f"run `datakit verify`") from e
    if plan.members.json:
        data = plan.read(row, JSON_MEMBER)
        try:
            doc = json.loads(data)
        except ValueError as e:
            rel = plan.windows.table.shards[plan.windows.table.shard[row]]
            raise ShardCorruptError(f"{plan.source.where(rel)}: sample {plan.key(row)} member json: "
                                    f"not valid JSON ({e}); run `datakit verify`") from e
        out.update(_json_fields(plan, doc, plan.key(row)))
    return out


def _empty(shape: tuple[int, ...], dtype: torch.dtype, shared: bool) -> torch.Tensor:
    # In a worker, build the batch straight in shared memory, so handing it to the main process
    # copies nothing (what torch's default_collate does too).
    if not shared:
        return torch.empty(shape, dtype=dtype)
    proto = torch.empty(0, dtype=dtype)
    storage = proto._typed_storage()._new_shared(math.prod(shape))
    return proto.new(storage).resize_(*shape)


_FREE, _FILLING, _HELD = 0, 1, 2        # states of a pool slot
_use_count = getattr(torch._C, "_storage_Use_Count", None)


class _Pool:
    """Image batch buffers reused from batch to batch (shared with the workers, allocated once).

    Fresh memory costs a page fault per 4 KiB on first touch, which for 256×256 images costs as
    much as decoding them (``docs/loader.md``); so each worker owns ``slots`` buffers, fills a
    free one and sends only its number. The main process hands out views of the slot and marks it
    free again once no tensor refers to its storage any more (storage use count). A worker that
    finds none of its slots free allocates a fresh buffer instead, so holding on to batches is
    always safe and never blocks.
    """

    def __init__(self, layout: Mapping[str, tuple[tuple[int, ...], torch.dtype]], batch: int, workers: int,
                 slots: int, shared: bool) -> None:
        self.layout, self.slots = dict(layout), slots
        count = workers * slots if _use_count is not None else 0
        self.buffers = [{m: _empty((batch, *shape), dtype, shared) for m, (shape, dtype) in layout.items()}
                        for _ in range(count)]
        self.base = [{m: _use_count(t.untyped_storage()._cdata) for m, t in b.items()} for b in self.buffers]
        self.flags = torch.zeros(max(count, 1), dtype=torch.int32)
        if shared:
            self.flags.share_memory_()
        self._held: list[int] = []

    def reset(self, worker: int) -> None:
        """Worker side, when an iteration starts: free this worker's slots left filling by an
        abandoned one (the DataLoader dropped those batches; no tensor refers to them)."""
        f = self.flags.numpy()[worker * self.slots:(worker + 1) * self.slots]
        f[f == _FILLING] = _FREE

    def acquire(self, worker: int) -> int | None:
        """Worker side: take a free slot of this worker (or None: allocate fresh)."""
        f = self.flags.numpy()
        for slot in range(worker * self.slots, min((worker + 1) * self.slots, len(self.buffers))):
            if f[slot] == _FREE:
                f[slot] = _FILLING
                return slot
        return None

    def tensors(self, slot: int | None, n: int, shared: bool) -> dict[str, torch.Tensor]:
        """The image tensors of a batch of ``n`` windows: slot views, or fresh tensors."""
        if slot is None:
            return {m: _empty((n, *shape), dtype, shared) for m, (shape, dtype) in self.layout.items()}
        return {m: t[:n] for m, t in self.buffers[slot].items()}

    def received(self, slot: int, n: int) -> dict[str, torch.Tensor]:
        """Main side: the views of a filled slot, now held by the caller until its tensors die."""
        self.release()
        self.flags.numpy()[slot] = _HELD
        self._held.append(slot)
        return {m: t[:n] for m, t in self.buffers[slot].items()}

    def release(self) -> None:
        """Main side: free every held slot whose storage nothing refers to any more."""
        f = self.flags.numpy()
        for slot in list(self._held):
            if all(_use_count(t.untyped_storage()._cdata) <= self.base[slot][m]
                   for m, t in self.buffers[slot].items()):
                f[slot] = _FREE
                self._held.remove(slot)


_SLOT, _ROWS_N = "__slot__", "__n__"    # batch entries naming the pool slot of a worker's batch


def _place(dst: np.ndarray, img: np.ndarray) -> None:
    """Copy one decoded image into its batch cell: ``(C, H, W)`` from HWC, or ``(H, W)``."""
    if img.ndim == 2 or img.shape[2] == 1:
        dst.reshape(img.shape[:2])[...] = img.reshape(img.shape[:2])
    else:   # HWC → CHW: cv2.split writes each plane in place, ~5× faster than a strided copy
        cv2.split(img, list(dst))


def _fill(jobs: Iterator[_Job], plan: _Plan, pool: _Pool, worker: int, shared: bool,
          cache: _FrameCache) -> Iterator[tuple[np.ndarray, dict[str, Any]]]:
    """Stage: decode every frame a batch needs once, in row order, straight into the batch buffers.

    Each decoded image is copied into its cell(s) at once and dropped, so the decoder's output
    memory stays hot; windows with an unreadable frame are dropped (skip mode) or raise.
    """
    pre, history = plan.cfg.preprocess, plan.cfg.history
    scratch: dict[str, np.ndarray] = {}        # uint8 staging of normalised cameras, reused
    field_specs = {**{MEASUREMENT_PREFIX + p: ((w,), np.float32) for p, w in plan.widths.items()},
                   **{TARGET_PREFIX + t: (shape, TARGETS[t][0]) for t, shape in plan.target_shapes.items()}}
    for job in jobs:
        n, length = job.rows.shape
        slot = pool.acquire(worker)
        images = pool.tensors(slot, n, shared)
        cells: dict[str, np.ndarray] = {}
        for m, tensor in images.items():
            if m != SEG_MEMBER and pre.normalised:
                if m not in scratch:
                    scratch[m] = np.empty((plan.cfg.batch_size, *tensor.shape[1:]), np.uint8)
                cells[m] = scratch[m][:n]
            else:
                cells[m] = tensor.numpy()
        fields = {k: np.empty((n, length, *shape), dtype) for k, (shape, dtype) in field_specs.items()}
        unique, inverse = np.unique(job.rows, return_inverse=True)
        inverse = inverse.reshape(job.rows.shape)
        bad: dict[int, str] = {}
        for u, row in enumerate(unique.tolist()):
            frame = cache.get(row)
            if frame is None:
                try:
                    frame = _load_frame(plan, row)
                except ShardCorruptError as e:
                    if not plan.cfg.skip_corrupt:
                        raise
                    bad[row] = str(e)
                    continue
                cache.put(row, frame)
            for i, t in zip(*np.nonzero(inverse == u)):
                for m, arr in cells.items():
                    img = frame[m]
                    want = arr.shape[2:] if m == SEG_MEMBER else (*arr.shape[3:], arr.shape[2])
                    if img.shape[:2] != want[:2] or (img.ndim == 3 and img.shape[2] != want[2]):
                        raise SchemaError(f"sample {plan.key(row)}: {m} is {img.shape[1]}×{img.shape[0]} px, "
                                          f"the first frame {want[1]}×{want[0]}; set preprocess.resize to "
                                          f"load mixed sizes")
                    _place(arr[i, t], img)
                for k, arr in fields.items():
                    arr[i, t] = frame[k]
        keep = np.ones(n, bool)
        skipped: list[tuple[str, str]] = []
        if bad:
            for i, window in enumerate(job.rows.tolist()):
                reason = next((bad[r] for r in window if r in bad), None)
                if reason is not None:
                    keep[i] = False
                    skipped.append((plan.key(window[history - 1]), reason))
            if not keep.any():
                raise ShardCorruptError(f"every window of batch {job.batch} (epoch {job.epoch}) is "
                                        f"unreadable; first: {skipped[0][1]}")
            k = int(keep.sum())
            for arr in (*cells.values(), *fields.values()):
                arr[:k] = arr[keep]                          # compact the survivors to the front
            cells = {m: a[:k] for m, a in cells.items()}
            fields = {name: a[:k] for name, a in fields.items()}
        rows = job.rows[keep]                                # (B, L)
        k = len(rows)
        for m, tensor in images.items():
            if m != SEG_MEMBER and pre.normalised:
                pre.normalise(cells[m], out=tensor.numpy()[:k])
        batch: dict[str, Any] = {KEY: [plan.key(int(r)) for r in rows[:, history - 1]],
                                 INDEX: job.ids[keep].copy(),
                                 FRAME: plan.windows.table.frame[rows]}
        if slot is None:
            batch.update({m: t[:k] for m, t in images.items()})
        else:
            batch[_SLOT], batch[_ROWS_N] = slot, k
        batch.update(fields)            # small arrays travel pickled by value; tensors made in _as_tensors
        batch[_SKIPPED] = skipped
        yield rows, batch


def _attach_side(stream: Iterator[tuple[np.ndarray, dict[str, Any]]], plan: _Plan) -> Iterator[dict[str, Any]]:
    """Stage: join each frame's vectors from every side store, by sample key → ``(B, L, D)``."""
    for rows, batch in stream:
        if plan.side:
            keys = [plan.key(int(r)) for r in rows.reshape(-1)]
            for name, store in plan.side.items():
                try:
                    vectors = np.asarray(store.get(keys))
                except MissingKeyError as e:
                    raise MissingKeyError(f"side data {name!r}: {e}") from None
                if vectors.ndim < 1 or len(vectors) != len(keys):
                    raise LoaderError(f"side data {name!r}: get() returned shape {vectors.shape} "
                                      f"for {len(keys)} keys")
                batch[name] = np.ascontiguousarray(vectors.reshape(*rows.shape, -1))
        yield batch


class _Stream(IterableDataset):
    """One rank's batches from the position in ``start`` on; in a DataLoader each worker builds its share.

    ``start`` is a shared ``[epoch, first batch]`` tensor set by the main process before each
    iteration, so persistent workers pick up the new position without being restarted.
    """

    def __init__(self, plan: _Plan, pool: _Pool) -> None:
        self.plan, self.pool = plan, pool
        self.start = torch.zeros(2, dtype=torch.int64).share_memory_()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        plan, (epoch, first) = self.plan, self.start.tolist()
        self.pool.reset(worker)
        cache = _FrameCache(plan.cfg.cache_mb * 2**20 if plan.cfg.window > 1 else 0)
        jobs = _jobs(plan, epoch, first, worker, workers)             # this worker's batches, in order
        batches = _fill(jobs, plan, self.pool, worker,                 # decoded into (B, L, ...) pool buffers
                        shared=info is not None, cache=cache)
        batches = _attach_side(batches, plan)                          # vectors of side stores, by key
        try:
            yield from batches
        except DatakitError as e:       # hand the error itself to the main process (clean message)
            yield {_ERROR: e}


def _as_tensors(batch: dict[str, Any]) -> None:
    # Small per-batch arrays cross the process boundary as numpy (pickled by value): as tensors
    # each would cost a shared-memory segment and a file-descriptor hand-over.
    for name, value in batch.items():
        if isinstance(value, np.ndarray):
            batch[name] = torch.from_numpy(value)


def _identity(batch: Any) -> Any:
    return batch


def _init_worker(_: int) -> None:
    torch.set_num_threads(1)        # one decoding process per core; no intra-op threads on top


def _context(cfg: LoaderConfig) -> Any:
    method = cfg.start_method or ("fork" if "fork" in mp.get_all_start_methods() else "")
    return mp.get_context(method) if method else None


def _distributed(cfg: LoaderConfig) -> tuple[int, int]:
    if cfg.world_size is not None:
        return int(cfg.rank or 0), cfg.world_size
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _image_layout(plan: _Plan) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Per-window shape and dtype of each image member, from the first readable frame."""
    pre, length = plan.cfg.preprocess, plan.cfg.window
    for row in range(len(plan.windows.table)):
        try:
            frame = {m: pre.seg(plan.read(row, m)) if m == SEG_MEMBER else pre.image(plan.read(row, m))
                     for m in plan.members.images}
        except (ShardCorruptError, ValueError):
            if plan.cfg.skip_corrupt:
                continue
            raise
        return {m: ((length, *img.shape), torch.uint8) if m == SEG_MEMBER else
                ((length, img.shape[2], *img.shape[:2]), torch.float32 if pre.normalised else torch.uint8)
                for m, img in frame.items()}
    raise ShardCorruptError(f"{plan.source.url}: no readable frame in split {plan.cfg.split!r}")


def _target_shapes(plan: _Plan) -> dict[str, tuple[int, ...]]:
    """Shapes of the requested targets: scalars, or list targets as found in the first sample."""
    if not plan.cfg.targets:
        return {}
    doc = json.loads(plan.read(0, JSON_MEMBER))
    shapes = {}
    for name in plan.cfg.targets:
        if name not in _LIST_TARGETS:
            shapes[name] = ()
            continue
        value = doc.get("targets", {}).get(name)
        if value is None:
            raise SchemaError(f"sample {plan.key(0)}: target {name} is absent; cannot size it")
        shapes[name] = np.asarray(value).shape
    return shapes


# ---- the loader ---------------------------------------------------------------------------------

class Loader:
    """Batches of windows of one split, exactly ``len(self)`` per epoch on every rank.

    Iterating reads the current epoch from the current position; when an epoch is complete the
    position moves to the start of the next one (``set_epoch`` moves it explicitly).
    ``state_dict()``/``load_state_dict()`` save and restore that position: a resumed loader yields
    exactly the batches an uninterrupted one would have yielded from there on (the number of
    workers may differ; rank count, split and ordering options must not).

    Args:
        cfg: the loader options.
        side: named :class:`SideData` stores whose vectors are joined into every batch by key.

    Raises:
        ConfigError: a requested member or field is not in the dataset.
        LoaderError: the split has no window, or too few windows for the ranks.
        IndexMismatchError: the dataset's index, frames table and sidecars disagree.
    """

    def __init__(self, cfg: LoaderConfig, side: Mapping[str, SideData] | None = None) -> None:
        self.cfg = cfg
        source = DatasetSource(cfg.dataset, cfg.cache_dir)
        for rel in (INDEX_FILE, FRAMES_FILE):
            source.fetch(rel)
        index = load_index(source.root)
        table = load_frame_table(source.root, cfg.split, index)
        windows = WindowIndex(table, cfg.window)
        images = (*cfg.cameras, *((SEG_MEMBER,) if cfg.seg else ()))
        wants_json = bool(cfg.measurements or cfg.targets)
        names = (*images, *((JSON_MEMBER,) if wants_json else ()))
        members = _Members(images, wants_json, member_offsets(source, index, table, names))
        rank, world = _distributed(cfg)
        side = dict(side or {})
        taken = {KEY, INDEX, FRAME, *images}
        clash = sorted(n for n in side if n in taken or n.startswith((MEASUREMENT_PREFIX, TARGET_PREFIX, "__")))
        if clash:
            raise ConfigError(f"side: name(s) {', '.join(clash)} clash with batch keys; rename them")
        self._plan = _Plan(cfg=cfg, source=source, windows=windows, members=members,
                           widths=_measurement_widths(source, cfg.measurements), target_shapes={},
                           side=side, rank=rank, world_size=world, files=ShardFiles(source, table.shards))
        self._plan.target_shapes = _target_shapes(self._plan) if len(table) else {}
        self._images = _image_layout(self._plan) if len(table) and images else {}
        self._stream: _Stream | None = None
        self._dl: DataLoader | None = None
        self._busy = False
        epoch_order(windows, dataclasses.replace(cfg.order(), shuffle=False), 0, rank, world)  # fail early
        self._epoch, self._batch = cfg.epoch, 0
        self.skipped: dict[int, list[tuple[str, str]]] = {}   # epoch → [(sample key, reason)] (skip mode)

    # -- size and position --
    @property
    def windows(self) -> int:
        """Windows in the split (Σ over episodes of frames − window + 1)."""
        return len(self._plan.windows)

    @property
    def rank(self) -> int:
        return self._plan.rank

    @property
    def world_size(self) -> int:
        return self._plan.world_size

    @property
    def fingerprint(self) -> str:
        """The preprocessing fingerprint (``LoaderConfig.fingerprint()``)."""
        return self.cfg.fingerprint()

    @property
    def epoch(self) -> int:
        """The epoch the next batch belongs to."""
        return self._epoch + (1 if self._batch >= len(self) else 0)

    def __len__(self) -> int:
        """Batches per epoch on this rank (the same on every rank)."""
        return self._plan.batches

    def set_epoch(self, epoch: int) -> None:
        """Start the next iteration at the beginning of ``epoch``."""
        if not isinstance(epoch, int) or epoch < 0:
            raise ConfigError(f"epoch: expected an integer ≥ 0, got {epoch!r}")
        self._epoch, self._batch = epoch, 0

    def _layout(self) -> dict[str, Any]:
        return {"split": self.cfg.split, "windows": self.windows, "window": self.cfg.window,
                "world_size": self.world_size, "rank": self.rank, "batches": len(self),
                "order": dataclasses.asdict(self.cfg.order())}

    def state_dict(self) -> dict[str, Any]:
        """The position: the next batch to yield is batch ``batch`` of epoch ``epoch``."""
        epoch, batch = (self._epoch + 1, 0) if self._batch >= len(self) else (self._epoch, self._batch)
        return {"epoch": epoch, "batch": batch, **self._layout()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from a position saved by :meth:`state_dict`.

        Raises:
            LoaderError: the state belongs to a loader with another split, window, rank layout,
                dataset size or ordering.
        """
        mine = self._layout()
        diff = [f"{k}: saved {state.get(k)!r}, now {v!r}" for k, v in mine.items() if state.get(k) != v]
        if diff:
            raise LoaderError("cannot resume, the loader differs from the saved one: " + "; ".join(diff))
        batch = int(state["batch"])
        if not 0 <= batch <= len(self):
            raise LoaderError(f"cannot resume at batch {batch}: an epoch has {len(self)} batches")
        self._epoch, self._batch = int(state["epoch"]), batch

    # -- iteration --
    def _take_stream(self) -> tuple[_Stream, Any, bool]:
        """The stream (and DataLoader) of the next iteration; reused while no other iteration runs."""
        cfg = self.cfg
        if self._busy:                        # a second live iteration gets its own buffers and workers
            stream = _Stream(self._plan, self._new_pool())
            return stream, self._dataloader(stream, persistent=False), False
        if self._stream is None:
            self._stream = _Stream(self._plan, self._new_pool())
            self._dl = self._dataloader(self._stream, persistent=cfg.persistent_workers) if cfg.workers else None
        self._busy = True
        return self._stream, self._dl, True

    def _new_pool(self) -> _Pool:
        slots = self.cfg.prefetch + 3 if self.cfg.workers else 3   # in flight + the two the caller may hold + spare
        return _Pool(self._images, self.cfg.batch_size, max(self.cfg.workers, 1), slots, shared=self.cfg.workers > 0)

    def _dataloader(self, stream: _Stream, persistent: bool) -> DataLoader | None:
        cfg = self.cfg
        if not cfg.workers:
            return None
        return DataLoader(stream, batch_size=None, num_workers=cfg.workers, collate_fn=_identity,
                          prefetch_factor=cfg.prefetch, worker_init_fn=_init_worker, pin_memory=cfg.pin_memory,
                          multiprocessing_context=_context(cfg), persistent_workers=persistent)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        if self._batch >= len(self):
            self._epoch, self._batch = self._epoch + 1, 0
        stream, dl, owned = self._take_stream()
        stream.start[0], stream.start[1] = self._epoch, self._batch
        pool = stream.pool
        pool.release()                  # batches of the last pass dropped since: their slots are free
        batches: Iterator[dict[str, Any]] = iter(stream) if dl is None else iter(dl)
        try:
            for batch in batches:
                if _ERROR in batch:
                    raise batch[_ERROR]
                if _SLOT in batch:
                    batch.update(pool.received(batch.pop(_SLOT), batch.pop(_ROWS_N)))
                _as_tensors(batch)
                skipped = batch.pop(_SKIPPED)
                if skipped:
                    self.skipped.setdefault(self._epoch, []).extend(skipped)
                self._batch += 1
                if self._batch == len(self):
                    self._end_epoch()
                yield batch
        except GeneratorExit:           # the caller stopped early: keep the workers for the next pass
            raise
        except BaseException:           # an error: stop the workers now, not in the cycle collector
            if owned:
                self.close()
            raise
        finally:
            # Release the DataLoader (and its workers) now: left to the garbage collector behind a
            # traceback, its workers can wait seconds for a result queue that is already gone.
            del batches
            if owned:
                self._busy = False

    def close(self) -> None:
        """Stop the persistent worker processes (also done when the loader is garbage-collected)."""
        dl, self._dl, self._stream = self._dl, None, None
        it = getattr(dl, "_iterator", None)
        if it is not None:
            # DataLoader and its iterator refer to each other; left to the cycle collector, the
            # workers' queues may be finalised first and the shutdown waits seconds per worker.
            it._shutdown_workers()
            dl._iterator = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    def _end_epoch(self) -> None:
        skipped = self.skipped.get(self._epoch, [])
        if skipped:
            warnings.warn(f"{self.cfg.dataset} split {self.cfg.split!r} epoch {self._epoch}: skipped "
                          f"{len(skipped)} unreadable sample(s) (first {skipped[0][0]}: {skipped[0][1]})",
                          UserWarning, stacklevel=3)
        self._epoch, self._batch = self._epoch + 1, 0
