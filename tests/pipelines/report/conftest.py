"""A small study folder for the report tests: a real ingested dataset with one quarantined frame, and an
evaluation folder of hand-written route logs (baselines, one policy, a failure, hostile strings)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from datakit.ingest import IngestConfig, ingest
from datakit.synth import SynthConfig, synthesize
from tests.pipelines.scoring.logs import event, route, write_evaluation, write_route_dir

HOSTILE = '<script>alert("x")</script> see https://example.org/a?b=1&c=2'


def make_dataset(root: Path) -> Path:
    """Synthesise 3 episodes × 12 frames at 64 px, truncate one JPEG (one quarantined frame), ingest."""
    raw = root / "raw"
    synthesize(SynthConfig(out=raw, episodes=3, frames=12, size=64, seed=5, workers=1))
    victim = sorted(raw.glob("*/rgb_front/*.jpg"))[3]
    victim.write_bytes(victim.read_bytes()[:200])
    out = root / "study" / "dataset"
    ingest(IngestConfig(raw=raw, out=out, val_fraction=0.34, split_seed=0, fsync=False, shard_samples=10))
    return out


@pytest.fixture(scope="session")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``study/{dataset, eval}``: read-only for the tests (copy it to change it)."""
    base = tmp_path_factory.mktemp("report")
    make_dataset(base)
    root = base / "study"
    write_evaluation(root / "eval")
    write_route_dir(root / "eval" / "hostile", "r0_s0", route(policy=HOSTILE, end="agent_error", completed_m=0.0,
                                                              driven_m=0.0, duration_s=0.0, failure=HOSTILE),
                    [event(0.0, "collision", actor_id=3, actor_type="pedestrian", message=HOSTILE)])
    (root / "eval" / "runs" / "brn-conv").mkdir(parents=True, exist_ok=True)
    (root / "eval" / "runs" / "brn-conv" / "config.json").write_text('{"seed": 1337, "loader": {"split_seed": 0}}')
    return root


@pytest.fixture
def study_copy(study: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "study"
    shutil.copytree(study, dst)
    return dst
