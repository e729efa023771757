"""Tests for models/registry.py and the `datakit models summary` command."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

import models
from pipelines.cli import app
from models.registry import NETWORKS, build, config_class, summary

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


def test_summary_shapes(rows: list[dict]) -> None:
    by_name = {r["name"]: r for r in rows}
    assert [r["name"] for r in rows] == list(NETWORKS)
    assert by_name["encoder"]["inputs"] == {"image": ["B", 1, SIZE, SIZE]}
    assert by_name["encoder"]["outputs"] == {"latent": ["B", 128]}
    assert by_name["dpn"]["outputs"]["seg_logits"] == ["B", 23, SIZE, SIZE]
    assert by_name["apn"]["outputs"] == {"waypoints": ["B", 2, 2], "deltas": ["B", 2, 2]}
    assert by_name["ensemble"]["outputs"]["embeddings"] == ["B", 4, 128]
    assert by_name["pid"]["outputs"] == {"steer": [], "throttle": [], "brake": []}


def test_summary_parameter_counts_add_up(rows: list[dict]) -> None:
    by_name = {r["name"]: r for r in rows}
    parts = ("mpn", "dpn", "brn", "merge", "apn")
    assert by_name["ensemble"]["params"] == sum(by_name[p]["params"] for p in parts)
    assert by_name["ensemble"]["trainable"] == sum(by_name[p]["params"] for p in ("brn", "merge", "apn"))
    assert by_name["merge"]["params"] == 5  # the conv merge: one weight per embedding + a bias
    assert by_name["brn"]["params"] == sum(p.numel() for p in models.BRN(models.BRNConfig()).parameters())
    assert by_name["pid"]["params"] == 0


def test_cli_summary_json(rows: list[dict]) -> None:
    result = CliRunner().invoke(app, ["models", "summary", "--size", str(SIZE), "--json"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.stdout)
    assert printed == [{k: v for k, v in r.items() if k != "config"} for r in rows]


def test_cli_summary_table(rows: list[dict]) -> None:
    result = CliRunner().invoke(app, ["models", "summary", "--size", str(SIZE)])
    assert result.exit_code == 0, result.output
    assert f"networks at {SIZE}×{SIZE} px" in result.stdout
    for r in rows:
        assert r["name"] in result.stdout and f"{r['params']:,}" in result.stdout
    assert "image (B×1×64×64)" in result.stdout
    ens = next(r for r in rows if r["name"] == "ensemble")
    assert result.stdout.strip().endswith(
        f"9 networks; ensemble {ens['params']:,} parameters, {ens['trainable']:,} trainable (MPN and DPN frozen)")


def test_cli_summary_bad_size_is_one_line() -> None:
    result = CliRunner().invoke(app, ["models", "summary", "--size", "100"])
    assert result.exit_code == 1
    assert result.stderr.strip() == (
        "error: --size 100: EncoderConfig.image_size: height 100 and width 100 px must both be divisible by "
        "2**4 = 16 (4 halving stages); resize the images")
    assert "Traceback" not in result.output
    result = CliRunner().invoke(app, ["models", "summary", "--size", "0"])
    assert result.exit_code == 2 and "--size" in result.output
