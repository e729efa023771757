"""DDP on the CPU with gloo, two processes: identical weights on both ranks after every step (bit for bit: the
same computation), and a 2 × B run matching a 1 × 2B run (batch norm over the global batch) within a tolerance
derived from how far training moved; resume needs the same world.

The two runs reduce the same sums in another order (two half-batches and an all-reduce against one batch), so
they agree only to float rounding, and which rounding depends on the CPU's kernels (AVX2 vs AVX-512, Intel vs
AMD). Nothing here compares them bit for bit: the first loss (same weights, same frames) to 1e-5 relative, and
every later quantity relative to how much training changed it."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from datakit.errors import ConfigError
from pipelines.common.checkpoint import load_network, tensor_digest
from pipelines.common.device import seed_everything
from pipelines.common.rundir import RunDir, read_metrics
from pipelines.train.loop import train
from pipelines.train.mpn import MPNStage, run as run_mpn
from tests.pipelines.train.conftest import mpn_config

WINDOWS = 66         # train windows of 3 frames in the tiny dataset: one batch per epoch per rank below
STEPS = 3
GAP = 2e-2           # how far apart the two runs may end, as a fraction of how far training moved them


def _cfg(dataset: Path, out: Path, batch: int, **kw):
    # SGD: its update is linear in the gradient, so float noise stays float noise (Adam's first steps
    # are ±lr for any gradient, and turn rounding in near-zero gradients into lr-sized differences).
    return mpn_config(dataset, out, batch_size=batch, epochs=STEPS, val_every=1000, optimizer="sgd", lr=0.05, **kw)


def _rank_main(rank: int, world: int, port: int, dataset: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    digests: list[str] = []
    train(MPNStage(_cfg(Path(dataset), Path(out), WINDOWS // world)),
          on_step=lambda step, net: digests.append(tensor_digest(net.state_dict())))
    Path(out, f"digests-rank{rank}.json.tmp").write_text(json.dumps(digests))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _losses(out: Path) -> list[float]:
    return [r["total"] for r in read_metrics(RunDir(out).metrics) if r["split"] == "train"]


def test_two_ranks_match_one_process_with_the_double_batch(tiny_dataset: Path, tmp_path: Path) -> None:
    two, one = tmp_path / "two", tmp_path / "one"
    mp.spawn(_rank_main, args=(2, _free_port(), str(tiny_dataset), str(two)), nprocs=2, join=True)
    ranks = [json.loads((two / f"digests-rank{r}.json.tmp").read_text()) for r in (0, 1)]
    assert len(ranks[0]) == STEPS and ranks[0] == ranks[1], "the ranks' weights differ after some step"
    doc = json.loads(RunDir(two).config.read_text())
    assert doc["world_size"] == 2

    run_mpn(_cfg(tiny_dataset, one, WINDOWS))
    two_losses, one_losses = _losses(two), _losses(one)
    assert len(two_losses) == len(one_losses) == STEPS
    assert two_losses[0] == pytest.approx(one_losses[0], rel=1e-5)     # same weights: forward rounding only
    for k in range(1, STEPS):
        # After an update, the runs' weights differ by up to GAP of how far they moved (the bound below), so
        # to first order their losses differ by up to GAP of how far the loss moved. (On an AMD EPYC the
        # third loss differed by 2.8e-5 relative, 3e-4 of the loss's change; on the Intel machine far less.)
        moved_loss = abs(one_losses[k] - one_losses[0])
        assert abs(two_losses[k] - one_losses[k]) <= GAP * moved_loss + 1e-5 * abs(one_losses[k]), (
            f"step {k}: loss {two_losses[k]} (2 ranks) vs {one_losses[k]} (1 process), the loss moved {moved_loss}")
    a, b = load_network(two, "latest")[1].state_dict(), load_network(one, "latest")[1].state_dict()
    seed_everything(1337)
    init = MPNStage(_cfg(tiny_dataset, one, WINDOWS)).build_model().state_dict()     # what training started from
    names = [k for k, w in b.items() if w.is_floating_point() and "running" not in k]
    apart = sum(float((a[k] - b[k]).square().sum()) for k in names) ** 0.5
    moved = sum(float((b[k] - init[k]).square().sum()) for k in names) ** 0.5
    # Measured 0.7 % after three steps. The gap is the 1-process run's rounding: on this data some batch-norm
    # channels have a tiny spread, and torch's fp32 CPU batch norm gives a step-1 gradient 1.3e-3 (relative)
    # away from a float64 computation, while the 2-process GlobalBatchNorm one is 4e-6 away. Per-rank batch
    # statistics (no synced batch norm) fail the loss check above and the identical-weights check.
    assert apart < GAP * moved, f"the runs differ by {apart / moved:.3%} of how far training moved the weights"

    with pytest.raises(ConfigError, match=r"trained with 2 process\(es\), this resume has 1"):
        run_mpn(_cfg(tiny_dataset, two, WINDOWS // 2, resume=True))
