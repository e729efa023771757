"""Options of ``datakit cache-embeddings`` (:class:`CacheConfig`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from datakit.errors import ConfigError, refuse_unknown_options
from datakit.options import BATCH, PROCESSES, SEED, THREADS, WORKERS, Choice, Flag, Int, Names, check_options
from datakit.vectors.key import VECTOR_DTYPES
from pipelines.cache.components import MODELS
from pipelines.common.checkpoint import WHICH
from pipelines.common.device import DEVICES

__all__ = ["CacheConfig", "ENGINES"]

ENGINES: tuple[str, ...] = ("local", "ray")


@dataclass
class CacheConfig:
    """One caching run: which frozen network, over which dataset, into which directory, how."""

    dataset: str = ""                  # processed dataset directory (local)
    model: str = "mpn"                 # mpn | dpn | brn (MODELS)
    checkpoint: str = ""               # the network's run directory (train-mpn, train-dpn, train-apn --combo brn)
    which: str = "best"                # checkpoint pointer of that run: best | latest
    splits: tuple[str, ...] = ()       # splits computed by this run (() = every split); the manifest is
    #                                    written once every shard of the dataset is computed
    out: str = ""                      # cache directory ("" → DATASET/cache/<model>-<base key[:16]>)
    dtype: str = "fp16"                # storage dtype: fp16 | fp32
    batch_size: int = 64               # windows per forward pass
    workers: int = 1                   # caching processes on this machine, each on its own shards
    loader_workers: int = 1            # decoding processes per caching process (0: in process)
    threads: int = 0                   # torch threads per caching process (0: torch's default with one
    #                                    process, 1 per process with --workers > 1)
    device: str = "auto"               # auto | cpu | cuda (the vectors are fp32 computations either way)
    verify: int = 0                    # recompute this many random samples and compare with the cache
    seed: int = 0                      # seed of the samples --verify draws
    fsync: bool = True                 # fsync every file before its rename (crash safety)
    engine: str = "local"              # local (this machine's processes, torchrun ranks) | ray (a pool of actors)
    actors: int = 0                    # Ray actors with --engine ray (0: one per CPU of the cluster)

    def __post_init__(self) -> None:
        self.dataset, self.checkpoint, self.out = str(self.dataset), str(self.checkpoint), str(self.out or "")
        if not self.dataset:
            raise ConfigError("DATASET: give a processed dataset directory")
        if "://" in self.dataset:
            raise ConfigError(f"{self.dataset}: cache-embeddings writes beside the shards; give a local dataset "
                              f"directory")
        check_options(self, model=Choice(MODELS), which=Choice(WHICH), dtype=Choice(VECTOR_DTYPES),
                      batch_size=BATCH, workers=PROCESSES, loader_workers=WORKERS, threads=THREADS,
                      device=Choice(DEVICES), verify=Int(0, 1_000_000), seed=SEED, fsync=Flag(),
                      engine=Choice(ENGINES), actors=Int(0, 4096))
        if not self.checkpoint:
            raise ConfigError(f"--checkpoint: give the {self.model} run directory")
        self.splits = (self.splits,) if isinstance(self.splits, str) else tuple(self.splits)
        check_options(self, splits=Names(least=0, option="--split"))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["splits"] = list(self.splits)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CacheConfig":
        refuse_unknown_options(cls, d, "cache-embeddings")
        return cls(**dict(d))
