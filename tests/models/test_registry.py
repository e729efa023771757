"""Tests for models/registry.py (the `datakit models summary` command: tests/pipelines/cli/test_models.py)."""

from __future__ import annotations

import json

import pytest
import torch

import models
from models.ensemble import COMBOS
from models.merge import MERGE_KINDS
from models.registry import NETWORKS, SUMMARY_KEYS, SUMMARY_KINDS, build, config_class, summary

SIZE = 64

_EXPECTED_TYPES = {
    "encoder": models.Encoder, "decoder": models.Decoder, "mpn": models.MPN, "dpn": models.DPN, "brn": models.BRN,
    "merge": models.Merge, "apn": models.APN, "ensemble": models.Ensemble, "pid": models.PIDController,
}


def test_every_network_is_registered() -> None:
    assert set(NETWORKS) == set(_EXPECTED_TYPES)
    for name in models.__all__:
        assert hasattr(models, name)


@pytest.mark.parametrize("name", ["encoder", "decoder", "merge", "apn", "pid"])
def test_build_with_defaults(name: str) -> None:
    assert isinstance(build(name), _EXPECTED_TYPES[name])


def test_build_from_a_config_or_its_dict() -> None:
    cfg = models.EnsembleConfig(use_mpn=False, merge_kind="convex",
                                dpn=models.DPNConfig(encoder=models.EncoderConfig(image_size=SIZE)))
    ens = build("ensemble", cfg)
    assert ens.embedding_names == ("eta", "dpn_latent") and ens.mpn is None
    again = build("ensemble", json.loads(json.dumps(cfg.to_dict())))  # as read back from config.json
    assert again.cfg == cfg
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in ens.state_dict().items()}
    assert build("merge", {"kind": "stack", "num_embeddings": 2}).cfg.stack_widths() == (256, 213, 171, 128)


def test_build_errors_are_named() -> None:
    with pytest.raises(ValueError, match="unknown network 'gpt'; expected one of encoder, decoder, mpn"):
        build("gpt")
    with pytest.raises(ValueError, match=r"models.build\('apn'\): expected a APNConfig or a dict, got MergeConfig"):
        build("apn", models.MergeConfig())
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['widht'\]"):
        build("brn", {"widht": 3})
    assert config_class("pid") is models.PIDConfig


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    torch.manual_seed(0)
    return summary(SIZE)


def _params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_summary_rows_have_one_shape(rows: list[dict]) -> None:
    assert [r["name"] for r in rows] == [*NETWORKS, *(f"merge:{k}" for k in MERGE_KINDS),
                                         *(f"ensemble:{c}" for c in COMBOS)]
    assert [r["kind"] for r in rows] == ["network"] * 9 + ["merge"] * 4 + ["ensemble"] * 4
    assert SUMMARY_KINDS == ("network", "merge", "ensemble")
    for r in rows:
        assert tuple(r) == SUMMARY_KEYS
        assert r["params"] == r["trainable"] + r["frozen"] and min(r["trainable"], r["frozen"]) >= 0
    json.dumps(rows)  # plain data, printable as JSON


def test_summary_shapes(rows: list[dict]) -> None:
    by_name = {r["name"]: r for r in rows}
    assert by_name["encoder"]["inputs"] == {"image": ["B", 1, SIZE, SIZE]}
    assert by_name["encoder"]["outputs"] == {"latent": ["B", 128]}
    assert by_name["dpn"]["outputs"]["seg_logits"] == ["B", 23, SIZE, SIZE]
    assert by_name["apn"]["outputs"] == {"waypoints": ["B", 2, 2], "deltas": ["B", 2, 2],
                                         "branch_waypoints": ["B", 4, 2, 2]}
    assert by_name["ensemble"]["outputs"]["embeddings"] == ["B", 4, 128]
    assert by_name["pid"]["outputs"] == {"steer": [], "throttle": [], "brake": []}


def test_summary_parameter_counts_add_up(rows: list[dict]) -> None:
    by_name = {r["name"]: r for r in rows}
    parts = ("mpn", "dpn", "brn", "merge", "apn")
    assert by_name["ensemble"]["params"] == sum(by_name[p]["params"] for p in parts)
    assert by_name["ensemble"]["trainable"] == sum(by_name[p]["params"] for p in ("brn", "merge", "apn"))
    assert by_name["ensemble"]["frozen"] == by_name["mpn"]["params"] + by_name["dpn"]["params"]
    assert by_name["merge"]["params"] == 5  # the conv merge: one weight per embedding + a bias
    assert by_name["brn"]["params"] == _params(models.BRN(models.BRNConfig()))
    assert by_name["pid"]["params"] == 0
    assert all(by_name[n]["frozen"] == 0 for n in NETWORKS if n != "ensemble")


def test_summary_merge_rows(rows: list[dict]) -> None:
    by_name = {r["name"]: r for r in rows}
    d = 128
    expected = {
        "conv": 4 + 1,  # one weight per embedding + a bias
        "convex": 4,  # θ
        "stack": (4 * d * 384 + 384) + (384 * 256 + 256) + (256 * d + d),  # 512 → 384 → 256 → 128
        "attention": 3 * d * d,  # W_Q, W_K, W_V, no bias
    }
    for kind, count in expected.items():
        row = by_name[f"merge:{kind}"]
        assert (row["params"], row["trainable"], row["frozen"]) == (count, count, 0), kind
        assert row["inputs"] == {"embeddings": ["B", 4, d]} and row["outputs"] == {"alpha": ["B", d]}
        assert row["config"]["kind"] == kind and row["config"]["num_embeddings"] == 4
    assert by_name["merge:conv"]["params"] == by_name["merge"]["params"]


def test_summary_combination_rows(rows: list[dict]) -> None:
    by_name = {r["name"]: r for r in rows}
    mpn, dpn = by_name["mpn"]["params"], by_name["dpn"]["params"]
    trainable_base = by_name["brn"]["params"] + by_name["apn"]["params"]
    # combo → (frozen parameters, conv-merge parameters = P + 1, or 0 for the identity at P = 1, embeddings)
    expected = {"brn": (0, 0, 1), "mpn+brn": (mpn, 4, 3), "dpn+brn": (dpn, 3, 2), "mpn+dpn+brn": (mpn + dpn, 5, 4)}
    for combo, (frozen, merge, p) in expected.items():
        row = by_name[f"ensemble:{combo}"]
        assert (row["trainable"], row["frozen"]) == (trainable_base + merge, frozen), combo
        assert row["params"] == trainable_base + merge + frozen
        assert row["outputs"]["embeddings"] == ["B", p, 128]
        assert ("ego" in row["inputs"]) == ("mpn" in combo)  # only the MPN reads the ego state
        assert models.EnsembleConfig.from_dict(row["config"]).combo == combo
    full = by_name["ensemble:mpn+dpn+brn"]
    assert {k: v for k, v in full.items() if k not in ("name", "kind")} == {
        k: v for k, v in by_name["ensemble"].items() if k not in ("name", "kind")}
