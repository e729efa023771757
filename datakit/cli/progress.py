"""The one progress bar every long-running command shows: counts, extra counters and a rate, on stderr."""

from __future__ import annotations

import time
from types import TracebackType
from typing import Any, Mapping

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

__all__ = ["ProgressBar"]


class ProgressBar:
    """A rich bar ``label ━━━ done/total unit  counters…  N <rate_unit>/s  elapsed``.

    The rate counts only what this run did: the first update (e.g. what a resumed run restored)
    sets the baseline.

    Args:
        label: what is running, e.g. ``"ingest"``.
        unit: what ``completed``/``total`` count, e.g. ``"episodes"``.
        rate_of: counter the rate is computed from (``None``: ``completed`` itself).
        rate_unit: how the rate is labelled (default: ``rate_of`` or ``unit``).
        enabled: ``False`` draws nothing (``--no-progress``).
        formats: format spec of a counter (default ``","``: integers), e.g. ``{"loss": ".4f"}``.
        hidden: counters that feed the rate without being shown.
        eta: also show the estimated time remaining (needs a total).
        rate: show the rate (off for counts too slow for a per-second figure, e.g. a study's stages).
        **counters: extra counters shown after the count, with their initial values.
    """

    def __init__(self, label: str, unit: str, *, rate_of: str | None = None, rate_unit: str | None = None,
                 enabled: bool = True, formats: Mapping[str, str] | None = None, hidden: tuple[str, ...] = (),
                 eta: bool = False, rate: bool = True, **counters: float) -> None:
        self._rate_of = rate_of
        self._base: tuple[float, float] | None = None
        formats = dict(formats or {})
        columns: list[Any] = [TextColumn(label), BarColumn(), MofNCompleteColumn(), TextColumn(unit)]
        columns += [TextColumn(f"{name} {{task.fields[{name}]:{formats[name]}}}" if name in formats
                               else f"{{task.fields[{name}]:,}} {name}") for name in counters if name not in hidden]
        if rate:
            columns.append(TextColumn(f"{{task.fields[rate]:,.0f}} {rate_unit or rate_of or unit}/s"))
        columns.append(TimeElapsedColumn())
        if eta:
            columns += [TextColumn("ETA"), TimeRemainingColumn()]
        self._progress = Progress(*columns, console=Console(stderr=True), disable=not enabled)
        self._task = self._progress.add_task(label, total=None, rate=0.0, **counters)

    def __enter__(self) -> ProgressBar:
        self._progress.__enter__()
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None) -> None:
        if kind is not None:  # a failed command ends on its one-line error, not on a half-drawn bar
            self._progress.update(self._task, visible=False)
        self._progress.__exit__(kind, err, tb)

    def update(self, completed: int | None = None, total: int | None = None, **counters: float) -> None:
        """Set the count (and total, and counters) and refresh the rate."""
        fields: dict[str, Any] = dict(counters)
        if completed is not None:
            fields["completed"] = completed
        if total is not None:
            fields["total"] = total
        self._progress.update(self._task, **fields)
        task = self._progress.tasks[self._task]
        value = float(task.fields[self._rate_of] if self._rate_of else task.completed)
        now = time.perf_counter()
        if self._base is None:
            self._base = (now, value)
        self._progress.update(self._task, rate=(value - self._base[1]) / max(now - self._base[0], 1e-9))

    def advance(self, n: int) -> None:
        """Add ``n`` to the count."""
        if self._base is None:
            self.update(completed=0)
        self.update(completed=int(self._progress.tasks[self._task].completed) + n)
