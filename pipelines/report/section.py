"""The section interface: each section finds its inputs under DIR and renders one HTML fragment plus its data.

A section is a :class:`Section` value in its own module under ``pipelines/report/sections/``, listed once in
``sections.SECTIONS`` (``docs/report.md`` § Adding a section). ``detect(root)`` looks only at files (cheap,
no rendering) and returns the inputs, or ``None`` when DIR holds nothing for it; ``render(inputs, cfg)``
builds the fragment from :mod:`pipelines.report.html` and :mod:`pipelines.report.figures` helpers, escaping
every string taken from the inputs, and returns the data it shows (embedded in the page as JSON).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipelines.common.finddirs import find_dirs_with
from pipelines.report.config import ReportConfig

__all__ = ["Fragment", "Section", "find_dirs_with"]

_NAME = re.compile(r"[a-z][a-z0-9-]*")


@dataclass(frozen=True)
class Fragment:
    """What a section renders: trusted HTML (built with the html helpers) and JSON-able data."""

    html: str
    data: Any = None


@dataclass(frozen=True)
class Section:
    """One section of the report.

    Attributes:
        name: anchor and data id (``[a-z][a-z0-9-]*``), e.g. ``dataset``.
        title: heading.
        detect: ``root → inputs | None``; None when DIR holds nothing for this section.
        render: ``(inputs, cfg) → Fragment``.
        always: rendered whenever another section is (provenance); a report of only such sections is refused.
    """

    name: str
    title: str
    detect: Callable[[Path], Any]
    render: Callable[[Any, ReportConfig], Fragment]
    always: bool = False

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name):
            raise ValueError(f"section name {self.name!r} must match {_NAME.pattern}")


