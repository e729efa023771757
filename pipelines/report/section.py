"""The section interface: each section finds its inputs under DIR and renders one HTML fragment plus its data.

A section is a :class:`Section` value in its own module under ``pipelines/report/sections/``, listed once in
``sections.SECTIONS`` (``docs/report.md`` § Adding a section). ``detect(root)`` looks only at files (cheap,
no rendering) and returns the inputs, or ``None`` when DIR holds nothing for it; ``render(inputs, cfg)``
builds the fragment from :mod:`pipelines.report.html` and :mod:`pipelines.report.figures` helpers, escaping
every string taken from the inputs, and returns the data it shows (embedded in the page as JSON).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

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


_SKIP_DIRS = {"shards", "checkpoints", "__pycache__", "node_modules"}


def find_dirs_with(root: Path, filename: str, max_depth: int = 6, below_match: bool = False) -> list[Path]:
    """Directories at or under ``root`` holding ``filename``, sorted (hidden folders, ``shards/``,
    ``checkpoints/`` not searched; a match's subfolders only when ``below_match``)."""
    root = Path(root)
    found = []
    for here, dirs, files in os.walk(root):
        depth = len(Path(here).relative_to(root).parts)
        if filename in files:
            found.append(Path(here))
            if not below_match:
                dirs[:] = []
                continue
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d not in _SKIP_DIRS and depth < max_depth)
    return sorted(found)
