"""``ReportConfig``: what ``datakit report`` reads, where it writes and how (validated before any I/O)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from datakit.errors import ConfigError
from datakit.options import SEED, Int, check_options

__all__ = ["ReportConfig"]


@dataclass
class ReportConfig:
    """Options of the report stage.

    Attributes:
        root: DIR: a dataset, a run directory, an evaluation or a study folder.
        out: the HTML file to write (outside ``root``).
        sample_frames: frames per dataset rendered as ``datakit show`` does (0: none).
        n_boot: bootstrap resamples of the closed-loop intervals.
        seed: bootstrap seed.
        title: page title; default ``datakit report: <DIR name>``.
    """

    root: Path
    out: Path
    sample_frames: int = 4           # frames per dataset
    n_boot: int = 2000               # bootstrap resamples
    seed: int = 0                    # bootstrap seed
    title: str | None = None

    def __post_init__(self) -> None:
        self.root, self.out = Path(self.root), Path(self.out)
        if self.out.suffix.lower() not in (".html", ".htm"):
            raise ConfigError(f"--out {self.out}: the report is one HTML file; give a name ending in .html")
        check_options(self, sample_frames=Int(0, 64), n_boot=Int(1, 1_000_000), seed=SEED)

    def rel(self, path: Path | str) -> str:
        """``path`` relative to ``root`` in POSIX form (``.`` for root itself): what the page shows, so the
        report does not depend on where DIR lies."""
        p = Path(path)
        try:
            rel = p.resolve().relative_to(self.root.resolve())
        except ValueError:
            return p.name
        return rel.as_posix() if rel.parts else "."

    def scrub(self, text: str) -> str:
        """A message with DIR's own path written relative (``/data/study/ds/stats.json`` → ``ds/stats.json``), so
        error notes in the page do not depend on where DIR lies either."""
        prefix = str(self.root.resolve())      # sections read DIR through its resolved path (run.render_report)
        return text.replace(prefix + "/", "").replace(prefix, ".")

    def to_dict(self) -> dict[str, Any]:
        """The options shown in the report's provenance: DIR by its name, the output left out (where a page is
        written does not change it)."""
        d = asdict(self)
        del d["out"]
        return {**d, "root": self.root.resolve().name}
