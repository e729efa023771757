"""docs/cli.md is true: its table lists exactly the app's commands, every option it names exists on that
command, every help page renders, and its command sequences run (at micro size) in order."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pipelines.cli import app

CLI_MD = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
_FLAG = re.compile(r"(?<![\w-])(--?[a-z][a-z0-9-]*)")


def _commands() -> dict[str, typer.core.click.Command]:
    """Every leaf command by its full name (``models summary``)."""
    root = typer.main.get_command(app)
    out = {}
    for name, cmd in root.commands.items():
        subs = getattr(cmd, "commands", None)
        if subs:
            out.update({f"{name} {sub}": c for sub, c in subs.items()})
        else:
            out[name] = cmd
    return out


def _section(title: str) -> str:
    text = CLI_MD.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else len(text)]


def _table() -> list[tuple[str, str]]:
    """(command name, the text of its row) of the 'Every command' table."""
    rows = []
    for line in _section("Every command").splitlines():
        m = re.match(r"\| `datakit ([a-z-]+(?: [a-z]+)?)", line)
        if m:
            name = m.group(1)
            if name not in _commands():                  # `datakit ingest RAW`: the second word is an argument
                name = name.split()[0]
            rows.append((name, line))
    return rows


def _flags(cmd: typer.core.click.Command) -> set[str]:
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts) if o.startswith("-")}


def test_the_table_lists_every_command_once() -> None:
    names = [n for n, _ in _table()]
    assert sorted(names) == sorted(_commands()), "docs/cli.md § Every command must list each command once"
    assert len(names) == len(set(names))


def test_every_option_the_table_names_exists() -> None:
    commands = _commands()
    for name, row in _table():
        cells = row.split(" | ")
        named = {f for cell in (cells[0], cells[-1]) for f in _FLAG.findall(cell.replace("\\|", "|"))}
        missing = named - _flags(commands[name])
        assert not missing, f"docs/cli.md names {sorted(missing)} for `datakit {name}`, which has no such option"


@pytest.mark.parametrize("name", sorted(_commands()))
def test_help_renders_plainly(name: str) -> None:
    result = CliRunner().invoke(app, [*name.split(), "-h"], terminal_width=200)
    assert result.exit_code == 0, result.output
    usage = next(line for line in result.output.splitlines() if "Usage:" in line)
    assert "<bool>" not in result.output and "{" not in usage and "[OPTIONS]" in usage, result.output
    assert "-h, --help" in result.output or ("--help" in result.output and "-h" in result.output)


# ---- the documented sequences, at micro size --------------------------------------------------------------

_MICRO_NET = ["--size", "32", "--max-steps", "2", "-b", "4", "-j", "0", "--threads", "1", "--no-progress"]
_MICRO = {          # appended to a documented line: the last value of an option wins (click)
    "synth": ["--episodes", "4", "--frames", "60", "--size", "32", "--vehicles", "2", "--pedestrians", "4",
              "-j", "1", "--no-progress"],
    "inspect": ["--no-progress"], "ingest": ["-j", "1", "--no-progress"], "verify": ["--no-progress"],
    "export-zarr": ["--no-progress"],
    "train-mpn": [*_MICRO_NET, "--history", "2"], "train-dpn": _MICRO_NET,
    "train-apn": [*_MICRO_NET, "--brn-stem", "8", "--brn-widths", "16,32,64,128"],
    "cache-embeddings": ["-b", "16", "--loader-workers", "0", "--no-progress"],
    "evaluate": ["-b", "16", "-j", "0", "--no-progress"], "ablate": ["-b", "16", "-j", "0", "--no-progress"],
    "drive": ["--routes", "1", "--max-frames", "15", "-j", "1", "--batch", "1", "--route-length", "100",
              "--vehicles", "1", "--pedestrians", "1", "--n-boot", "20", "--no-progress"],
    "report": ["--sample-frames", "1", "--n-boot", "20", "--no-progress"],
}
_GRID = ["--combo", "brn,mpn+dpn+brn", "--merge", "conv", "--seeds", "1337"]     # two runs of each documented grid


def _documented_lines(title: str) -> list[list[str]]:
    """The ``datakit …`` lines of a section's code blocks, continuation lines joined, comments dropped."""
    lines, current = [], ""
    for block in re.findall(r"```\n(.*?)```", _section(title), re.S):
        for raw in block.splitlines():
            text = raw.split("  #")[0].rstrip()
            current = f"{current} {text.strip()}" if current else text.strip()
            if current.endswith("\\"):
                current = current[:-1].rstrip()
                continue
            if current.startswith("datakit "):
                lines.append(shlex.split(current)[1:])
            current = ""
    return lines


def test_the_documented_sequences_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    sequence = [args for title in ("A session", "A policy, end to end", "Closed loop and the report")
                for args in _documented_lines(title)]
    assert len(sequence) >= 15, sequence
    for args in sequence:
        extra = _MICRO.get(args[0], []) + (_GRID if args[0] == "train-apn" and "--grid" in args else [])
        result = CliRunner().invoke(app, [*args, *extra])
        assert result.exit_code == 0, f"datakit {' '.join(args)}: exit {result.exit_code}\n{result.output}"
    assert (tmp_path / "closed-loop.html").is_file() and (tmp_path / "grid.html").is_file()
    assert (tmp_path / "runs" / "fast" / "grid.json").is_file()
