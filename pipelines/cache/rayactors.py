"""``cache-embeddings --engine ray``: a pool of Ray actors, each holding the frozen network on its device.

The driver (:func:`pipelines.cache.run.run_with_ray`) plans (which shards lack files for the key), hands one
shard per task to whichever actor is free (the same claiming as torchrun ranks: :mod:`pipelines.cache.claims`),
and — once every shard is on disk — writes the manifest and verifies, exactly as a local run does (the files are
the same). Retries are finite (Ray Data's are infinite by default): a killed actor is restarted at most
``max_restarts`` times and its shard retried at most ``max_task_retries`` times, so it loses only that shard's
work; every finished shard is already on disk, written atomically by the actor that computed it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from datakit.errors import DatakitError, WorkerCrashError
from datakit.ingest.rayengine import ensure_ray
from pipelines.cache.claims import local_claims
from pipelines.cache.config import CacheConfig

__all__ = ["RayCacheOptions", "run_on_ray"]


@dataclass(frozen=True)
class RayCacheOptions:
    """How the actors run."""

    max_restarts: int = 2                # restarts of an actor that died
    max_task_retries: int = 2            # retries of the shard it held
    # fault injection for the tests and bench/scaleout.py: actor number → "crash" (it dies during its first
    # shard, once: marked in fault_dir) or "slow:S" (each of its shards takes S seconds more)
    faults: Mapping[int, str] = field(default_factory=dict)
    fault_dir: str = ""


class _Embedder:
    """One actor: the frozen network loaded once, then one shard per call."""

    def __init__(self, cfg: dict[str, Any], weights: str, cache_dir: str, number: int, fault: str,
                 fault_dir: str, compute_shards: Any) -> None:
        from datakit.errors import ConfigError
        from datakit.store.index import load_index
        from datakit.vectors.writer import VectorWriter
        from pipelines.cache.components import cache_info, expected_components, load_frozen
        from pipelines.common.device import resolve_device, set_threads

        self.cfg = CacheConfig.from_dict(cfg)
        set_threads(max(self.cfg.threads, 1))
        self.net = load_frozen(self.cfg.model, self.cfg.checkpoint, self.cfg.which)
        if self.net.weights != weights:
            raise ConfigError(f"{self.cfg.checkpoint}: its weights changed while caching; rerun")
        dataset = Path(self.cfg.dataset)
        index = load_index(dataset)
        components = expected_components(self.net, self.net.preprocess, self.cfg.dtype, index)
        self.writer = VectorWriter(dataset, components, self.net.fields, name=self.cfg.model,
                                   cache_dir=Path(cache_dir), info=cache_info(self.net), fsync=self.cfg.fsync)
        self.device = resolve_device(self.cfg.device)
        self.net.module.to(self.device)
        self.split_of = {s["path"]: s["split"] for s in index["shards"]}
        self.number, self.fault, self.fault_dir = number, fault, fault_dir
        self.compute_shards = compute_shards     # pipelines.cache.run.compute_shards, handed in by the run

    def compute(self, shard: str) -> int:
        if self.fault == "crash":
            marker = Path(self.fault_dir) / f"actor-{self.number}"
            try:
                os.close(os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
                os._exit(1)                      # dies holding its shard, once
            except FileExistsError:
                pass
        if self.fault.startswith("slow:"):
            time.sleep(float(self.fault.split(":", 1)[1]))
        return self.compute_shards(self.net, self.writer, [shard], self.split_of, self.cfg.batch_size,
                                   self.cfg.loader_workers, self.device)


def run_on_ray(job: Any, cfg: CacheConfig, compute_shards: Any, actors: int = 0,
               options: RayCacheOptions = RayCacheOptions()) -> tuple[int, int]:
    """Compute the shards ``job`` planned (a :func:`pipelines.cache.run.caching_job`) with ``actors`` Ray actors
    (0: one per CPU of the cluster); returns (samples computed, actors). The caller writes the manifest.

    Raises:
        DatakitError: an actor's datakit error (final).
        WorkerCrashError: an actor died more often than its retries allow.
    """
    ray = ensure_ray()
    from ray.exceptions import RayActorError, RayTaskError

    todo = job.todo()
    claims = local_claims(todo)
    n = actors or max(int(ray.cluster_resources().get("CPU", 1)), 1)
    remote = ray.remote(_Embedder).options(num_cpus=1, max_restarts=options.max_restarts,
                                           max_task_retries=options.max_task_retries)
    pool = [remote.remote(cfg.to_dict(), job.components["weights"], str(job.writer.cache_dir), i,
                          options.faults.get(i, ""), options.fault_dir, compute_shards)
            for i in range(min(n, len(todo)))]
    running: dict[Any, tuple[int, str]] = {}
    for i, actor in enumerate(pool):
        shard = claims.next()
        if shard is not None:
            running[actor.compute.remote(shard)] = (i, shard)
    samples, done = 0, 0
    job.report(0, len(todo), 0)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        i, shard = running.pop(ready[0])
        try:
            got = ray.get(ready[0])
        except RayTaskError as e:
            cause = getattr(e, "cause", None)
            if isinstance(cause, DatakitError):
                raise cause from e             # the worker's own error, not Ray's wrapper of it
            raise
        except RayActorError as e:
            raise WorkerCrashError(f"caching actor {i} died more than {options.max_restarts} times (at shard "
                                   f"{shard}); rerun to continue: finished shards are kept") from e
        samples += got
        done += 1
        job.report(done, len(todo), got)
        nxt = claims.next()
        if nxt is not None:
            running[pool[i].compute.remote(nxt)] = (i, nxt)
    return samples, len(pool)
