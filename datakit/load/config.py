"""Options of one loader (:class:`LoaderConfig`); ``fingerprint()`` hashes the preprocessing only."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping

from datakit.errors import ConfigError, refuse_unknown_options
from datakit.load.keys import TARGETS
from datakit.load.order import UNEVEN, OrderConfig
from datakit.load.preprocess import Preprocess
from datakit.options import BATCH, SEED, WORKERS, Choice, Flag, Int, Real, check_options
from datakit.schema import CAMERAS

__all__ = ["LoaderConfig"]

_MIN_CHUNKS_PER_BLOCK = 8      # fewer episode chunks per shuffle block leave batches correlated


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
    frame_skip: int = 1                             # logged frames from one window frame to the next
    #                                                 (1 = consecutive; the KARNet authors used 4)
    pad_history: bool = False                       # also windows whose history starts before the
    #                                                 episode (segment): those frames repeat its first
    #                                                 frame, so every frame is a current frame once
    shards: tuple[str, ...] = ()                    # only the windows whose current frame lies in these
    #                                                 shards (index.json paths or file names); their history
    #                                                 may come from other shards: a caching worker's share
    keys: tuple[str, ...] = ()                      # only the windows whose current frame is one of these
    #                                                 sample keys (with shards: either selects a window)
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
    remote_sha256: bool = False                     # check every shard fetched from a remote dataset by its
    #                                                 sha256 too (its size is always checked)
    rank: int | None = None                         # None → torch.distributed's rank (0 when not initialised)
    world_size: int | None = None                   # None → torch.distributed's world size (1 when not)
    pin_memory: bool = False                        # pin every batch tensor, images included (CUDA only;
    #                                                 a no-op without a CUDA device)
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
        for name in ("cameras", "measurements", "targets", "shards", "keys"):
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
        check_options(self, False, history=Int(1, 64), future=Int(0, 64), frame_skip=Int(1, 1000), batch_size=BATCH,
                      chunk_windows=Int(1, 1_000_000), shuffle_buffer=Int(1, 10_000_000), workers=WORKERS,
                      prefetch=Int(1, 64), epoch=Int(0, 10**9), seed=SEED, uneven=Choice(UNEVEN),
                      cache_mb=Real(0, 1 << 20), infinite=Flag(), skip_corrupt=Flag(), pin_memory=Flag(),
                      persistent_workers=Flag(), remote_sha256=Flag())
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
        refuse_unknown_options(cls, d, "loader")
        return cls(**dict(d))
