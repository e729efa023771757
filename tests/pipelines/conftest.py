"""A tiny real dataset for the pipeline tests: synthetic-town episodes plus one factory episode whose
frames lack the lead-vehicle and traffic-light fields (absent labels, −100 in batches)."""

from __future__ import annotations

from pathlib import Path

import pytest

from datakit.ingest import IngestConfig, ingest
from datakit.schema import F
from datakit.synth import SynthConfig, synthesize
from tests.datakit.factories import write_native_episode

SIZE = 64          # px, camera side of the tiny dataset (networks read it at 64 too)


def _drop_labels(frame: int, record: dict) -> None:
    if frame % 2:                                   # every other frame: no lead vehicle, no light known
        record.pop(F.LEAD_VEHICLE, None)
        record.pop(F.TRAFFIC_LIGHT, None)


def make_tiny_dataset(root: Path, episodes: int = 3, frames: int = 24) -> Path:
    """Synthesise ``episodes`` × ``frames`` at 64 px, add a factory episode with absent labels, ingest."""
    raw = root / "raw"
    synthesize(SynthConfig(out=raw, episodes=episodes, frames=frames, size=SIZE, seed=3, workers=1))
    write_native_episode(raw, "factory_nolabels", frames=frames, size=SIZE, seed=9, mutate=_drop_labels)
    out = root / "dataset"
    ingest(IngestConfig(raw=raw, out=out, val_fraction=0.25, split_seed=0, fsync=False, shard_samples=20))
    return out


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"))
