"""Open-loop metrics per command branch: the sums and means on known numbers, exact over split batches (as DDP
sums them)."""

from __future__ import annotations

import math

import pytest
import torch

from pipelines.common.waypoint_metrics import flat_metrics, format_openloop, openloop_add, openloop_begin, openloop_end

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
