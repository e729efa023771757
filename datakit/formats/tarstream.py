"""Streaming the samples of a collector shard — a plain or gzip tar — in bounded memory.

A shard is read as a stream (``tarfile`` mode ``r|``), sample by sample: members sharing a key
form a sample; a member larger than ``Limits.max_member_bytes`` is skipped by the stream, a link or
special file is not read, and both are noted on their sample instead of vanishing. A gzip shard is
never decompressed whole: :class:`GzipCursor` decompresses forward and :class:`Window` hands
``tarfile`` one episode's byte span of it.
"""

from __future__ import annotations

import gzip
import tarfile
import zlib
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from datakit.formats.jsondecode import GZIP_MAGIC
from datakit.limits import DEFAULT_LIMITS, Limits, format_bytes

__all__ = ["STREAM_ERRORS", "is_gzip", "open_maybe_gzip", "iter_shard_samples", "printable", "Window", "GzipCursor"]


def is_gzip(path: Path) -> bool:
    """A file's first bytes are the gzip magic (names lie: a ``.tar`` may be gzip)."""
    with open(path, "rb") as f:
        return f.read(2) == GZIP_MAGIC


def open_maybe_gzip(path: Path) -> BinaryIO:
    """Open a shard, decompressing when its first bytes are the gzip magic (names lie: ``.tar`` may be gzip)."""
    return gzip.open(path, "rb") if is_gzip(path) else open(path, "rb")  # type: ignore[return-value]


STREAM_ERRORS = (tarfile.TarError, OSError, EOFError, zlib.error)   # gzip.BadGzipFile is an OSError


def iter_shard_samples(fileobj: BinaryIO, name: str, limits: Limits = DEFAULT_LIMITS
                       ) -> Iterator[tuple[str, dict[str, bytes], tuple[int, int], str | None, list[str]]]:
    """Stream the samples of a tar stream: ``(key, {suffix: bytes}, (start, end), error, notes)``.

    Members sharing the part of the file name before its first dot form one sample (WebDataset's
    rule); ``(start, end)`` is the sample's byte span in the (decompressed) tar stream, headers
    included, so it can be re-read alone. Memory stays bounded whatever the stream holds: a member
    larger than ``limits.max_member_bytes`` is not read (the stream skips it) and ``notes`` says so;
    a member that is a link or a special file is not read either, and noted — a sample made only
    of such members is still yielded (with its notes), so it is counted and quarantined rather
    than lost. A read error (truncated, corrupt gzip, bad header) ends the stream
    with a last item ``("", {}, (0, 0), message, [])``.
    """
    key: str | None = None
    members: dict[str, bytes] = {}
    notes: list[str] = []
    start = end = 0
    try:
        with tarfile.open(fileobj=fileobj, mode="r|") as tar:
            for info in tar:
                base = info.name.rsplit("/", 1)[-1]
                k, _, suffix = base.partition(".")
                if k != key:
                    if key is not None:
                        yield key, members, (start, end), None, notes
                    key, members, notes, start = k, {}, [], info.offset
                end = info.offset_data + -(-info.size // tarfile.BLOCKSIZE) * tarfile.BLOCKSIZE \
                    if info.isfile() else info.offset_data
                if not info.isfile():
                    kind = "a symbolic link" if info.issym() else "a hard link" if info.islnk() else \
                        "a directory" if info.isdir() else "a special file"
                    notes.append(f"{name}:{printable(info.name)}: member is {kind}, not a regular file; not read")
                    continue
                if info.size > limits.max_member_bytes:
                    notes.append(f"{name}:{printable(info.name)}: member is {format_bytes(info.size)}, larger than "
                                 f"max_member_bytes ({format_bytes(limits.max_member_bytes)}); not read")
                    continue
                fobj = tar.extractfile(info)
                data = fobj.read() if fobj is not None else b""
                if suffix in members:
                    notes.append(f"{name}:{printable(info.name)}: member appears twice in the sample; "
                                 "the first is used")
                    continue
                members[suffix] = data
    except STREAM_ERRORS as e:
        if key is not None:
            yield key, members, (start, end), None, notes
        yield "", {}, (0, 0), f"{name}: unreadable after sample {key or '(start)'}: {type(e).__name__}: {e}", []
        return
    if key is not None:
        yield key, members, (start, end), None, notes


def printable(text: str) -> str:
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    return text if len(text) <= 80 else text[:77] + "..."


class Window:
    """At most ``size`` bytes of a stream, read forward (what ``tarfile`` streams one episode's span from)."""

    def __init__(self, f: Any, size: int, close: bool) -> None:
        self._f, self._left, self._close = f, max(size, 0), close

    def read(self, n: int = -1) -> bytes:
        n = self._left if n is None or n < 0 else min(n, self._left)
        data = self._f.read(n) if n else b""
        self._left -= len(data)
        return data

    def __enter__(self) -> "Window":
        return self

    def __exit__(self, *_: Any) -> None:
        if self._close:
            self._f.close()


class GzipCursor:
    """An open gzip shard and how far into its decompressed stream it has been read."""

    def __init__(self, path: Path) -> None:
        self.path, self.pos = path, 0
        self._f = gzip.open(path, "rb")

    def read(self, n: int) -> bytes:
        data = self._f.read(n)
        self.pos += len(data)
        return data

    def skip_to(self, offset: int) -> None:
        while self.pos < offset:
            if not self.read(min(offset - self.pos, 1 << 20)):
                raise EOFError(f"{self.path.name}: ends before byte {offset} of its tar stream")

    def close(self) -> None:
        self._f.close()
