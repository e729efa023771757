"""A tiny real dataset for the pipeline tests: synthetic-town episodes plus one factory episode whose
frames lack the lead-vehicle and traffic-light fields (absent labels, −100 in batches)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from datakit.ingest import IngestConfig, ingest
from datakit.schema import F
from datakit.synth import SynthConfig, synthesize
from tests.datakit.factories import write_native_episode

if TYPE_CHECKING:
    from models import APNConfig, BRNConfig
    from pipelines.train.config import TrainConfig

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


# ---- the policy's sources: tiny frozen networks, their caches, a BRN-only policy (train-apn tests) ------

APN_SIZE = 32      # px the policy tests train and cache at (the tiny dataset is 64 px, resized by the loader)


@dataclass(frozen=True)
class PolicySources:
    """A copy of the tiny dataset (caches are written into it) with the runs and caches a policy needs."""

    dataset: Path
    mpn: Path                      # train-mpn run: history 2, frame skip 2
    dpn: Path                      # train-dpn run
    mpn_cache: Path                # fp16 caches of both, under dataset/cache/
    dpn_cache: Path


def tiny_brn() -> "BRNConfig":
    from models import BRNConfig

    return BRNConfig(stem_channels=8, widths=(16, 32, 64, 128))


def tiny_apn() -> "APNConfig":
    from models import APNConfig

    return APNConfig(fc_sizes=(32,), speed_head=True)


def apn_options(dataset: Path, out: Path, **overrides: Any) -> "TrainConfig":
    from pipelines.train.config import TrainConfig

    opts: dict[str, Any] = dict(dataset=str(dataset), out=str(out), size=APN_SIZE, epochs=1, batch_size=8,
                                workers=0, threads=1, log_every=1, keep=2, schedule="constant", lr=1e-3)
    opts.update(overrides)
    return TrainConfig(**opts)


@pytest.fixture(scope="session")
def policy_sources(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> PolicySources:
    from pipelines.cache import CacheConfig, run as run_cache
    from pipelines.train.dpn import TrainDPNConfig, run as run_dpn
    from pipelines.train.mpn import TrainMPNConfig, run as run_mpn

    root = tmp_path_factory.mktemp("policy")
    dataset = root / "dataset"
    shutil.copytree(tiny_dataset, dataset)
    run_mpn(TrainMPNConfig(train=apn_options(dataset, root / "mpn", max_steps=2), history=2, frame_skip=2,
                           samples=0))
    run_dpn(TrainDPNConfig(train=apn_options(dataset, root / "dpn", max_steps=2), samples=0))
    caches = [run_cache(CacheConfig(dataset=str(dataset), model=m, checkpoint=str(root / m), fsync=False,
                                    loader_workers=0)) for m in ("mpn", "dpn")]
    return PolicySources(dataset, root / "mpn", root / "dpn", Path(caches[0].cache_dir), Path(caches[1].cache_dir))


@pytest.fixture(scope="session")
def policy_run(policy_sources: PolicySources, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A train-apn run of MPN+DPN+BRN (conv merge), the caches of ``policy_sources``: 2 epochs of 9 steps."""
    from pipelines.train.apn import TrainAPNConfig, run as run_apn

    out = tmp_path_factory.mktemp("policy-run") / "run"
    run_apn(TrainAPNConfig(train=apn_options(policy_sources.dataset, out, epochs=2), combo="mpn+dpn+brn",
                           merge="conv", mpn=str(policy_sources.mpn), brn=tiny_brn(), apn=tiny_apn()))
    return out


@pytest.fixture(scope="session")
def brn_run(policy_sources: PolicySources, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A BRN-only train-apn run (the warm start / frozen BRN of later runs) and its fp16 cache."""
    from pipelines.cache import CacheConfig, run as run_cache
    from pipelines.train.apn import TrainAPNConfig, run as run_apn

    out = tmp_path_factory.mktemp("brn-run") / "run"
    run_apn(TrainAPNConfig(train=apn_options(policy_sources.dataset, out, max_steps=4), combo="brn",
                           brn=tiny_brn(), apn=tiny_apn()))
    run_cache(CacheConfig(dataset=str(policy_sources.dataset), model="brn", checkpoint=str(out), fsync=False,
                          loader_workers=0))
    return out
