"""The report stage: find what DIR holds, render every section that has inputs, write one self-contained page.

``run(cfg)`` reads as its steps: check the paths → detect the sections' inputs → render them → assemble the
page → check it references nothing outside itself → write it atomically. Same inputs, same bytes: nothing
depends on the clock, the path of DIR or directory listing order.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from datakit.errors import ConfigError, InputNotFoundError, OutputNotWritableError
from datakit.logs import logs_summary
from datakit.outputs import is_link, refuse_foreign, write_atomic
from pipelines.report.config import ReportConfig
from pipelines.report.html import GENERATOR, external_references, json_script, page
from pipelines.report.section import Fragment, Section
from pipelines.report.sections import SECTIONS

__all__ = ["ReportSummary", "detect_sections", "render_report", "run"]


@dataclass(frozen=True)
class ReportSummary:
    """What was written."""

    out: Path
    sections: tuple[str, ...]       # names of the sections rendered, in page order
    bytes: int

    def line(self) -> str:
        """The command's last line: ``wrote report.html (1.2 MB): dataset, closed-loop, provenance``."""
        size = f"{self.bytes / 1e6:.1f} MB" if self.bytes >= 1e5 else f"{self.bytes / 1e3:.1f} kB"
        return f"wrote {self.out} ({size}): {', '.join(self.sections)}"


def detect_sections(root: Path, sections: Sequence[Section] = SECTIONS) -> list[tuple[Section, Any]]:
    """``(section, inputs)`` of every section with inputs under ``root``, in registry order.

    Raises:
        InputNotFoundError: only ``always`` sections would render: DIR holds nothing to report.
    """
    found = [(s, s.detect(root)) for s in sections]
    found = [(s, inputs) for s, inputs in found if inputs is not None]
    if not any(not s.always for s, _ in found):
        looked = ", ".join(s.name for s in sections if not s.always)
        raise InputNotFoundError(f"{root}: nothing to report: no section found its inputs ({looked}); give a dataset "
                                 f"(index.json), a run or evaluation folder (route.json), or a study folder")
    return found


def render_report(cfg: ReportConfig, sections: Sequence[Section] = SECTIONS,
                  progress: Callable[[int, int], None] | None = None) -> tuple[str, tuple[str, ...]]:
    """The page's HTML and the names of the sections in it (nothing written); ``progress(done, total)`` after
    each section rendered."""
    found = detect_sections(cfg.root.resolve(), sections)
    rendered: list[tuple[Section, Fragment]] = []
    for s, inputs in found:
        rendered.append((s, s.render(inputs, cfg)))
        if progress is not None:
            progress(len(rendered), len(found))
    title = cfg.title or f"datakit report: {cfg.root.resolve().name}"
    text = page(title, [(s.name, s.title, f.html) for s, f in rendered],
                [json_script(f"data-{s.name}", f.data) for s, f in rendered if f.data is not None])
    refs = external_references(text)
    if refs:  # every builder escapes and inlines; a reference here is a datakit bug, never written
        raise RuntimeError(f"the report would reference {refs[0]!r} outside itself")
    return text, tuple(s.name for s, _ in rendered)


def _check_output(cfg: ReportConfig) -> None:
    # The page may be written inside DIR (a study writes STUDY/report.html): no section reads an .html file,
    # and an existing file is replaced only when it is a datakit report (never a link, a FIFO or a folder);
    # DIR itself is never the output.
    if cfg.out.resolve() == cfg.root.resolve():
        raise ConfigError(f"--out {cfg.out} is DIR itself; give the report's file name, e.g. report.html")
    if cfg.out.is_dir() and not is_link(cfg.out):
        raise OutputNotWritableError(f"--out {cfg.out} is a folder; give the report's file name, e.g. report.html")
    if is_link(cfg.out) or cfg.out.exists():
        if is_link(cfg.out) or f'<meta name="generator" content="{GENERATOR}">'.encode() not in _head(cfg.out):
            refuse_foreign(cfg.out.parent, [cfg.out], f"replace {cfg.out.name} with the report")


def _head(path: Path, size: int = 4096) -> bytes:
    """The first bytes of a regular file (empty for anything else: a FIFO is not waited on)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return b""
    try:
        return os.read(fd, size) if stat.S_ISREG(os.fstat(fd).st_mode) else b""
    finally:
        os.close(fd)


@logs_summary
def run(cfg: ReportConfig, progress: Callable[[int, int], None] | None = None) -> ReportSummary:
    """Write the report of ``cfg.root`` to ``cfg.out``.

    Args:
        cfg: the report options.
        progress: called as ``progress(sections_done, sections_total)`` while the sections render.

    Returns:
        What was written.

    Raises:
        InputNotFoundError: DIR is missing or holds nothing any section reads.
        ConfigError: the output lies inside DIR (or is DIR).
        OutputNotWritableError: the output exists and is not a datakit report (a link is not), or cannot be written.
        RouteLogError: a route log is malformed (no run is skipped).
        RunFileError: a run file a section reads is damaged (one line naming the file and the field).
    """
    if not cfg.root.is_dir():
        raise InputNotFoundError(f"{cfg.root}: not a folder; give a dataset, run, evaluation or study folder")
    _check_output(cfg)
    text, names = render_report(cfg, progress=progress)
    data = text.encode("utf-8")
    try:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(cfg.out, data)              # replaces the name: never written through a link
    except OutputNotWritableError:
        raise
    except OSError as e:
        raise OutputNotWritableError(f"{cfg.out}: writing the report failed ({e.strerror or e}); free space or fix "
                                     f"the output, then run again") from e
    return ReportSummary(out=cfg.out, sections=names, bytes=len(data))
