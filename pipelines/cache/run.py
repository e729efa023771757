"""``datakit cache-embeddings``: run a frozen network once over a dataset and store its vectors per input shard.

The stage (``docs/embedding-cache.md``): load the network from its run (weights re-hashed) → the expected
key components (:func:`pipelines.cache.components.expected_components`) → plan which shards lack a
complete file set for that key (``datakit.vectors.writer``) → compute them, each process (torchrun
rank × ``--workers``) claiming its next shard when it finished the last (:mod:`pipelines.cache.claims`: a slow
process costs at most one shard), reading through the loader with ``shards=`` (a window's
history may come from the previous shard) and ``pad_history`` (the history rule) → one process writes
``manifest.json`` once every shard of the dataset is on disk → ``--verify N`` recomputes N random
samples and compares them with the cache.

Rows are written per shard in its sample order: each shard's vectors are gathered in a buffer of the
shard's size and written (``.partial`` + rename, record last) as soon as its last sample arrives, so a
killed run leaves no half-written file under a final name and a rerun continues at shard granularity.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import queue as queue_mod
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from datakit import errors
from datakit.errors import CacheCorruptError, ConfigError, DatakitError, InputNotFoundError, WorkerCrashError
from datakit.load import KEY, TARGET_PREFIX, Loader, LoaderConfig
from datakit.logs import logs_summary
from datakit.outputs import check_apart, output_lock, write_failures
from datakit.schema import T
from datakit.store.frames import Col, load_frames
from datakit.store.index import INDEX_FILE, load_index
from datakit.store.shards import load_offsets
from datakit.vectors import VectorStore, check_vectors
from datakit.vectors.writer import VectorWriter
from pipelines.cache.claims import Claims, group_claims, local_claims
from pipelines.cache.components import FrozenNetwork, cache_info, expected_components, load_frozen
from pipelines.cache.config import CacheConfig
from pipelines.common.adapter import FRONT, unit_images
from pipelines.common.device import resolve_device, set_threads
from pipelines.common.distributed import (
    DistContext,
    all_gather_objects,
    barrier,
    init_distributed,
    run_on_main,
    shutdown,
)

__all__ = ["CacheSummary", "run", "embed_batch", "loader_config", "compute_shards", "verify_cache", "Progress",
           "caching_job", "run_with_ray"]

#: ``progress(done=, total=, samples=)``: shards written so far of the ones to compute, samples computed.
Progress = Callable[..., None]


# ---- one batch, one loader --------------------------------------------------------------------------

def loader_config(net: FrozenNetwork, dataset: str, split: str, batch_size: int = 64, workers: int = 1,
                  shards: Sequence[str] = (), keys: Sequence[str] = ()) -> LoaderConfig:
    """The windows a cache is computed from: the network's frames, window and spacing, the history rule.

    Every frame is the current frame of exactly one window (``pad_history``, no future frame); with
    ``shards``/``keys`` only those windows, in sample order. Rank and world size are fixed (0 of 1):
    the shards are already divided between the processes.
    """
    targets = (T.EGO_STATE,) if net.model == "mpn" else ()
    return LoaderConfig(dataset=str(dataset), split=split, cameras=(FRONT,), preprocess=net.preprocess,
                        history=net.history, frame_skip=net.frame_skip, pad_history=True, targets=targets,
                        shards=tuple(shards), keys=tuple(keys), batch_size=batch_size, workers=workers,
                        shuffle=False, rank=0, world_size=1, persistent_workers=False)


@torch.inference_mode()
def embed_batch(net: FrozenNetwork, batch: Mapping[str, Any], device: torch.device | str = "cpu"
                ) -> dict[str, torch.Tensor]:
    """The network's vectors of a loader batch (:func:`loader_config`): field → (B, D) float32, on ``device``."""
    frames = unit_images(batch[FRONT].to(device, non_blocking=True))        # (B, T, 1, H, W) in [0, 1]
    if net.model == "mpn":
        ego = batch[TARGET_PREFIX + T.EGO_STATE].to(device, torch.float32)   # (B, T, S)
        return dict(net.module.embed(frames, ego))                          # latent_t, latent_next: (B, D)
    if net.model == "dpn":
        return {"dpn_latent": net.module.embed(frames[:, -1])}              # (B, 1, H, W) -> (B, D)
    n = net.history
    return {"eta": net.module(frames[:, -n:].flatten(1, 2))}               # (B, n·1, H, W) -> (B, D)


@dataclass
class _Buffer:
    """One shard's rows until its last sample arrives (sidecar order)."""

    keys: list[str]
    vectors: dict[str, np.ndarray]
    filled: np.ndarray                                      # (N,) bool

    @property
    def complete(self) -> bool:
        return bool(self.filled.all())


def compute_shards(net: FrozenNetwork, writer: VectorWriter, shards: Sequence[str], splits: Mapping[str, str],
                   batch_size: int = 64, loader_workers: int = 1, device: torch.device | str = "cpu",
                   on_shard: Callable[[str, int], None] | None = None) -> int:
    """Compute and write every shard of ``shards`` (split of each in ``splits``); returns the samples computed.

    Raises:
        CacheCorruptError: a shard's samples did not all arrive (the dataset changed while caching).
    """
    by_split: dict[str, list[str]] = {}
    for s in shards:
        by_split.setdefault(splits[s], []).append(s)
    samples = 0
    for split, mine in by_split.items():
        buffers: dict[str, _Buffer] = {}
        where: dict[str, tuple[str, int]] = {}
        for s in mine:
            keys = [e["key"] for e in load_offsets(writer.dataset / s)]
            buffers[s] = _Buffer(keys, {f: np.empty((len(keys), d), np.float32) for f, d in writer.fields.items()},
                                 np.zeros(len(keys), bool))
            where.update((k, (s, i)) for i, k in enumerate(keys))
        loader = Loader(loader_config(net, str(writer.dataset), split, batch_size, loader_workers, shards=mine))
        try:
            for batch in loader:
                vectors = {f: v.float().cpu().numpy() for f, v in embed_batch(net, batch, device).items()}
                for i, key in enumerate(batch[KEY]):
                    shard, pos = where[key]
                    buf = buffers[shard]
                    for f, v in vectors.items():
                        buf.vectors[f][pos] = v[i]
                    buf.filled[pos] = True
                for shard in {where[k][0] for k in batch[KEY]}:
                    buf = buffers[shard]
                    if buf.complete:
                        writer.write(shard, buf.keys, buf.vectors)
                        samples += len(buf.keys)
                        del buffers[shard]
                        if on_shard is not None:
                            on_shard(shard, len(buf.keys))
        finally:
            loader.close()
        if buffers:
            shard, buf = next(iter(buffers.items()))
            raise CacheCorruptError(f"{writer.dataset / shard}: {int(buf.filled.sum())} of {len(buf.keys)} samples "
                                    f"came through the loader; did the dataset change while caching?")
    return samples


# ---- verifying --------------------------------------------------------------------------------------

def verify_cache(net: FrozenNetwork, store: VectorStore, dataset: Path, n: int, seed: int = 0,
                 batch_size: int = 64, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Recompute ``n`` random samples and compare them with the cache within its dtype's tolerance.

    Returns:
        ``{"samples", "max_abs", "max_excess"}`` (``max_excess`` ≤ 1 passes).

    Raises:
        CacheCorruptError: a vector differs beyond tolerance (how many, which keys).
    """
    keys = store.sample_keys(n, seed)
    table = load_frames(Path(dataset)).select([Col.KEY, Col.SPLIT])
    split_of = dict(zip(table.column(Col.KEY).to_pylist(), table.column(Col.SPLIT).to_pylist()))
    groups: dict[str, list[str]] = {}
    for k in keys:
        groups.setdefault(split_of[k], []).append(k)
    max_abs, max_excess, done = 0.0, 0.0, 0
    for split, ks in groups.items():
        with Loader(loader_config(net, str(dataset), split, batch_size, workers=0, keys=ks)) as loader:
            for batch in loader:
                recomputed = embed_batch(net, batch, device)
                for f, v in recomputed.items():
                    cmp = check_vectors(store.get(batch[KEY], f), v.float().cpu().numpy(), store.manifest["dtype"],
                                        batch[KEY], f"{store.cache_dir}: {f}")
                    max_abs, max_excess = max(max_abs, cmp.max_abs), max(max_excess, cmp.max_excess)
                done += len(batch[KEY])
    return {"samples": done, "max_abs": max_abs, "max_excess": round(max_excess, 4)}


# ---- the stage --------------------------------------------------------------------------------------

@dataclass
class CacheSummary:
    """What a caching run did; ``line()`` is the command's last line."""

    model: str
    cache_dir: str
    key: str
    plan: str                          # "3 of 12 shards to compute (9 reused)", before this run
    shards: int                        # shards of the dataset
    computed: int                      # shards computed by this run (all processes)
    samples: int                       # samples computed by this run
    seconds: float
    samples_per_s: float
    manifest: bool                     # manifest.json written (or already current)
    pending: list[str] = field(default_factory=list)    # shards still to compute (--split left them out)
    verified: dict[str, Any] | None = None
    bytes_per_sample: dict[str, float] = field(default_factory=dict)   # field → bytes; "keys" → keys sidecar
    processes: int = 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def line(self) -> str:
        done = (f"manifest {'up to date' if self.computed == 0 else 'written'}, key {self.key[:16]}…"
                if self.manifest else
                f"manifest.json not written: {len(self.pending)} shard(s) not computed yet "
                f"({', '.join(Path(p).stem for p in self.pending[:3])}{' …' if len(self.pending) > 3 else ''}); "
                f"rerun without --split to finish")
        check = ""
        if self.verified:
            check = (f"; verified {self.verified['samples']} samples (max |Δ| {self.verified['max_abs']:.2g}, "
                     f"within tolerance)")
        work = (f"computed {self.computed} shard(s), {self.samples:,} samples in {self.seconds:,.1f} s, "
                f"{self.samples_per_s:,.1f} samples/s" if self.samples else f"nothing computed in {self.seconds:.1f} s")
        return f"cache-embeddings {self.model}: {self.plan}; {work}{check}; {done} → {self.cache_dir}"


def _dataset_index(dataset: Path) -> dict[str, Any]:
    if not (dataset / INDEX_FILE).is_file():
        raise InputNotFoundError(f"{dataset}: no {INDEX_FILE} — not a processed dataset (make one with "
                                 f"`datakit ingest RAW --out DATASET`)")
    return load_index(dataset)


def _threads(cfg: CacheConfig) -> int:
    return cfg.threads or (0 if cfg.workers == 1 else 1)


class _Caching:
    """One caching run on this process (one rank under torchrun): :meth:`setup` reads the index, loads the
    frozen network on the device and plans which shards still need vectors; the rest computes this process's
    shards and (rank 0) writes the manifest.

    Attributes set by :meth:`setup` (declared here): ``index`` (the dataset's index.json), ``split_of`` (shard
    path → split), ``device``, ``net`` (the frozen network with its preprocessing), ``components`` (the cache
    key's parts), ``writer`` (the cache directory's writer) and ``plan`` (what is still to compute).
    """

    def __init__(self, cfg: CacheConfig, ctx: DistContext, progress: Progress | None, lock: ExitStack) -> None:
        self.cfg, self.ctx, self.progress, self.lock = cfg, ctx, progress, lock
        self.dataset = Path(cfg.dataset)
        self._samples = 0                          # computed here so far (the progress bar's rate)
        # set by setup()
        self.index: dict[str, Any]
        self.split_of: dict[str, str]
        self.device: torch.device
        self.net: FrozenNetwork
        self.components: dict[str, Any]
        self.writer: VectorWriter
        self.plan: Any

    def setup(self) -> None:
        cfg = self.cfg
        self.index = _dataset_index(self.dataset)
        splits = self.index.get("splits", {})
        unknown = [s for s in cfg.splits if s not in splits]
        if unknown:
            raise ConfigError(f"--split: {', '.join(unknown)} not in {self.dataset} (splits: {', '.join(splits)})")
        self.split_of = {s["path"]: s["split"] for s in self.index["shards"]}
        self.device = resolve_device(cfg.device, self.ctx.local_rank)
        self.net = load_frozen(cfg.model, cfg.checkpoint, cfg.which)
        self.net.module.to(self.device)
        self.components = expected_components(self.net, self.net.preprocess, cfg.dtype, self.index)
        if cfg.out:                                 # the default lies in DATASET/cache/, by design
            check_apart(Path(cfg.out), {"--checkpoint RUN": Path(cfg.checkpoint)}, option="--out")
        holder: dict[str, VectorWriter] = {}
        # rank 0 creates the directory and its marker first, and holds its output lock until the run ends (a
        # second caching run of the same cache is refused); the others then find it (no race on creation)
        def create() -> None:
            holder["w"] = self._writer()
            self.lock.enter_context(output_lock(holder["w"].cache_dir, "cache-embeddings"))

        run_on_main(create)
        barrier()
        self.writer = holder.get("w") or self._writer()
        self.plan = self.writer.plan()
        barrier()                                   # every process planned before any of them writes

    def _writer(self) -> VectorWriter:
        cfg = self.cfg
        return VectorWriter(self.dataset, self.components, self.net.fields, name=cfg.model,
                            cache_dir=Path(cfg.out) if cfg.out else None, info=cache_info(self.net), fsync=cfg.fsync)

    def todo(self) -> list[str]:
        wanted = set(self.cfg.splits) or set(self.split_of.values())
        return [s for s in self.plan.compute if self.split_of[s] in wanted]

    def claims(self, todo: list[str]) -> Claims:
        """Where this rank gets its next shard: the group's counter under torchrun, its own otherwise."""
        return group_claims(todo) if self.ctx.distributed else local_claims(todo)

    def compute(self, todo: list[str]) -> int:
        """This machine's shards of ``todo``, each claimed when the last one is done (one process, or
        ``--workers`` spawned ones asking this one); samples computed."""
        cfg = self.cfg
        claims = self.claims(todo)
        done = [0]

        def on_shard(_: str, n: int) -> None:
            done[0] += 1
            self.report(done[0], len(todo), n)

        self.report(0, len(todo), 0)
        if not todo:
            return 0
        if cfg.workers == 1:
            samples = 0
            while (shard := claims.next()) is not None:
                samples += compute_shards(self.net, self.writer, [shard], self.split_of, cfg.batch_size,
                                          cfg.loader_workers, self.device, on_shard)
            return samples
        return self._spawn(claims, on_shard)

    def report(self, done: int, total: int, n: int) -> None:
        """Count ``n`` more samples and show ``done`` of ``total`` shards (on rank 0)."""
        self._samples += n
        if self.progress is not None and self.ctx.main:
            self.progress(done=done, total=total, samples=self._samples)

    def _spawn(self, claims: Claims, on_shard: Callable[[str, int], None]) -> int:
        cfg = self.cfg
        context = mp.get_context("spawn")          # fresh interpreters: no OpenMP state forked mid-use
        messages = context.Queue()
        inboxes = [context.Queue() for _ in range(cfg.workers)]
        procs = []
        for w in range(cfg.workers):
            p = context.Process(target=_worker_main, args=(cfg.to_dict(), self.components["weights"],
                                                             str(self.writer.cache_dir), w, messages, inboxes[w]))
            p.start()
            procs.append(p)
        samples, finished, failure = 0, 0, None
        try:
            while finished < len(procs) and failure is None:
                try:
                    msg = messages.get(timeout=0.2)
                except queue_mod.Empty:
                    dead = [(i, p.exitcode) for i, p in enumerate(procs) if p.exitcode not in (None, 0)]
                    if dead:
                        failure = WorkerCrashError(f"caching worker {dead[0][0]} died (exit code {dead[0][1]}); "
                                                   f"rerun to continue: finished shards are kept")
                    continue
                if msg[0] == "claim":                # a worker is free: its next shard (None: no more)
                    inboxes[msg[1]].put(claims.next())
                elif msg[0] == "shard":
                    on_shard(msg[1], msg[2])
                elif msg[0] == "done":
                    samples += msg[1]
                    finished += 1
                else:                               # ("error", type name, message)
                    cls = getattr(errors, msg[1], None)
                    failure = (cls if isinstance(cls, type) and issubclass(cls, DatakitError)
                               else errors.DatakitError)(msg[2])
        finally:
            for p in procs:
                if failure is not None and p.is_alive():
                    p.terminate()
                p.join()
        if failure is not None:
            raise failure
        return samples

    def finish(self, samples: int, seconds: float) -> CacheSummary:
        """Rank 0 writes the manifest once every shard is on disk (and verifies); every rank gets the summary."""
        return run_on_main(lambda: self._manifest(samples, seconds))

    def _manifest(self, samples: int, seconds: float) -> CacheSummary:
        cfg = self.cfg
        after = self.writer.plan()
        pending = list(after.compute)
        manifest = None
        if not pending:
            manifest = self.writer.write_manifest()
        computed = len(self.plan.compute) - len(pending)
        summary = CacheSummary(model=cfg.model, cache_dir=str(self.writer.cache_dir), key=self.writer.key,
                               plan=self.plan.summary(), shards=len(self.plan.shards), computed=computed,
                               samples=samples, seconds=round(seconds, 3),
                               samples_per_s=round(samples / max(seconds, 1e-9), 1), manifest=manifest is not None,
                               pending=pending, processes=self.ctx.world_size * cfg.workers)
        if manifest is not None:
            summary.bytes_per_sample = _bytes_per_sample(manifest)
            if cfg.verify:
                store = VectorStore(self.writer.cache_dir, self.components)
                summary.verified = verify_cache(self.net, store, self.dataset, cfg.verify, cfg.seed, cfg.batch_size,
                                                self.device)
        return summary


def _bytes_per_sample(manifest: Mapping[str, Any]) -> dict[str, float]:
    rows = max(int(manifest["rows"]), 1)
    out: dict[str, float] = {}
    for f in manifest["files"]:
        name = f["field"] or "keys"
        out[name] = out.get(name, 0.0) + f["bytes"]
    return {k: round(v / rows, 1) for k, v in out.items()}


def _worker_main(cfg_dict: dict[str, Any], weights: str, cache_dir: str, worker: int, messages: Any,
                 inbox: Any) -> None:
    """A spawned caching process: it claims shards from its parent one at a time, reporting each one on ``messages``."""
    try:
        cfg = CacheConfig.from_dict(cfg_dict)
        set_threads(_threads(cfg))
        net = load_frozen(cfg.model, cfg.checkpoint, cfg.which)
        if net.weights != weights:
            raise ConfigError(f"{cfg.checkpoint}: its weights changed while caching; rerun")
        dataset = Path(cfg.dataset)
        index = load_index(dataset)
        components = expected_components(net, net.preprocess, cfg.dtype, index)
        writer = VectorWriter(dataset, components, net.fields, name=cfg.model, cache_dir=Path(cache_dir),
                              info=cache_info(net), fsync=cfg.fsync)
        device = resolve_device(cfg.device)
        net.module.to(device)
        split_of = {s["path"]: s["split"] for s in index["shards"]}
        n = 0
        with _writing(writer):
            while True:
                messages.put(("claim", worker))
                shard = inbox.get()
                if shard is None:
                    break
                n += compute_shards(net, writer, [shard], split_of, cfg.batch_size, cfg.loader_workers, device,
                                    lambda shard, k: messages.put(("shard", shard, k)))
        messages.put(("done", n))
    except DatakitError as e:
        messages.put(("error", type(e).__name__, str(e)))
    except Exception as e:                      # a bug: still one line in the parent
        messages.put(("error", "DatakitError", f"caching worker {worker}: unexpected {type(e).__name__}: {e}"))


def caching_job(cfg: CacheConfig, ctx: DistContext, progress: Progress | None, lock: ExitStack) -> "_Caching":
    """A caching run set up (network loaded, cache folder locked by ``lock``, plan made): what another engine
    (``--engine ray``: :mod:`pipelines.cache.rayactors`) drives with :meth:`todo`, ``report`` and ``finish``."""
    job = _Caching(cfg, ctx, progress, lock)
    job.setup()
    return job


@logs_summary
def run(cfg: CacheConfig, progress: Progress | None = None) -> CacheSummary:
    """Cache ``cfg.model``'s vectors over ``cfg.dataset`` (every process of a torchrun group takes part).

    Args:
        cfg: the options.
        progress: called on rank 0 with ``done=, total=, samples=`` after each shard written here.

    Returns:
        The summary (every rank gets rank 0's).

    Raises:
        InputNotFoundError: no dataset or run there.
        CheckpointError: a run of another network, or a damaged checkpoint.
        OutputNotWritableError: the cache directory holds another cache or foreign files; writing failed
            (disk full: the message says what ingest says).
        RunLockedError: another process writes the same cache.
        ConfigError: ``--out`` is, holds or lies inside the checkpoint's run or the dataset.
        CacheCorruptError: ``--verify`` found vectors that differ from their recomputation.
    """
    if cfg.engine == "ray":
        return run_with_ray(cfg, progress)
    t0 = time.perf_counter()
    set_threads(_threads(cfg))
    ctx = init_distributed("cpu" if cfg.device == "cpu" else cfg.device)
    lock = ExitStack()
    try:
        job = _Caching(cfg, ctx, progress, lock)
        job.setup()
        samples, error = 0, None
        try:
            with _writing(job.writer):
                samples = job.compute(job.todo())
        except Exception as e:                      # reported to every rank, so none waits in a collective
            error = e
        mine = None if error is None else (type(error).__name__, str(error))
        statuses = all_gather_objects((samples, mine))      # also the barrier: every shard is on disk
        if error is not None:
            raise error
        failed = [(rank, s[1]) for rank, s in enumerate(statuses) if s[1] is not None]
        if failed:
            rank, (name, message) = failed[0]
            cls = getattr(errors, name, None)
            raise (cls if isinstance(cls, type) and issubclass(cls, DatakitError) else errors.DatakitError)(
                f"rank {rank}: {message}")
        with _writing(job.writer):
            return job.finish(sum(s[0] for s in statuses), time.perf_counter() - t0)
    finally:
        lock.close()
        shutdown(ctx)


def run_with_ray(cfg: CacheConfig, progress: Progress | None = None, options: Any = None) -> CacheSummary:
    """``--engine ray``: this process plans, a pool of Ray actors computes the shards
    (:mod:`pipelines.cache.rayactors`), this process writes the manifest and verifies; the files are a local run's.

    Args:
        options: a :class:`~pipelines.cache.rayactors.RayCacheOptions` (retries, fault injection).
    """
    from pipelines.cache.rayactors import RayCacheOptions, run_on_ray

    t0 = time.perf_counter()
    lock = ExitStack()
    try:
        job = caching_job(cfg, DistContext(), progress, lock)
        with _writing(job.writer):
            samples, actors = run_on_ray(job, cfg, compute_shards, cfg.actors, options or RayCacheOptions())
            summary = job.finish(samples, time.perf_counter() - t0)
        summary.processes = actors
        return summary
    finally:
        lock.close()


def _writing(writer: VectorWriter) -> Any:
    """What a full disk (or a quota, a read-only folder) says while the cache is written: what ingest says."""
    return write_failures(writer.cache_dir, "the cache", "rerun the same command: finished shards are kept")
