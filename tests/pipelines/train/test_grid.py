"""train-apn --grid: a grid of two combinations trains end to end; a killed grid resumes where it stopped."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datakit.errors import ConfigError
from pipelines.common.rundir import RunDir, read_metrics
from pipelines.train.apn import TrainAPNConfig
from pipelines.train.grid import GRID_FILE, GRID_TABLE, GridConfig, plan_runs, run as run_grid
from tests.pipelines.conftest import apn_options, tiny_apn, tiny_brn


class Killed(Exception):
    """Stands for a kill between two steps."""


def _grid(src, out: Path, **train) -> GridConfig:
    base = TrainAPNConfig(train=apn_options(src.dataset, out, checkpoint_every=2, **train), dpn=str(src.dpn),
                          brn=tiny_brn(), apn=tiny_apn())
    return GridConfig(base=base, combos=("brn", "dpn+brn"), merges=("conv", "attention"), seeds=(7,))


def test_plan_lists_the_brn_once_per_seed_and_every_other_cell() -> None:
    cfg = GridConfig(base=TrainAPNConfig(train=apn_options(Path("ds"), Path("grid"))), seeds=(1, 2))
    names = [p.name for p in plan_runs(cfg)]
    assert names[:2] == ["brn-s1", "brn-s2"] and len(names) == 2 + 3 * 4 * 2
    assert "mpn+dpn+brn-attention-s2" in names


def test_a_grid_trains_end_to_end_and_a_killed_one_resumes(policy_sources, tmp_path: Path) -> None:
    out = tmp_path / "grid"
    cfg = _grid(policy_sources, out)
    seen: list[int] = []

    def kill_in_the_second_run(step: int, _net) -> None:
        seen.append(step)
        if len(seen) == 9 + 3:                   # the first run has 9 steps; the second dies after its step 3
            raise Killed

    with pytest.raises(Killed):
        run_grid(cfg, on_step=kill_in_the_second_run)
    doc = json.loads((out / GRID_FILE).read_text())
    status = {r["name"]: r["status"] for r in doc["runs"]}
    assert status == {"brn-s7": "done", "dpn+brn-conv-s7": "running", "dpn+brn-attention-s7": "planned"}
    assert doc["caches"]["dpn"]["plan"] == "0 of 6 shards to compute (6 reused)"   # shared, computed once
    first = (out / "brn-s7" / "summary.json").stat().st_mtime_ns
    cfg = _grid(policy_sources, out, resume=True)
    summary = run_grid(cfg)
    assert summary.trained == 2 and summary.skipped == 1
    assert (out / "brn-s7" / "summary.json").stat().st_mtime_ns == first          # finished: not retrained
    doc = json.loads((out / GRID_FILE).read_text())
    assert [r["status"] for r in doc["runs"]] == ["done"] * 3
    resumed = RunDir(out / "dpn+brn-conv-s7")
    steps = [r["step"] for r in read_metrics(resumed.metrics) if r["split"] == "train"]
    assert steps == list(range(1, 10)) and len(json.loads(resumed.config.read_text())["resumed"]) == 1
    for r in doc["runs"]:
        assert r["steps"] == 9 and r["final"]["step"] == 9 and "w5_l1" in r["final"]["val"]
        assert r["best"]["val"]["total"] == r["best"]["val_loss"] and r["seed"] == 7
    assert [r["merge"] for r in doc["runs"]] == [None, "conv", "attention"]
    table = (out / GRID_TABLE).read_text().splitlines()
    assert len(table) == 2 + 3 and table[2].startswith("| brn-s7 | brn | — | 7 | done | 9 |")
    assert "cannot resume the grid with a changed config" in str(pytest.raises(
        ConfigError, run_grid, GridConfig(base=cfg.base, combos=("brn",), merges=("conv",), seeds=(7,))).value)


@pytest.mark.parametrize("mode", ["freeze", "init"])
def test_grid_brn_modes_take_each_seeds_brn_only_run(policy_sources, tmp_path: Path, mode: str) -> None:
    out = tmp_path / "grid"
    base = TrainAPNConfig(train=apn_options(policy_sources.dataset, out, max_steps=2), dpn=str(policy_sources.dpn),
                          brn=tiny_brn(), apn=tiny_apn())
    summary = run_grid(GridConfig(base=base, combos=("brn", "dpn+brn"), merges=("conv",), seeds=(3,), brn=mode))
    assert [r["status"] for r in summary.runs] == ["done", "done"]
    sources = json.loads((out / "dpn+brn-conv-s3" / "config.json").read_text())["config"]["sources"]
    assert sources["brn"]["mode"] == ("frozen" if mode == "freeze" else "init")
    assert Path(sources["brn"]["run"]).name == "brn-s3"
    doc = json.loads((out / GRID_FILE).read_text())
    assert ("brn" in doc["caches"]) == (mode == "freeze") and doc["config"]["brn"] == mode


def test_grid_brn_modes_need_the_brn_only_runs() -> None:
    from datakit.errors import ConfigError

    base = TrainAPNConfig(train=apn_options(Path("ds"), Path("grid")))
    with pytest.raises(ConfigError, match="--grid-brn freeze: takes each seed's BRN-only run of this grid"):
        GridConfig(base=base, combos=("dpn+brn",), brn="freeze")
    with pytest.raises(ConfigError, match="--grid-brn: expected one of train, init, freeze"):
        GridConfig(base=base, brn="warm")
