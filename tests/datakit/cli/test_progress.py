"""The shared progress bar: counts, rate from this run only, hidden when the command fails."""

from __future__ import annotations

import pytest

from datakit.cli.progress import ProgressBar


def _task(bar: ProgressBar):
    return bar._progress.tasks[bar._task]


def test_counts_counters_and_rate_from_first_update(monkeypatch) -> None:
    clock = iter([10.0, 12.0])
    monkeypatch.setattr("datakit.cli.progress.time.perf_counter", lambda: next(clock))
    with ProgressBar("ingest", "episodes", rate_of="frames", enabled=False, frames=0) as bar:
        bar.update(3, 10, frames=300)     # what a resumed run restored: the baseline, not this run's work
        bar.update(5, 10, frames=700)
        task = _task(bar)
        assert (task.completed, task.total, task.fields["frames"]) == (5, 10, 700)
        assert task.fields["rate"] == pytest.approx((700 - 300) / 2.0)


def test_advance_adds_to_the_count() -> None:
    with ProgressBar("synth", "frames", enabled=False) as bar:
        bar.update(completed=0, total=4)
        for _ in range(3):
            bar.advance(1)
        assert _task(bar).completed == 3


def test_bar_is_hidden_when_the_command_fails() -> None:
    bar = ProgressBar("verify", "shards", enabled=False, samples=0)
    with pytest.raises(RuntimeError, match="boom"):
        with bar:
            bar.update(1, 2, samples=5)
            raise RuntimeError("boom")
    assert _task(bar).visible is False
