"""``datakit evaluate RUN`` from images and from caches: the same metrics, and eval-<split>.json."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.common.rundir import RunDir
from pipelines.evaluate.openloop import EVAL_FORMAT, EvaluateConfig, evaluate


def test_evaluate_from_images_equals_from_caches_and_writes_eval_json(policy_sources, policy_run) -> None:
    from_images = evaluate(EvaluateConfig(run=str(policy_run), workers=0, write=False)).doc
    from_caches = evaluate(EvaluateConfig(run=str(policy_run), workers=0, inputs="caches", write=False)).doc
    assert from_images["window"] == {"history": 2, "frame_skip": 2, "pad_history": True}
    assert from_caches["caches"]["mpn"]["dir"] == str(policy_sources.mpn_cache)
    for group, values in from_images["metrics"].items():
        for k, v in values.items():
            assert from_caches["metrics"][group][k] == (v if v is None else pytest.approx(v, rel=1e-3, abs=1e-3))
    # the run's own validation at the best checkpoint is the same computation
    best = json.loads(RunDir(policy_run).best.read_text())["step"]
    val = next(r for r in map(json.loads, RunDir(policy_run).metrics.read_text().splitlines())
               if r["split"] == "val" and r["step"] == best)
    assert from_caches["metrics"]["all"]["w5_l1"] == pytest.approx(val["w5_l1"], rel=1e-6)

    result = CliRunner().invoke(app, ["evaluate", str(policy_run), "-j", "0"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert lines[0].endswith("split val, from images") and lines[-1].startswith("evaluate: 24 windows of val")
    written = json.loads((policy_run / "eval-val.json").read_text())
    assert written["format"] == EVAL_FORMAT and written["metrics"] == from_images["metrics"]
    assert RunDir(policy_run).foreign() == []                                    # the run's own file
    as_json = CliRunner().invoke(app, ["evaluate", str(policy_run), "-j", "0", "--json", "--inputs", "caches"])
    assert json.loads(as_json.stdout)["inputs"] == "caches"
    bad = CliRunner().invoke(app, ["evaluate", str(policy_sources.mpn)])
    assert bad.exit_code == 1
    assert "a train-mpn run holding a trained mpn, not a policy: give a train-apn run" in bad.output
