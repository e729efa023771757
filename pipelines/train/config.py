"""The options every training stage shares (:class:`TrainConfig`), embedded as ``train`` in each stage's config.

Defaults follow the authors' public code where the paper is silent (docs/training.md): Adam,
lr 1e-3, batch 64, reduce-on-plateau with patience 5 and factor 0.95, 100 epochs, seed 1337.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from datakit.errors import ConfigError, refuse_unknown_options
from datakit.options import BATCH, PIXELS, SEED, THREADS, WORKERS, Choice, Flag, Int, Real, check_options
from pipelines.common.device import DEVICES

__all__ = ["TrainConfig", "OPTIMIZERS", "SCHEDULES", "MUTABLE"]

OPTIMIZERS: tuple[str, ...] = ("adam", "adamw", "sgd")
SCHEDULES: tuple[str, ...] = ("constant", "cosine", "plateau")

#: Options (flattened stage-config names) a ``--resume`` may change: when to stop, how often to log,
#: how many checkpoints to keep, and where/how fast it runs. Everything else must equal the saved run.
MUTABLE: tuple[str, ...] = ("train.epochs", "train.max_steps", "train.log_every", "train.keep", "train.workers",
                            "train.threads", "train.device", "train.resume", "train.overwrite", "train.dataset",
                            "train.out", "train.cache_dir", "train.tensorboard")


@dataclass
class TrainConfig:
    """Data, optimisation, schedule, validation, checkpoints and device of one training run."""

    dataset: str = ""                  # processed dataset directory (or fsspec URL)
    out: str = ""                      # run directory to write (config.json, metrics, checkpoints, …)
    size: int = 256                    # px, square side the front camera is resized to (paper: 256)
    epochs: int = 100                  # passes over the train split (authors: 100)
    max_steps: int = 0                 # stop after this many optimiser steps (0: epochs decide)
    batch_size: int = 64               # windows per step and per process (authors: 64)
    lr: float = 1e-3                   # peak learning rate (authors: 1e-3 for the perception networks)
    optimizer: str = "adam"            # adam | adamw | sgd (momentum 0.9)
    weight_decay: float = 0.0          # L2 (adam) or decoupled (adamw) weight decay
    schedule: str = "plateau"          # constant | cosine (per step, to 0 at the last step) | plateau
    plateau_patience: int = 5          # validations without improvement before the lr is cut (authors: 5)
    plateau_factor: float = 0.95       # lr multiplier on a plateau (authors: 0.95)
    grad_clip: float = 0.0             # max global gradient L2 norm (0: no clipping)
    seed: int = 1337                   # seeds the weights, the data order and every generator (authors: 1337)
    workers: int = 2                   # loader worker processes per training process (0: in process)
    device: str = "auto"               # auto | cpu | cuda (bf16 autocast on CUDA, fp32 on the CPU)
    threads: int = 0                   # torch intra-op threads (0: torch's default)
    val_every: int = 0                 # validate every N steps (0: at the end of every epoch)
    val_split: str = "val"             # split validated on
    log_every: int = 10                # steps per metrics.jsonl train line (mean of the terms since the last)
    checkpoint_every: int = 0          # steps between checkpoints (0: at every validation); one at the end
    keep: int = 3                      # newest checkpoints kept (the best is kept as well)
    early_stop: int = 0                # stop after N validations without improvement (0: never)
    min_delta: float = 0.0             # improvement of the validation loss that counts (early stop, best)
    cache_dir: str = ""                # local mirror of a remote dataset ("" → ~/.cache/datakit)
    resume: bool = False               # continue the run in `out` from its latest checkpoint
    overwrite: bool = False            # replace a previous datakit run in `out`
    tensorboard: bool = False          # also write TensorBoard event files beside metrics.jsonl (the extra)

    def __post_init__(self) -> None:
        self.dataset, self.out = str(self.dataset), str(self.out)
        if not self.dataset:
            raise ConfigError("dataset: give a processed dataset directory")
        if not self.out:
            raise ConfigError("--out: give a run directory to write")
        if self.tensorboard:
            from pipelines.common.tensorboard import require_tensorboard

            require_tensorboard()
        check_options(self, size=PIXELS, epochs=Int(1, 1_000_000), max_steps=Int(0, 10**9), batch_size=BATCH,
                      lr=Real(0, 10, low_open=True), optimizer=Choice(OPTIMIZERS), weight_decay=Real(0, 10),
                      schedule=Choice(SCHEDULES), plateau_patience=Int(0, 1_000_000),
                      plateau_factor=Real(0, 1, low_open=True, high_open=True), grad_clip=Real(0, 1e6), seed=SEED,
                      workers=WORKERS, device=Choice(DEVICES), threads=THREADS, val_every=Int(0, 10**9),
                      log_every=Int(1, 10**9), checkpoint_every=Int(0, 10**9), keep=Int(1, 10_000),
                      early_stop=Int(0, 1_000_000), min_delta=Real(0, 1e6), resume=Flag(), overwrite=Flag())
        if not isinstance(self.val_split, str) or not self.val_split:
            raise ConfigError(f"--val-split: expected a split name, got {self.val_split!r}")
        if self.resume and self.overwrite:
            raise ConfigError("--resume/--overwrite: give one (continue the run, or replace it)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        refuse_unknown_options(cls, d, "train")
        return cls(**dict(d))
