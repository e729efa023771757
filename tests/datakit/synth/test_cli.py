"""`datakit synth` through typer's CliRunner: exit codes, summary line, one-line errors."""

from __future__ import annotations

from typer.testing import CliRunner

from pipelines.cli import app


def test_synth_writes_and_summarises(tmp_path) -> None:
    out = tmp_path / "raw"
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--episodes", "2", "--frames", "5",
                                      "--size", "32", "--seed", "1", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert f"synthesised 10 frames in 2 episodes to {out}" in result.output
    assert (out / "synth_s1_e0001" / "measurements" / "000004.json").exists()


def test_synth_user_errors_are_one_line(tmp_path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["synth", "--out", str(tmp_path), "--size", "8", "--no-progress"])
    assert result.exit_code == 1
    assert "error: --size: expected an integer in 16..2048, got 8" in result.output
    assert "Traceback" not in result.output
    file = tmp_path / "f"
    file.write_text("")
    result = runner.invoke(app, ["synth", "--out", str(file), "--frames", "1", "--size", "16", "--no-progress"])
    assert result.exit_code == 1 and "is a file" in result.output
