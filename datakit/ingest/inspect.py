"""`datakit inspect RAW`: what a raw-log root holds, as datakit would read it, without writing anything.

Reports the detected format and why, the episodes and frames, the sensors present and missing, and
the first problems found: the reader's own (unparseable files, bad values) and, for the first few
episodes, the shared validator's (:func:`datakit.ingest.validation.validate_episode`), i.e. what
``datakit ingest`` would quarantine.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from datakit.errors import DatakitError
from datakit.formats.base import NOT_READ_KEYS
from datakit.formats.detect import AUTO, detect_format
from datakit.ingest.validation import validate_episode
from datakit.options import Int, check_options

__all__ = ["InspectConfig", "InspectReport", "inspect_raw"]


@dataclass
class InspectConfig:
    """Options of ``datakit inspect``."""

    format: str = AUTO               # "auto" or a format name (datakit.formats.READERS)
    validate: int = 3                # episodes run through the shared validator (0: reader problems only)
    max_problems: int = 10           # problems listed (all are counted)
    max_episodes: int | None = None  # read at most this many episodes (None: all); frame counts cover those

    def __post_init__(self) -> None:
        check_options(self, validate=Int(0, 1_000_000), max_problems=Int(0, 1_000_000),
                      max_episodes=Int(1, 10_000_000, none=True))


@dataclass
class InspectReport:
    """What :func:`inspect_raw` found."""

    root: str
    format: str
    reason: str                                              # why this format was chosen
    episodes: int                                            # episodes listed
    episodes_read: int                                       # episodes read (≤ episodes)
    frames: int                                              # frames in the episodes read
    sensors_present: dict[str, int] = field(default_factory=dict)   # member → episodes having it
    missing: dict[str, int] = field(default_factory=dict)            # sensor/field → episodes lacking it
    episodes_validated: int = 0
    frames_ok: int = 0                                       # valid frames among the validated episodes
    frames_validated: int = 0
    problems_total: int = 0
    problems: list[str] = field(default_factory=list)        # the first ``max_problems``
    boundaries: dict[str, int] = field(default_factory=dict)  # segmentation rule → episodes it started
    not_read: dict[str, list[str]] = field(default_factory=dict)  # unmapped_sensors/keys, ignored_files → names

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``datakit inspect --json``)."""
        return asdict(self)

    def to_text(self) -> str:
        """The human-readable report printed by ``datakit inspect``."""
        read = f" ({self.episodes_read:,} read)" if self.episodes_read < self.episodes else ""
        lines = [f"{self.root}: format {self.format}", f"  why: {self.reason}",
                 f"  episodes: {self.episodes:,}{read}", f"  frames: {self.frames:,}"]
        if self.boundaries:
            lines.append("  episode boundaries: " + ", ".join(f"{k} {v}" for k, v in sorted(self.boundaries.items())))
        present = ", ".join(f"{k} ({v} ep)" for k, v in self.sensors_present.items())
        lines.append("  sensors present: " + (present or "none"))
        for kind, names in self.not_read.items():
            shown = ", ".join(names[:5]) + (f", … ({len(names)} in all)" if len(names) > 5 else "")
            lines.append(f"  not read ({kind}): {shown}")
        lines.append("  missing: " + (", ".join(f"{k} ({v}/{self.episodes_read} ep)" for k, v in self.missing.items())
                                      or "nothing"))
        if self.episodes_validated:
            lines.append(f"  validated {self.episodes_validated} episode(s): "
                         f"{self.frames_ok:,}/{self.frames_validated:,} frames valid")
        more = " (first shown)" if self.problems_total > len(self.problems) else ""
        lines.append(f"  problems: {self.problems_total:,}{more}")
        lines += [f"    {p}" for p in self.problems]
        return "\n".join(lines)


def inspect_raw(root: Path, cfg: InspectConfig | None = None, configs: Mapping[str, Any] | None = None,
                progress: Callable[[int, int], None] | None = None) -> InspectReport:
    """Read a raw-log root the way ingest would and summarise it; writes nothing.

    Args:
        root: the raw-log folder.
        cfg: what to check and show.
        configs: reader configs by format name (as for :func:`datakit.formats.detect.detect_format`).
        progress: called as ``progress(episodes_done, episodes_total)`` after each episode read.

    Returns:
        The report.

    Raises:
        InputNotFoundError: ``root`` is not a folder.
        FormatDetectionError: no (or more than one) format matches.
    """
    cfg = cfg or InspectConfig()
    reader, detection = detect_format(Path(root), cfg.format, configs)
    episodes = reader.list_episodes(Path(root))
    report = InspectReport(str(root), detection.format, detection.reason, len(episodes), 0, 0)
    present: Counter[str] = Counter()
    missing: Counter[str] = Counter()
    rules: Counter[str] = Counter()
    problems: list[str] = []
    not_read: dict[str, set[str]] = {}
    todo = episodes[:cfg.max_episodes] if cfg.max_episodes else episodes
    for n, episode in enumerate(todo):
        if progress is not None:
            progress(n, len(todo))
        try:
            ep = reader.read_episode(Path(root), episode)
        except (DatakitError, OSError) as e:          # as ingest would: a problem of that episode, not the end
            problems.append(f"{episode}: cannot be read ({e})")
            continue
        except Exception as e:  # noqa: BLE001 - inspect reports what it cannot read and goes on
            problems.append(f"{episode}: cannot be read ({type(e).__name__}: {e}); "
                            "this is a datakit bug: please report it")
            continue
        report.episodes_read += 1
        report.frames += len(ep.frames)
        present.update({m for f in ep.frames for m in f.images})
        missing.update(ep.missing)
        for kind in NOT_READ_KEYS:
            not_read.setdefault(kind, set()).update(ep.meta.get(kind, ()) if isinstance(ep.meta, dict) else ())
        for b in ep.boundaries:
            rules.update(r["rule"] for r in b.get("found", []))
        if n < cfg.validate:
            v = validate_episode(ep)
            report.episodes_validated += 1
            report.frames_validated += v.frames_seen
            report.frames_ok += v.frames_ok
            problems += [f"{episode}: {p}" for p in v.problems]
            problems += [p for f in v.frames for p in f.problems]
        else:
            problems += [f"{episode}: {p}" for p in ep.problems]
            problems += [p for f in ep.frames for p in f.problems]
    if progress is not None:
        progress(len(todo), len(todo))
    report.sensors_present = dict(sorted(present.items()))
    report.missing = dict(missing)
    report.boundaries = dict(rules)
    report.not_read = {kind: sorted(names) for kind, names in not_read.items() if names}
    report.problems_total = len(problems)
    report.problems = problems[:cfg.max_problems]
    return report
