"""The conventions every command follows: exit codes 0/1/2/70, -h and --version, one spelling and default per
shared option, bad option values refused before anything is written, --config with a run's own config.json."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.common.rundir import RunDir


def _invoke(*args: object):
    return CliRunner().invoke(app, [str(a) for a in args])


def _leaves() -> dict[str, typer.core.click.Command]:
    root = typer.main.get_command(app)
    out = {}
    for name, cmd in root.commands.items():
        out.update({f"{name} {s}": c for s, c in cmd.commands.items()} if hasattr(cmd, "commands") else {name: cmd})
    return out


def test_exit_codes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    version = _invoke("--version")
    assert version.exit_code == 0 and version.stdout.startswith("datakit ")
    assert _invoke("-h").exit_code == 0 and _invoke("stats", "-h").exit_code == 0
    assert _invoke("stats", tmp_path, "--no-such-option").exit_code == 2                      # usage
    assert _invoke("train-mpn", tmp_path, "--out", tmp_path / "r", "--device", "tpu").exit_code == 2
    missing = _invoke("stats", tmp_path / "nowhere")                                           # bad input
    assert missing.exit_code == 1 and missing.stderr.startswith(f"error: {tmp_path / 'nowhere'}: does not exist")
    assert _invoke("report", tmp_path / "nowhere").exit_code == 1

    def broken(*_: object, **__: object) -> None:
        raise RuntimeError("an internal invariant failed")

    import datakit.store.stats

    monkeypatch.setattr(datakit.store.stats, "dataset_stats", broken)
    bug = _invoke("stats", tmp_path)
    assert bug.exit_code == 70
    assert bug.stderr.strip() == ("error: unexpected RuntimeError: an internal invariant failed — this is a datakit "
                                  "bug; please report it with the output of the same command run with `datakit -v`")


def test_shared_options_are_spelled_one_way() -> None:
    for name, cmd in _leaves().items():
        params = {p.name: p for p in cmd.params}
        if "device" in params:
            assert params["device"].default == "auto" or getattr(params["device"].default, "value", "") == "auto", name
        if "workers" in params:
            assert params["workers"].opts == ["--workers", "-j"], name
        if "out" in params:
            assert params["out"].opts == ["--out", "-o"], name
        if "which" in params:
            assert params["which"].opts == ["--which"], name
        if "progress" in params:
            assert params["progress"].secondary_opts == ["--no-progress"], name
    for name in ("train-mpn", "train-dpn", "train-apn", "cache-embeddings", "evaluate", "ablate", "drive", "study"):
        assert "config" in {p.name for p in _leaves()[name].params}, f"{name} takes no --config"


@pytest.mark.parametrize("args, message", [
    (["-b", "1000000000"], "error: --batch-size: expected an integer in 1..65536, got 1000000000"),
    (["--lr", "1e300"], "error: --lr: expected a number in (0, 10], got 1e+300"),
    (["--seed", str(2**70)], f"error: --seed: expected an integer in 0..4294967295, got {2**70}"),
    (["--workers", "100000"], "100000 is not in the range 0<=x<=256"),
])
def test_bad_values_are_refused_before_anything_is_written(tiny_dataset: Path, tmp_path: Path, args: list[str],
                                                           message: str) -> None:
    result = _invoke("train-mpn", tiny_dataset, "--out", tmp_path / "run", *args)
    assert result.exit_code in (1, 2) and message in result.stderr, result.output
    assert not (tmp_path / "run").exists()


def test_a_runs_config_json_is_a_config(policy_sources, policy_run, tmp_path: Path) -> None:
    again = tmp_path / "again"
    result = _invoke("train-mpn", "--config", RunDir(policy_sources.mpn).config, "--out", again, "--no-progress")
    assert result.exit_code == 0, result.output
    first = json.loads(RunDir(policy_sources.mpn).config.read_text())["config"]
    second = json.loads(RunDir(again).config.read_text())["config"]
    assert {**second, "train": {**second["train"], "out": ""}} == {**first, "train": {**first["train"], "out": ""}}
    assert "train-mpn: 2 steps" in result.stdout

    wrong = _invoke("train-dpn", "--config", RunDir(policy_sources.mpn).config, "--out", tmp_path / "x")
    assert wrong.exit_code == 1 and "the config of a train-mpn run; give it to datakit train-mpn" in wrong.stderr
    # the policy's APN is narrower than any flag makes it: said, not dropped
    apn = _invoke("train-apn", "--config", RunDir(policy_run).config, "--out", tmp_path / "p")
    assert apn.exit_code == 1 and "no option sets apn.fc_sizes [32] (the options give [256, 128])" in apn.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "p").exists()
