"""The resource limits every reader of untrusted input honours, defined once.

Raw logs are third-party data: a 2 MB ``.tar.gz`` may inflate to gigabytes, a 3 KB JPEG may declare
20000×20000 pixels, a JSON file may nest thousands of levels. Each reader checks what it is about to
read against :class:`Limits` *before* reading or decoding it, and what exceeds a limit becomes a
problem record (→ quarantine) whose message names the limit, e.g.
``ep/rgb_front/000003.png: declares 30000x30000 px (900,000,000 pixels), more than max_image_pixels
(67,108,864)``. ``IngestConfig.limits`` carries them (recorded in ``config.json``);
``docs/dataset-format.md`` § Limits lists the defaults.
"""

from __future__ import annotations

import errno
import math
import os
import stat
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from datakit.errors import ConfigError
from datakit.options import Int, check_options

__all__ = ["Limits", "LimitExceeded", "DEFAULT_LIMITS", "read_bytes_limited", "MAX_FRAME", "MAX_EPISODE_ID",
           "MAX_ABS_NUMBER", "format_bytes"]

# Largest frame index (and collector tick) a name or a record may carry: 8 digits, ~58 days at 20 Hz.
# Together with MAX_EPISODE_ID it keeps the longest tar member name
# ``{episode}_{frame}.seg_front.png`` inside ustar's 100-byte name field.
MAX_FRAME = 99_999_999
MAX_EPISODE_ID = 72               # characters of an episode id ([A-Za-z0-9_-]+)
# Largest magnitude of any number in a raw record: far beyond any physical value, yet small enough
# that sums of squares over billions of frames (stats.json, the EKF) stay finite in float64.
MAX_ABS_NUMBER = 1e20


class LimitExceeded(ValueError):
    """An input is larger than a limit; the message names the input and the limit (→ a problem record)."""


@dataclass(frozen=True)
class Limits:
    """Bounds on what one input may cost to read; exceeding one is a problem naming it."""

    max_member_bytes: int = 256 * 2**20    # bytes, one file or tar member read whole (an image, a JSON file)
    max_json_bytes: int = 32 * 2**20       # bytes, one JSON document, after gzip inflation
    max_json_depth: int = 64               # levels of nested arrays/objects in one JSON document
    max_image_pixels: int = 8192 * 8192    # px, width × height an image header may declare (checked before decoding)
    max_numeric_leaves: int = 512          # numeric leaves of one measurement that enter stats.json

    def __post_init__(self) -> None:
        check_options(self, **{f.name: Int(1, 1 << 40, option=f"limits.{f.name}") for f in fields(self)})

    def to_dict(self) -> dict[str, int]:
        """The limits as plain data (``config.json``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> "Limits":
        """Inverse of :meth:`to_dict`; unknown names are an error naming them."""
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"limits: unknown limit(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return cls(**d)


DEFAULT_LIMITS = Limits()


def format_bytes(n: float) -> str:
    """``268435456`` → ``"256 MiB"`` (binary units, for messages)."""
    if not math.isfinite(n):
        return str(n)
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:,.0f} {unit}" if unit == "bytes" or n == int(n) else f"{n:,.1f} {unit}"
        n /= 1024
    return f"{n} TiB"  # pragma: no cover


def read_bytes_limited(path: Path, max_bytes: int, source: str, limit_name: str = "max_member_bytes") -> bytes:
    """A file's bytes, refused (without reading them) when it is larger than ``max_bytes``.

    One ``open``, ``fstat`` and ``read`` of the size the file has (a buffered ``read(max_bytes + 1)``
    makes Python allocate ``max_bytes`` for every 10 KB image — 20 µs each).

    Raises:
        LimitExceeded: the file is larger than the limit (the message names ``source`` and ``limit_name``).
        OSError: the file cannot be read, or is not a regular file (``EINVAL``: a FIFO would block the reader).
    """
    # O_NONBLOCK: opening a FIFO planted at the name must not wait for a writer; it is refused below.
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file (a FIFO, device or folder); not read", str(path))
        size = st.st_size
        if size > max_bytes:
            raise LimitExceeded(f"{source}: {format_bytes(size)}, larger than {limit_name} "
                                f"({format_bytes(max_bytes)}); not read")
        data = os.read(fd, size + 1)           # one byte more: the file may have grown since fstat
        if len(data) != size:                  # it did, or shrank, or the read was short: read to the end
            chunks, total = [data], len(data)
            while total <= max_bytes:
                chunk = os.read(fd, min(max_bytes + 1 - total, 1 << 20))
                if not chunk:
                    break
                chunks.append(chunk)
                total += len(chunk)
            data = b"".join(chunks)
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise LimitExceeded(f"{source}: larger than {limit_name} ({format_bytes(max_bytes)}); not read")
    return data
