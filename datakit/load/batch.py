"""Batch assembly inside a loader worker: read a batch's frames by offsets, decode them into reused buffers.

:func:`fill_batches` turns *jobs* (the window rows of one batch, from :mod:`datakit.load.loader`'s
epoch order) into batches: every frame a batch needs is read once (one ``pread`` spanning its
contiguous members, :class:`datakit.store.shards.ShardFile`), decoded (:mod:`datakit.load.preprocess`) and
copied at once into its cell of the batch buffers, which a :class:`BufferPool` reuses from batch
to batch in shared memory. The batch keys are those of :mod:`datakit.load.keys`.
"""

from __future__ import annotations

import json
import math
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping

import cv2
import numpy as np
import torch

from datakit.errors import LoaderError, MissingKeyError, SchemaError, ShardCorruptError
from datakit.load.config import LoaderConfig
from datakit.load.keys import (
    BRANCH_TARGETS,
    FRAME,
    INDEX,
    KEY,
    LIST_TARGETS,
    MEASUREMENT_PREFIX,
    N_BRANCHES,
    ROWS_N,
    SKIPPED,
    SLOT,
    TARGET_PREFIX,
    TARGETS,
)
from datakit.load.order import num_batches
from datakit.load.windows import WindowIndex
from datakit.schema import JSON_MEMBER, SEG_MEMBER, S
from datakit.store.shards import ShardCache
from datakit.store.source import DatasetSource

__all__ = ["Members", "Plan", "Job", "FrameCache", "BufferPool",
           "fill_batches", "attach_side", "image_layout", "target_shapes"]

_SPAN_SLACK = 16 * 1024              # bytes of unwanted data one read may span (headers, padding)


# ---- what to read -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Members:
    """Which members a loader reads, and where they lie in the shards, per frame row."""

    images: tuple[str, ...]     # cameras, then seg_front when asked for
    json: bool                  # measurements or targets asked for
    offsets: np.ndarray         # (N, M, 2) int64 [offset, size] of each member of ``names``
    span: np.ndarray            # (N, 2) int64 [offset, size] of one read covering a row's members
    merged: np.ndarray          # (N,) bool: the span wastes ≤ _SPAN_SLACK bytes, read it at once

    @property
    def names(self) -> tuple[str, ...]:
        return (*self.images, *((JSON_MEMBER,) if self.json else ()))

    @classmethod
    def build(cls, images: tuple[str, ...], json_member: bool, offsets: Mapping[str, np.ndarray]) -> "Members":
        """From ``member → (N, 2)`` offsets (:func:`datakit.load.windows.member_offsets`)."""
        names = (*images, *((JSON_MEMBER,) if json_member else ()))
        where = np.stack([offsets[m] for m in names], axis=1)             # (N, M, 2)
        begin = where[:, :, 0].min(axis=1)
        end = (where[:, :, 0] + where[:, :, 1]).max(axis=1)
        slack = (end - begin) - where[:, :, 1].sum(axis=1)
        return cls(images, json_member, where, np.stack([begin, end - begin], axis=1), slack <= _SPAN_SLACK)

    def offset(self, member: str) -> np.ndarray:
        """(N, 2) ``[offset, size]`` of one member per frame row."""
        return self.offsets[:, self.names.index(member)]


@dataclass
class Plan:
    """Everything a worker needs to build its batches (picklable; shared by fork)."""

    cfg: LoaderConfig
    source: DatasetSource
    windows: WindowIndex
    members: Members
    widths: dict[str, int]                          # measurement path → vector width
    target_shapes: dict[str, tuple[int, ...]]       # target name → per-frame shape
    side: dict[str, Any]                            # name → SideData store
    rank: int
    world_size: int
    files: ShardCache

    def __post_init__(self) -> None:
        # JSON → fixed arrays without re-parsing paths per frame: (batch key, path parts, width)
        self.measurement_paths = [(MEASUREMENT_PREFIX + p, tuple(p.split(".")), w) for p, w in self.widths.items()]
        names = self.members.names
        self.span_text = f"member{'s' if len(names) > 1 else ''} {', '.join(names)}"   # for messages

    @property
    def batches(self) -> int:
        return num_batches(len(self.windows), self.cfg.order(), self.world_size)

    def key(self, row: int) -> str:
        return self.windows.table.key(row)

    def where(self, row: int) -> str:
        """URL of the shard holding a frame row, for messages."""
        table = self.windows.table
        return self.source.where(table.shards[table.shard[row]])

    def read(self, row: int, member: str) -> bytes:
        """One member's bytes of one frame row; errors name the shard URL and the sample."""
        offset, size = self.members.offset(member)[row].tolist()
        key = self.key(row)
        return self._shard(row, key).read(offset, size, f"sample {key} member {member}")

    def read_frame(self, row: int, key: str) -> list[Any]:
        """The wanted members of frame row ``row`` (sample ``key``) in ``members.names`` order
        (bytes or memoryviews)."""
        m = self.members
        where = m.offsets[row].tolist()
        shard = self._shard(row, key)
        if m.merged[row]:       # one pread for the run of members (per-sample overhead)
            begin, size = m.span[row].tolist()
            blob = memoryview(shard.read(begin, size, f"sample {key} {self.span_text}"))
            return [blob[o - begin:o - begin + n] for o, n in where]
        return [shard.read(o, n, f"sample {key} member {name}") for name, (o, n) in zip(m.names, where)]

    def decoders(self) -> list[tuple[str, Callable[[Any], np.ndarray]]]:
        """``(member, decode)`` of each image member (:meth:`Preprocess.decoder`), made where used:
        the fast ones are closures, which do not pickle."""
        pre = self.cfg.preprocess
        return [(m, pre.decoder(seg=m == SEG_MEMBER)) for m in self.members.images]

    def _shard(self, row: int, key: str | None = None) -> Any:
        table = self.windows.table
        try:
            return self.files.get(table.shards[table.shard[row]])
        except ShardCorruptError as e:
            raise ShardCorruptError(f"{e}; needed for sample {key or self.key(row)}") from e


# ---- one frame ----------------------------------------------------------------------------------


_JSON = json.JSONDecoder()      # its decode() on str: json.loads without the bytes encoding sniffing

def _field(record: Mapping[str, Any], parts: tuple[str, ...]) -> Any:
    value: Any = record
    for part in parts:
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    return value


def _json_fields(plan: Plan, doc: Any, row: int) -> dict[str, Any]:
    """The requested measurement fields and targets of one sample JSON (frame row ``row``): values
    that fill their fixed-shape batch cells (a plain number for a scalar cell, else an array of
    the cell's shape)."""
    out: dict[str, Any] = {}
    measurement = doc.get(S.MEASUREMENT) if isinstance(doc, dict) else None
    targets = doc.get(S.TARGETS) if isinstance(doc, dict) else None
    if not isinstance(measurement, dict) or not isinstance(targets, dict):
        raise SchemaError(f"sample {plan.key(row)}: JSON lacks the 'measurement'/'targets' objects")
    for name, parts, width in plan.measurement_paths:
        value = _field(measurement, parts)
        if value is None:
            out[name] = np.nan
        elif width == 1 and isinstance(value, (int, float)):   # the common case: no array built
            out[name] = value
        else:
            vec = np.asarray(value, np.float32).reshape(-1)
            if len(vec) != width:
                raise SchemaError(f"sample {plan.key(row)}: {name} has {len(vec)} values, expected {width}")
            out[name] = vec
    for name, shape in plan.target_shapes.items():
        dtype, fill = TARGETS[name]
        value = targets.get(name)
        if value is None:
            out[TARGET_PREFIX + name] = fill
        elif not shape and isinstance(value, (int, float)):
            out[TARGET_PREFIX + name] = value
        else:
            arr = np.asarray(value, dtype)
            if arr.shape != shape:
                raise SchemaError(f"sample {plan.key(row)}: target {name} has shape {arr.shape}, "
                                  f"expected {shape}")
            out[TARGET_PREFIX + name] = arr
    return out


def load_frame(plan: Plan, row: int, decoders: list[tuple[str, Callable[[Any], np.ndarray]]] | None = None
               ) -> dict[str, Any]:
    """Read and decode the wanted members of one frame row (``decoders``: :meth:`Plan.decoders`).

    Raises:
        ShardCorruptError: a member cannot be read or decoded (names the shard URL and the sample).
    """
    out: dict[str, Any] = {}
    key = plan.key(row)
    data = plan.read_frame(row, key)
    for (m, decode), blob in zip(decoders if decoders is not None else plan.decoders(), data):
        try:
            out[m] = decode(blob)
        except ValueError as e:
            raise ShardCorruptError(f"{plan.where(row)}: sample {key} member {m}: {e}; "
                                    f"run `datakit verify`") from e
    if plan.members.json:
        try:    # written as UTF-8 by ingest (str.encode); a bad byte is a UnicodeDecodeError (a ValueError)
            doc = _JSON.decode(str(data[-1], "utf-8"))
        except ValueError as e:
            raise ShardCorruptError(f"{plan.where(row)}: sample {key} member json: "
                                    f"not valid JSON ({e}); run `datakit verify`") from e
        try:    # a sample JSON ingest did not write (wrong types, shapes): a corrupt sample, skippable
            out.update(_json_fields(plan, doc, row))
        except (SchemaError, TypeError, ValueError) as e:
            raise ShardCorruptError(f"{plan.where(row)}: sample {key} member json: {e}; run `datakit verify`") from e
    return out


class FrameCache:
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


# ---- batch buffers ------------------------------------------------------------------------------

def _empty(shape: tuple[int, ...], dtype: torch.dtype, shared: bool) -> torch.Tensor:
    # In a worker, build the batch straight in shared memory, so handing it to the main process
    # copies nothing. `_new_shared` is private but is what torch's default_collate calls for the
    # same purpose; the public `share_memory_()` copies into a new segment, touching every page
    # (docs/loader.md, "PyTorch APIs the loader relies on").
    if not shared:
        return torch.empty(shape, dtype=dtype)
    proto = torch.empty(0, dtype=dtype)
    storage = proto._typed_storage()._new_shared(math.prod(shape))
    return proto.new(storage).resize_(*shape)


_FREE, _FILLING, _HELD = 0, 1, 2        # states of a pool slot


class BufferPool:
    """Image batch buffers reused from batch to batch (shared with the workers, allocated once).

    Fresh memory costs a page fault per 4 KiB on first touch, which for 256×256 images costs as
    much as decoding them (``docs/loader.md``); so each worker owns ``slots`` buffers, fills a
    free one and sends only its number. The main process hands the caller tensors made with
    ``torch.from_numpy`` of fresh numpy views of the slot: every tensor or view derived from them
    shares that storage, which keeps the numpy view alive, so a weak reference to the view tells
    when nothing refers to the batch any more and the slot is free again. A worker that finds
    none of its slots free allocates a fresh buffer instead, so holding on to batches is always
    safe and never blocks.
    """

    def __init__(self, layout: Mapping[str, tuple[tuple[int, ...], torch.dtype]], batch: int, workers: int,
                 slots: int, shared: bool) -> None:
        self.layout, self.slots = dict(layout), slots
        self.buffers = [{m: _empty((batch, *shape), dtype, shared) for m, (shape, dtype) in layout.items()}
                        for _ in range(workers * slots)]
        self.flags = torch.zeros(max(workers * slots, 1), dtype=torch.int32)
        if shared:
            self.flags.share_memory_()
        self._held: dict[int, list[weakref.ref]] = {}     # main side: slot → views handed out

    def __getstate__(self) -> dict[str, Any]:              # workers never hold the main side's views
        return {**self.__dict__, "_held": {}}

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
        """Main side: tensors over a filled slot, now held by the caller until they all die."""
        self.release()
        self.flags.numpy()[slot] = _HELD
        views = {m: t.numpy()[:n] for m, t in self.buffers[slot].items()}
        self._held[slot] = [weakref.ref(v) for v in views.values()]
        return {m: torch.from_numpy(v) for m, v in views.items()}

    def release(self) -> None:
        """Main side: free every held slot whose views nothing refers to any more."""
        f = self.flags.numpy()
        for slot, refs in list(self._held.items()):
            if all(r() is None for r in refs):
                f[slot] = _FREE
                del self._held[slot]


# ---- the stages ---------------------------------------------------------------------------------

@dataclass
class Job:
    """One batch to build."""

    epoch: int
    batch: int                  # batch number inside the epoch
    ids: np.ndarray             # (n,) window ids
    rows: np.ndarray            # (n, L) frame rows


@dataclass
class _Cells:
    """Where one batch is written: the image cells of each member and the per-frame field arrays."""

    slot: int | None                                # pool slot of the image tensors (None: fresh)
    images: dict[str, torch.Tensor]                 # member → (n, L, ...) tensors handed to the caller
    cells: dict[str, np.ndarray]                    # member → uint8 array decoded images are copied into
    places: list[tuple[str, np.ndarray | None, Any]]  # (member, flat view or None, CHW planes or None)
    fields: dict[str, np.ndarray]                   # batch key → (n, L, ...) measurement / target values


class _Assembler:
    """The steps of :func:`fill_batches` for one worker: cells → decode → drop unreadable → assemble."""

    def __init__(self, plan: Plan, pool: BufferPool, worker: int, shared: bool, cache: FrameCache) -> None:
        self.plan, self.pool, self.worker, self.shared, self.cache = plan, pool, worker, shared, cache
        self.pre, self.history = plan.cfg.preprocess, plan.cfg.history
        self.decoders = plan.decoders()
        self.scratch: dict[str, np.ndarray] = {}        # uint8 staging of normalised cameras, reused
        self.planes: dict[tuple[str, int], list[list[list[np.ndarray]]]] = {}   # (member, slot) → [i][t] planes
        self.field_specs = {**{MEASUREMENT_PREFIX + p: ((w,), np.float32) for p, w in plan.widths.items()},
                            **{TARGET_PREFIX + t: (shape, TARGETS[t][0]) for t, shape in plan.target_shapes.items()}}

    def _normalised(self, member: str) -> bool:
        return member != SEG_MEMBER and self.pre.normalised

    def cells(self, n: int, length: int) -> _Cells:
        """Step 1: take a pool slot (or fresh tensors) and lay out where every decoded image goes."""
        slot = self.pool.acquire(self.worker)
        images = self.pool.tensors(slot, n, self.shared)
        cells: dict[str, np.ndarray] = {}
        for m, tensor in images.items():
            if self._normalised(m):
                if m not in self.scratch:
                    self.scratch[m] = np.empty((self.plan.cfg.batch_size, *tensor.shape[1:]), np.uint8)
                cells[m] = self.scratch[m][:n]
            else:
                cells[m] = tensor.numpy()
        # Multi-plane images go into the (C, H, W) cell's planes, written by cv2.split (HWC → CHW ~5×
        # faster than a strided copy, as fast as a plain copy); the plane views of a pool slot or of
        # the scratch are made once and reused. Single-plane images are copied into the cell.
        places: list[tuple[str, np.ndarray | None, Any]] = []
        for m, arr in cells.items():
            if arr.ndim == 5 and arr.shape[2] > 1:
                base = -1 if m in self.scratch else slot
                if base is None:
                    places.append((m, None, [[list(c) for c in w] for w in arr]))
                    continue
                if (m, base) not in self.planes:
                    full = self.scratch[m] if base == -1 else self.pool.buffers[base][m].numpy()
                    self.planes[m, base] = [[list(c) for c in w] for w in full]
                places.append((m, None, self.planes[m, base]))
            else:
                places.append((m, arr if arr.ndim == 4 else arr[:, :, 0], None))     # (n, L, H, W) view
        fields = {k: np.empty((n, length, *shape), dtype) for k, (shape, dtype) in self.field_specs.items()}
        return _Cells(slot, images, cells, places, fields)

    def decode(self, job: Job, out: _Cells) -> dict[int, str]:
        """Step 2: decode every frame the batch needs once, in row order, and copy it into all its cells.

        Returns:
            Unreadable frame rows → why (skip mode; otherwise the first one raises).
        """
        plan, cache, split = self.plan, self.cache, cv2.split
        caching = cache.budget > 0
        length = job.rows.shape[1]
        wants = [(m, arr.shape[2:] if m == SEG_MEMBER else (*arr.shape[3:], arr.shape[2]))
                 for m, arr in out.cells.items()]
        unique, inverse = np.unique(job.rows, return_inverse=True)
        flat = np.argsort(inverse.reshape(-1), kind="stable")           # cells grouped by unique row
        bounds = np.searchsorted(inverse.reshape(-1)[flat], np.arange(len(unique) + 1)).tolist()
        cell_i, cell_t = (a.tolist() for a in np.divmod(flat, length))
        bad: dict[int, str] = {}
        for u, row in enumerate(unique.tolist()):
            frame = cache.get(row) if caching else None
            if frame is None:
                try:
                    frame = load_frame(plan, row, self.decoders)
                except ShardCorruptError as e:
                    if not plan.cfg.skip_corrupt:
                        raise
                    bad[row] = str(e)
                    continue
                if caching:
                    cache.put(row, frame)
            for m, want in wants:                                       # every frame the size of the first
                img = frame[m]
                if img.shape != want:
                    raise SchemaError(f"sample {plan.key(row)}: {m} is {img.shape[1]}×{img.shape[0]} px, "
                                      f"the first frame {want[1]}×{want[0]}; set preprocess.resize to "
                                      f"load mixed sizes")
            for c in range(bounds[u], bounds[u + 1]):
                i, t = cell_i[c], cell_t[c]
                for m, view, plane in out.places:
                    if view is None:
                        split(frame[m], plane[i][t])
                    else:
                        view[i, t] = frame[m].reshape(view.shape[2:])      # (H, W) or (H, W, 1)
                for k, arr in out.fields.items():
                    arr[i, t] = frame[k]
        return bad

    def drop_unreadable(self, job: Job, bad: dict[int, str], out: _Cells) -> tuple[np.ndarray, list[tuple[str, str]]]:
        """Step 3: drop the windows that hold an unreadable frame, compacting the survivors to the front.

        Returns:
            ``(keep (n,) bool, [(sample key, reason)] of the dropped windows)``.

        Raises:
            ShardCorruptError: every window of the batch is unreadable.
        """
        keep = np.ones(len(job.rows), bool)
        skipped: list[tuple[str, str]] = []
        if not bad:
            return keep, skipped
        for i, window in enumerate(job.rows.tolist()):
            reason = next((bad[r] for r in window if r in bad), None)
            if reason is not None:
                keep[i] = False
                skipped.append((self.plan.key(window[self.history - 1]), reason))
        if not keep.any():
            raise ShardCorruptError(f"every window of batch {job.batch} (epoch {job.epoch}) is "
                                    f"unreadable; first: {skipped[0][1]}")
        k = int(keep.sum())
        for arr in (*out.cells.values(), *out.fields.values()):
            arr[:k] = arr[keep]
        out.cells = {m: a[:k] for m, a in out.cells.items()}
        out.fields = {name: a[:k] for name, a in out.fields.items()}
        return keep, skipped

    def assemble(self, job: Job, out: _Cells, keep: np.ndarray, skipped: list[tuple[str, str]]
                 ) -> tuple[np.ndarray, dict[str, Any]]:
        """Step 4: normalise cameras into their tensors and put the batch dict together."""
        plan = self.plan
        rows = job.rows[keep]                                # (B, L)
        k = len(rows)
        for m, tensor in out.images.items():
            if self._normalised(m):
                self.pre.normalise(out.cells[m], out=tensor.numpy()[:k])
        batch: dict[str, Any] = {KEY: [plan.key(int(r)) for r in rows[:, self.history - 1]],
                                 INDEX: job.ids[keep].copy(),
                                 FRAME: plan.windows.table.frame[rows]}
        if out.slot is None:
            batch.update({m: t[:k] for m, t in out.images.items()})
        else:
            batch[SLOT], batch[ROWS_N] = out.slot, k
        batch.update(out.fields)        # small arrays travel pickled by value; tensors made in the main process
        batch[SKIPPED] = skipped
        return rows, batch


def fill_batches(jobs: Iterator[Job], plan: Plan, pool: BufferPool, worker: int, shared: bool,
                 cache: FrameCache) -> Iterator[tuple[np.ndarray, dict[str, Any]]]:
    """Stage: decode every frame a batch needs once, in row order, straight into the batch buffers.

    Each decoded image is copied into its cell(s) at once and dropped, so the decoder's output
    memory stays hot; windows with an unreadable frame are dropped (skip mode) or raise.
    Yields ``(rows (B, L), batch)``; a batch in a pool slot carries :data:`SLOT`/:data:`ROWS_N`
    instead of its image tensors.
    """
    steps = _Assembler(plan, pool, worker, shared, cache)
    for job in jobs:
        out = steps.cells(*job.rows.shape)                   # where each decoded image goes
        bad = steps.decode(job, out)                         # each frame decoded once, copied to its cells
        keep, skipped = steps.drop_unreadable(job, bad, out)  # skip mode: windows with an unreadable frame
        yield steps.assemble(job, out, keep, skipped)


def attach_side(stream: Iterator[tuple[np.ndarray, dict[str, Any]]], plan: Plan) -> Iterator[dict[str, Any]]:
    """Stage: join each frame's vectors from every side store, by sample key → ``(B, L, D)``."""
    for rows, batch in stream:
        flat = rows.reshape(-1)
        for name, side in plan.side.items():         # RowSide bindings (datakit.load.side.bind_rows)
            try:
                vectors = np.asarray(side.take(flat))
            except MissingKeyError as e:
                raise MissingKeyError(f"side data {name!r}: {e}") from None
            if vectors.ndim < 1 or len(vectors) != len(flat):
                raise LoaderError(f"side data {name!r}: returned shape {vectors.shape} for {len(flat)} frames")
            batch[name] = np.ascontiguousarray(vectors.reshape(*rows.shape, -1))
        yield batch


# ---- shapes, probed once --------------------------------------------------------------------------

def image_layout(plan: Plan) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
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


def target_shapes(plan: Plan) -> dict[str, tuple[int, ...]]:
    """Shapes of the requested targets: scalars, or list targets as found in the first sample."""
    if not plan.cfg.targets:
        return {}
    doc = json.loads(plan.read(0, JSON_MEMBER))
    shapes = {}
    for name in plan.cfg.targets:
        if name not in LIST_TARGETS:
            shapes[name] = ()
            continue
        value = doc.get(S.TARGETS, {}).get(name)
        if value is None and name in BRANCH_TARGETS:     # a frame without a route: every branch is like waypoints
            like = doc.get(S.TARGETS, {}).get(BRANCH_TARGETS[name])
            value = None if like is None else [like] * N_BRANCHES
        if value is None:
            raise SchemaError(f"sample {plan.key(0)}: target {name} is absent; cannot size it")
        shapes[name] = np.asarray(value).shape
    return shapes
