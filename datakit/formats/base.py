"""The normalised records every raw-log reader yields, whatever format it reads."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Protocol

from datakit.limits import LimitExceeded, format_bytes, read_bytes_limited

__all__ = ["NOT_READ_KEYS", "ImageRef", "RawFrame", "RawEpisode", "Detection", "Reader"]

# Keys of RawEpisode.meta listing source content that has no place in the dataset (docs/formats.md);
# ingest records them per episode in index.json ("not_read"), inspect prints them.
NOT_READ_KEYS: tuple[str, ...] = ("unmapped_sensors", "unmapped_keys", "ignored_files")


@dataclass(frozen=True)
class ImageRef:
    """One logged image: its encoded bytes as logged (or a path to them) and its extension.

    Exactly one of ``path`` and ``data`` is set. ``source`` names where it came from, for messages.
    """

    ext: str                      # "jpg" | "png" (no dot)
    path: Path | None = None      # file on disk, read lazily
    data: bytes | None = None     # bytes already in memory (tar members, re-encoded images)
    source: str = ""              # e.g. "ep0001/rgb_front/000012.jpg" or "Town01_..tar:sample000012.jpeg"

    def read(self, max_bytes: int | None = None) -> bytes:
        """Return the encoded bytes (reads the file when the ref is a path).

        Args:
            max_bytes: refuse a file larger than this without reading it (``Limits.max_member_bytes``).

        Raises:
            LimitExceeded: the file is larger than ``max_bytes``.
            OSError: the file cannot be read.
        """
        if self.data is not None:
            if max_bytes is not None and len(self.data) > max_bytes:
                raise LimitExceeded(f"{self.source}: {format_bytes(len(self.data))}, larger than max_member_bytes "
                                    f"({format_bytes(max_bytes)}); not read")
            return self.data
        assert self.path is not None
        if max_bytes is None:
            return self.path.read_bytes()
        return read_bytes_limited(self.path, max_bytes, self.source or str(self.path))


@dataclass
class RawFrame:
    """One logged frame as a reader found it, before validation.

    ``measurement`` follows ``schemas/measurement.schema.json`` (native field names, SI units);
    fields the source does not provide are absent, never fabricated. ``problems`` holds what the
    reader itself could not parse (e.g. invalid JSON); such frames are quarantined by ingest.
    """

    episode: str                               # episode id, no dots
    frame: int                                 # frame index within the episode
    source: str                                # measurement file / tar member, for messages
    measurement: dict[str, Any] | None         # None when it could not be read at all
    images: dict[str, ImageRef] = field(default_factory=dict)  # member name (CAMERAS, SEG_MEMBER) → ref
    problems: list[str] = field(default_factory=list)


@dataclass
class RawEpisode:
    """One rollout: metadata (``schemas/episode.schema.json``) and its frames in order."""

    episode: str                               # episode id, no dots
    meta: dict[str, Any]                       # town, weather, dt, cameras, collector, ...
    source: str                                # folder / shard series it came from
    frames: list[RawFrame] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)   # sensors/fields the source lacks, reported once
    problems: list[str] = field(default_factory=list)  # episode-level problems → whole-episode quarantine
    boundaries: list[dict[str, Any]] = field(default_factory=list)  # how segmentation found this episode


@dataclass(frozen=True)
class Detection:
    """A reader's verdict on a raw-log root: does it recognise it, and why."""

    format: str
    matched: bool
    reason: str                                # what was found (or looked for and not found)


class Reader(Protocol):
    """A raw-log format: detect a root, list its episodes, read one episode."""

    name: str

    def detect(self, root: Path) -> Detection: ...

    def list_episodes(self, root: Path) -> list[str]: ...

    def read_episode(self, root: Path, episode: str) -> RawEpisode: ...

    def iter_episodes(self, root: Path) -> Iterator[RawEpisode]: ...
