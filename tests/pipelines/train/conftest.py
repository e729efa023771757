"""Small configs for the training tests: 32 px, batches of 8, a few steps; a dataset without segmentation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from datakit.ingest import IngestConfig, ingest
from pipelines.train.config import TrainConfig
from pipelines.train.dpn import TrainDPNConfig
from pipelines.train.mpn import TrainMPNConfig
from tests.datakit.factories import write_native_episode

SIZE = 32            # px the tests train at (the tiny dataset is 64 px, resized by the loader)


def train_options(dataset: Path, out: Path, **overrides: Any) -> TrainConfig:
    opts: dict[str, Any] = dict(dataset=str(dataset), out=str(out), size=SIZE, epochs=2, batch_size=8, workers=0,
                                threads=1, log_every=1, keep=2, schedule="constant")
    opts.update(overrides)
    return TrainConfig(**opts)


def mpn_config(dataset: Path, out: Path, history: int = 2, samples: int = 0, **overrides: Any) -> TrainMPNConfig:
    return TrainMPNConfig(train=train_options(dataset, out, **overrides), history=history, samples=samples)


def dpn_config(dataset: Path, out: Path, heads: tuple[str, ...] = ("seg", "lead", "light"), samples: int = 0,
               **overrides: Any) -> TrainDPNConfig:
    return TrainDPNConfig(train=train_options(dataset, out, **overrides), heads=heads, samples=samples)


@pytest.fixture(scope="session")
def no_seg_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset whose frames have no seg_front (like a TransFuser route folder without `seg`)."""
    root = tmp_path_factory.mktemp("noseg")
    for e in range(2):
        write_native_episode(root / "raw", f"noseg{e}", frames=6, size=SIZE, seed=e, seg=False,
                             cameras=("rgb_front",))
    out = root / "dataset"
    ingest(IngestConfig(raw=root / "raw", out=out, val_fraction=0.5, split_seed=0, fsync=False))
    return out
