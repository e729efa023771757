"""Feature ablation over the merge inputs (Table V): golden values on a linear decision, and a real ensemble."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import models
from pipelines.evaluate.ablation import ablate_embeddings, along_path, plot_along_path, summarise
from pipelines.scoring.reference import PATH_TYPES


def _linear_decide(weights: torch.Tensor):
    """waypoints[b, k, j] = Σ_p Σ_d weights[p, k, j] · e[b, p, d]: each embedding's effect is known exactly."""
    def decide(e: torch.Tensor, command: torch.Tensor) -> dict[str, torch.Tensor]:
        s = e.sum(dim=2)                                                    # (B, P)
        return {"waypoints": torch.einsum("bp,pkj->bkj", s, weights) + command.float()[:, None, None]}
    return decide


def test_zeroing_one_embedding_gives_the_hand_computed_change() -> None:
    e = torch.tensor([[[1.0, 2.0], [0.5, 0.5], [-1.0, 0.0]],
                      [[0.0, 1.0], [2.0, 0.0], [3.0, 1.0]]])                # (B=2, P=3, D=2)
    w = torch.tensor([[[1.0, -2.0], [0.0, 0.5]],                            # (P=3, K=2, 2)
                      [[0.1, 0.1], [1.0, 1.0]],
                      [[0.0, 0.0], [0.0, 3.0]]])
    out = ablate_embeddings(_linear_decide(w), e, torch.tensor([0, 2]))
    sums = e.sum(dim=2).numpy()                                             # (B, P)
    expected = np.abs(sums[:, :, None, None] * w.numpy()[None]).sum(axis=3)  # |Δx| + |Δy|: (B, P, K)
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert out[0, 0, 0] == pytest.approx(3.0 * 1 + 3.0 * 2)               # embedding 0 of sample 0, w_near


def test_summary_averages_each_path_type_and_ranks() -> None:
    values = np.zeros((6, 2, 2))
    values[:, 0, :] = [[1, 1], [3, 3], [0, 0], [0, 0], [2, 2], [2, 2]]      # embedding "eta"
    values[:, 1, :] = 0.5
    branches = np.array([2, 2, 3, 1, 0, 0])
    table = summarise(values, branches, ("eta", "dpn_latent"))
    assert table.values["left"]["short"]["eta"] == 2.0 and table.counts["left"] == 2
    assert table.values["right"]["long"]["dpn_latent"] == 0.5 and table.ranking["right"] == ["dpn_latent", "eta"]
    assert table.ranking["left"] == ["eta", "dpn_latent"]
    assert set(table.values) == set(PATH_TYPES) and "ranking left: η_t > δ_t" in table.to_text()
    empty = summarise(values[:0], branches[:0], ("eta", "dpn_latent"))
    assert empty.counts["left"] == 0 and np.isnan(empty.values["left"]["short"]["eta"])


def test_along_path_picks_the_longest_turn_with_context() -> None:
    branches = np.array([0, 0, 2, 2, 0, 0, 2, 2, 2, 0, 0, 0])
    frames = np.arange(12)
    rows, b = along_path(np.zeros((12, 1, 2)), branches, frames, np.zeros(12, int), turn=2, context=1)
    assert rows.tolist() == [5, 6, 7, 8, 9] and b.tolist() == [0, 2, 2, 2, 0]
    assert along_path(np.zeros((12, 1, 2)), branches, frames, np.zeros(12, int), turn=3) is None
    png = plot_along_path([("left turn", frames[rows], np.ones((5, 1, 2)), b)], ("eta",))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_real_ensemble_ranks_its_embeddings() -> None:
    torch.manual_seed(0)
    enc = models.EncoderConfig(image_size=32)
    cfg = models.EnsembleConfig(mpn=models.MPNConfig(encoder=enc), dpn=models.DPNConfig(encoder=enc))
    net = models.Ensemble(cfg).eval()
    e = torch.randn(5, len(net.embedding_names), cfg.apn.in_dim)
    out = ablate_embeddings(net.decide, e, torch.tensor([0, 1, 2, 3, 0]))
    assert out.shape == (5, 4, 2) and np.isfinite(out).all() and (out >= 0).all() and out.sum() > 0
    again = ablate_embeddings(net.decide, e, torch.tensor([0, 1, 2, 3, 0]))
    np.testing.assert_array_equal(out, again)


def test_ablate_command_on_a_trained_policy(policy_run, brn_run) -> None:
    import json

    from typer.testing import CliRunner

    from pipelines.cli import app

    result = CliRunner().invoke(app, ["ablate", str(policy_run), "--max-windows", "40", "--batch-size", "16"])
    assert result.exit_code == 0, result.output
    doc = json.loads((policy_run / "ablation-val.json").read_text())
    assert doc["format"] == "datakit-ablation" and doc["windows"] == 24       # the whole val split (24 frames)
    assert set(doc["embeddings"]) == {"latent_t", "latent_next", "eta", "dpn_latent"}
    assert sum(doc["counts"].values()) == doc["windows"]
    seen = [p for p, n in doc["counts"].items() if n]
    assert seen and all(doc["values"][p]["long"]["eta"] >= 0 for p in seen)
    assert "ranking" in (policy_run / "ablation-val.txt").read_text() and result.stdout.startswith("path")
    assert "ablate: " in result.stdout.splitlines()[-1]
    again = CliRunner().invoke(app, ["ablate", str(policy_run), "--max-windows", "40", "--batch-size", "16",
                                     "--inputs", "caches"])
    assert again.exit_code == 0, again.output
    cached = json.loads((policy_run / "ablation-val.json").read_text())
    for p in seen:                      # the caches hold the same vectors (fp16): the same table, nearly
        assert cached["values"][p]["long"]["eta"] == pytest.approx(doc["values"][p]["long"]["eta"], rel=0.05, abs=1e-3)
    capped = CliRunner().invoke(app, ["ablate", str(policy_run), "--max-windows", "10", "--batch-size", "16"])
    assert capped.exit_code == 0, capped.output                 # exactly 10 windows, not the first batch's 16
    doc = json.loads((policy_run / "ablation-val.json").read_text())
    assert doc["windows"] == 10 and sum(doc["counts"].values()) == 10
    assert capped.stdout.splitlines()[-1].startswith("ablate: 10 windows of val")
    one = CliRunner().invoke(app, ["ablate", str(brn_run)])
    assert one.exit_code == 1 and "merges one embedding; ablation needs two or more" in one.stderr
