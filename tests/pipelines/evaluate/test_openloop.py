"""Open-loop metrics per command branch: the sums and means on known numbers, exact over split batches (as DDP
sums them), and ``datakit evaluate RUN`` from images and from caches."""

from __future__ import annotations

import json
import math

import pytest
import torch
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.common.rundir import RunDir
from pipelines.evaluate.openloop import (EVAL_FORMAT, EvaluateConfig, evaluate, flat_metrics, format_openloop,
                                         openloop_add, openloop_begin, openloop_end)

NAN = float("nan")


def _batch():
    pred = torch.tensor([[[5.0, 0.0], [10.0, 0.0]],      # follow: w5 exact, w10 off by (3, 4) → L1 7, EPE 5
                         [[4.0, 1.0], [9.0, 2.0]],       # left: w5 off by (1, -1), w10 invalid
                         [[5.0, 0.5], [10.0, 1.0]]])     # follow: w5 off by (0, 0.5), w10 off by (0, 1)
    target = torch.tensor([[[5.0, 0.0], [7.0, -4.0]],
                           [[5.0, 0.0], [NAN, NAN]],
                           [[5.0, 0.0], [10.0, 0.0]]])
    valid = torch.tensor([[True, True], [True, False], [True, True]])
    command = torch.tensor([0, 2, 0])
    speed, target_speed = torch.tensor([3.0, 1.0, 2.0]), torch.tensor([4.0, NAN, 2.5])
    return pred, target, valid, command, speed, target_speed


def test_the_metrics_of_known_errors() -> None:
    acc = openloop_begin()
    openloop_add(acc, *_batch())
    m = openloop_end(acc)
    assert m["follow"]["n"] == 2 and m["left"]["n"] == 1 and m["right"]["n"] == 0 and m["all"]["n"] == 3
    assert m["follow"]["w5_l1"] == pytest.approx(0.25) and m["follow"]["w5_epe"] == pytest.approx(0.25)
    assert m["follow"]["w10_l1"] == pytest.approx((7 + 1) / 2) and m["follow"]["w10_epe"] == pytest.approx(3.0)
    assert m["left"]["w5_l1"] == pytest.approx(2.0) and m["left"]["w5_epe"] == pytest.approx(math.sqrt(2))
    assert m["left"]["w10_n"] == 0 and math.isnan(m["left"]["w10_l1"])            # no valid target: NaN, never 0
    assert m["all"]["w5_l1"] == pytest.approx((0 + 2 + 0.5) / 3) and m["all"]["w10_n"] == 2
    assert m["all"]["speed_n"] == 2 and m["all"]["speed_mae"] == pytest.approx((1 + 0.5) / 2)
    assert math.isnan(m["right"]["speed_mae"]) and math.isnan(m["left"]["speed_mae"])
    flat = flat_metrics(m)
    assert flat["w10_l1"] == m["all"]["w10_l1"] and flat["left.w5_epe"] == m["left"]["w5_epe"]
    table = format_openloop(m).splitlines()
    assert table[0].split()[:3] == ["group", "windows", "w5"] and table[4].startswith("left ")
    assert "—" in table[5]                                                        # right: nothing to average


def test_sums_over_parts_equal_the_whole() -> None:
    whole, parts = openloop_begin(), [openloop_begin(), openloop_begin()]
    batch = _batch()
    openloop_add(whole, *batch)
    openloop_add(parts[0], *(t[:1] for t in batch))
    openloop_add(parts[1], *(t[1:] for t in batch))
    summed = {k: parts[0][k] + parts[1][k] for k in whole}                      # what the core's all_reduce does
    assert flat_metrics(openloop_end(summed)) == pytest.approx(flat_metrics(openloop_end(whole)), nan_ok=True)


def test_evaluate_from_images_equals_from_caches_and_writes_eval_json(policy_sources, policy_run) -> None:
    from_images = evaluate(EvaluateConfig(run=str(policy_run), workers=0, write=False))
    from_caches = evaluate(EvaluateConfig(run=str(policy_run), workers=0, inputs="caches", write=False))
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
    lines = result.output.strip().splitlines()
    assert lines[0].endswith("split val, from images") and lines[-1].startswith("evaluate: 24 windows of val")
    written = json.loads((policy_run / "eval-val.json").read_text())
    assert written["format"] == EVAL_FORMAT and written["metrics"] == from_images["metrics"]
    assert RunDir(policy_run).foreign() == []                                    # the run's own file
    as_json = CliRunner().invoke(app, ["evaluate", str(policy_run), "-j", "0", "--json", "--inputs", "caches"])
    assert json.loads(as_json.output)["inputs"] == "caches"
    bad = CliRunner().invoke(app, ["evaluate", str(policy_sources.mpn)])
    assert bad.exit_code == 1 and "holds a mpn network, not a policy; give a train-apn run" in bad.output
