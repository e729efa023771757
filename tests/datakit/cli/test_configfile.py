"""``--config FILE`` through click's default_map: precedence defaults < file < flags, unknown keys named, the
keys no flag sets held against the built config, hostile files refused in one line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import pytest
import typer
from typer.testing import CliRunner

from datakit.cli.common import run_command
from datakit.cli.configfile import MAX_CONFIG_BYTES, build_config, config_option


@dataclasses.dataclass
class _Train:
    lr: float = 0.1
    batch_size: int = 8
    fixed: int = 3                      # a field no flag sets


@dataclasses.dataclass
class _Stage:
    dataset: str = ""
    train: _Train = dataclasses.field(default_factory=_Train)
    splits: tuple[str, ...] = ()
    model: dict[str, Any] | None = None  # resolved by the stage while it runs

    def to_dict(self) -> dict[str, Any]:
        return {"dataset": self.dataset, "train": dataclasses.asdict(self.train), "splits": list(self.splits),
                "model": self.model}


app = typer.Typer()
ConfigFile = config_option(lift=("train",), aliases={"splits": "split"})


@app.command()
def stage(ctx: typer.Context, dataset: Annotated[str, typer.Argument()],
          lr: Annotated[float, typer.Option("--lr")] = 0.1, batch_size: Annotated[int, typer.Option("-b")] = 8,
          split: Annotated[str, typer.Option("--split")] = "", config: ConfigFile = None) -> None:
    cfg = run_command(build_config, ctx, lambda: _Stage(dataset=dataset, train=_Train(lr=lr, batch_size=batch_size),
                                                       splits=tuple(s for s in split.split(",") if s)))
    typer.echo(json.dumps(cfg.to_dict()))


@app.command()
def other() -> None:
    """(a second command, so `stage` is a sub-command as in datakit)"""


def _run(*args: Any) -> tuple[int, str, str]:
    r = CliRunner().invoke(app, ["stage", *map(str, args)])
    return r.exit_code, r.stdout, r.stderr


def test_precedence_defaults_file_flags(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("batch-size: 32\ntrain:\n  lr: 0.5\nsplits: [train, val]\n")
    code, out, err = _run("ds", "--config", f)
    assert code == 0, err
    assert json.loads(out) == {"dataset": "ds", "train": {"lr": 0.5, "batch_size": 32, "fixed": 3},
                               "splits": ["train", "val"], "model": None}
    code, out, _ = _run("ds", "--config", f, "--lr", "0.25")            # a flag wins over the file
    assert json.loads(out)["train"] == {"lr": 0.25, "batch_size": 32, "fixed": 3}
    code, out, _ = _run("ds")                                            # no file: the defaults
    assert json.loads(out)["train"] == {"lr": 0.1, "batch_size": 8, "fixed": 3}


def test_a_written_config_is_a_valid_config(tmp_path: Path) -> None:
    _, out, _ = _run("ds", "--lr", "0.3", "--split", "val")
    f = tmp_path / "config.json"                                         # as a run writes it: a datakit record
    f.write_text(json.dumps({"format": "datakit-run", "stage": "stage", "config": {**json.loads(out),
                                                                                   "model": {"a": 1}}}))
    code, again, err = _run("--config", f)                               # the argument comes from the file too
    assert code == 0, err
    assert json.loads(again) == json.loads(out)                          # model: a record, not read back


@pytest.mark.parametrize("text, message", [
    ("bogus: 1\nbatch_size: 4\nalso: 2\n", "unknown option(s) also, bogus; see `datakit stage --help`"),
    ("train: {fixed: 4}\n", "no option sets train.fixed 4 (the options give 3)"),
    ("- 1\n- 2\n", "expected a mapping of option names to values, got list"),
    ("a: &x [1]\nb: *x\n", "YAML aliases (*name) are not read"),
    ("a: [\n", "not valid YAML"),
    ("".join("  " * i + "a:\n" for i in range(20)) + "  " * 20 + "b: 1\n", "nested deeper than 16 levels"),
])
def test_bad_files_are_one_line_exit_1(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(text)
    code, out, err = _run("ds", "--config", f)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith(f"error: --config {f}") and message in lines[0], err


def test_deep_large_missing_and_mistyped(tmp_path: Path) -> None:
    deep = tmp_path / "deep.json"
    deep.write_text('{"a":' * 20 + "1" + "}" * 20)
    code, _, err = _run("ds", "--config", deep)
    assert code == 1 and "nested deeper than 16 levels" in err
    big = tmp_path / "big.json"
    big.write_text('{"lr": 0.1, "pad": "' + "x" * MAX_CONFIG_BYTES + '"}')
    code, _, err = _run("ds", "--config", big)
    assert code == 1 and "a config file holds at most" in err
    code, _, err = _run("ds", "--config", tmp_path / "none.yaml")
    assert code == 1 and "no such file" in err
    typed = tmp_path / "typed.yaml"
    typed.write_text("batch_size: many\n")
    code, _, err = _run("ds", "--config", typed)                         # typed like the flag: a usage error
    assert code == 2 and "'many' is not a valid integer" in err
