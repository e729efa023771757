"""The streaming loader: windows of frames of a processed dataset as batches of tensors (``docs/loader.md``).

Every training and caching stage reads data through :class:`Loader`, configured by one
:class:`LoaderConfig`. The order of an epoch is a pure function of the index and
``(seed, epoch, rank)`` (:mod:`datakit.load.windows`); batch ``j`` of a rank is built by DataLoader
worker ``(j - first) % workers``, and PyTorch hands batches back round-robin, so a rank's batch
sequence is the same whatever the number of workers, and resuming at batch ``k`` needs nothing
but ``(epoch, k)``. Inside each worker :mod:`datakit.load.batch` reads every frame by the offsets the
shard sidecars record (one ``pread`` for its run of members), from whichever shard holds it, and
decodes only the members asked for (:mod:`datakit.load.preprocess`) straight into reused
shared-memory batch buffers.

The batch keys are the contract of :mod:`datakit.load.keys`.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import warnings
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datakit.errors import ConfigError, DatakitError, LoaderError
from datakit.load.batch import (
    BufferPool,
    FrameCache,
    Job,
    Members,
    Plan,
    attach_side,
    fill_batches,
    image_layout,
    target_shapes,
)
from datakit.load.config import LoaderConfig
from datakit.load.keys import FRAME, INDEX, KEY, MEASUREMENT_PREFIX, ROWS_N, SKIPPED, SLOT, TARGET_PREFIX
from datakit.load.order import epoch_order
from datakit.load.side import SideData, bind_rows
from datakit.load.windows import WindowIndex, load_frame_table, member_offsets, select_windows
from datakit.schema import JSON_MEMBER, SEG_MEMBER
from datakit.store.index import FRAMES_FILE, INDEX_FILE, STATS_FILE, load_index
from datakit.store.shards import ShardCache
from datakit.store.source import DatasetSource
from datakit.store.stats import load_stats

__all__ = ["Loader"]

_ERROR = "__error__"            # item carrying a worker's DatakitError to the main process


# ---- what to read, and in which order ---------------------------------------------------------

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


def _jobs(plan: Plan, epoch: int, first: int, worker: int, workers: int) -> Iterator[Job]:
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
        yield Job(current, j, ids, plan.windows.rows(ids))
        p += workers


class _Stream(IterableDataset):
    """One rank's batches from the position in ``start`` on; in a DataLoader each worker builds its share.

    ``start`` is a shared ``[epoch, first batch]`` tensor set by the main process before each
    iteration, so persistent workers pick up the new position without being restarted.
    """

    def __init__(self, plan: Plan, pool: BufferPool) -> None:
        self.plan, self.pool = plan, pool
        self.start = torch.zeros(2, dtype=torch.int64).share_memory_()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        plan, (epoch, first) = self.plan, self.start.tolist()
        self.pool.reset(worker)
        cache = FrameCache(plan.cfg.cache_mb * 2**20 if plan.cfg.window > 1 else 0)
        jobs = _jobs(plan, epoch, first, worker, workers)             # this worker's batches, in order
        batches = fill_batches(jobs, plan, self.pool, worker,         # decoded into (B, L, ...) pool buffers
                               shared=info is not None, cache=cache)
        batches = attach_side(batches, plan)                           # vectors of side stores, by key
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


def _pin(batch: dict[str, Any]) -> None:
    # After the pool slot's image tensors are attached (the DataLoader's own pin thread would see
    # only the numpy arrays a worker sends, and pin nothing): every tensor, images included, is
    # copied into page-locked memory so `.to("cuda", non_blocking=True)` overlaps the copy.
    for name, value in batch.items():
        if isinstance(value, torch.Tensor):
            batch[name] = value.pin_memory()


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
        source = DatasetSource(cfg.dataset, cfg.cache_dir, verify_sha256=cfg.remote_sha256)
        for rel in (INDEX_FILE, FRAMES_FILE):
            source.fetch(rel)
        index = load_index(source.root)
        table = load_frame_table(source.root, cfg.split, index)
        windows = WindowIndex(table, cfg.window, cfg.frame_skip, cfg.history - 1 if cfg.pad_history else 0)
        if cfg.shards or cfg.keys:      # only the windows whose current frame is selected (caching workers)
            windows = select_windows(windows, cfg.history - 1, cfg.shards, cfg.keys)  # type: ignore[assignment]
        images = (*cfg.cameras, *((SEG_MEMBER,) if cfg.seg else ()))
        wants_json = bool(cfg.measurements or cfg.targets)
        names = (*images, *((JSON_MEMBER,) if wants_json else ()))
        members = Members.build(images, wants_json, member_offsets(source, index, table, names))
        rank, world = _distributed(cfg)
        side = dict(side or {})
        taken = {KEY, INDEX, FRAME, *images}
        clash = sorted(n for n in side if n in taken or n.startswith((MEASUREMENT_PREFIX, TARGET_PREFIX, "__")))
        if clash:
            raise ConfigError(f"side: name(s) {', '.join(clash)} clash with batch keys; rename them")
        keys: list[str] = []

        def keys_of_rows() -> list[str]:            # built once, shared by every store that binds rows
            if not keys:
                keys.extend(table.key(r) for r in range(len(table)))
            return keys
        bound = {name: bind_rows(store, keys_of_rows, table.key) for name, store in side.items()}
        self._plan = Plan(cfg=cfg, source=source, windows=windows, members=members,
                          widths=_measurement_widths(source, cfg.measurements), target_shapes={},
                          side=bound, rank=rank, world_size=world, files=ShardCache(source.open_shard))
        self._plan.target_shapes = target_shapes(self._plan) if len(table) else {}
        self._images = image_layout(self._plan) if len(table) and images else {}
        self._stream: _Stream | None = None
        self._dl: DataLoader | None = None
        self._busy = False
        epoch_order(windows, dataclasses.replace(cfg.order(), shuffle=False), 0, rank, world)  # fail early
        self._epoch, self._batch = cfg.epoch, 0
        self.skipped: dict[int, list[tuple[str, str]]] = {}   # epoch → [(sample key, reason)] (skip mode)

    # -- size and position --
    @property
    def windows(self) -> int:
        """Windows in the split: Σ over segments (runs of consecutive frames) of frames − window + 1."""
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
                "frame_skip": self.cfg.frame_skip, "pad_history": self.cfg.pad_history,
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

    def _new_pool(self) -> BufferPool:
        slots = self.cfg.prefetch + 3 if self.cfg.workers else 3   # in flight + the two the caller may hold + spare
        return BufferPool(self._images, self.cfg.batch_size, max(self.cfg.workers, 1), slots,
                          shared=self.cfg.workers > 0)

    def _dataloader(self, stream: _Stream, persistent: bool) -> DataLoader | None:
        cfg = self.cfg
        if not cfg.workers:
            return None
        return DataLoader(stream, batch_size=None, num_workers=cfg.workers, collate_fn=_identity,
                          prefetch_factor=cfg.prefetch, worker_init_fn=_init_worker, pin_memory=False,
                          multiprocessing_context=_context(cfg), persistent_workers=persistent)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        if self._batch >= len(self):
            self._epoch, self._batch = self._epoch + 1, 0
        stream, dl, owned = self._take_stream()
        stream.start[0], stream.start[1] = self._epoch, self._batch
        pool = stream.pool
        pin = self.cfg.pin_memory and torch.cuda.is_available()     # pinning needs a CUDA device
        pool.release()                  # batches of the last pass dropped since: their slots are free
        batches: Iterator[dict[str, Any]] = iter(stream) if dl is None else iter(dl)
        try:
            for batch in batches:
                if _ERROR in batch:
                    raise batch[_ERROR]
                if SLOT in batch:
                    batch.update(pool.received(batch.pop(SLOT), batch.pop(ROWS_N)))
                _as_tensors(batch)
                if pin:
                    _pin(batch)
                skipped = batch.pop(SKIPPED)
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
            # Release the DataLoader (and its workers) now: kept alive by this frame behind a
            # traceback, its workers can wait seconds for a result queue that is already gone.
            del batches, dl
            if owned:
                self._busy = False

    def close(self) -> None:
        """Stop the persistent worker processes (also done when the loader is garbage-collected).

        Dropping the last reference to the DataLoader frees its iterator, whose finaliser stops
        the workers at once (the iterator holds no reference back to the DataLoader, so no cycle
        collector is involved); a live iteration's own references go when it ends.
        """
        self._dl = self._stream = None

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
