"""WebDataset shard files: deterministic tar writing, the offsets sidecar, and offset-based reads.

A shard is a plain POSIX (ustar) tar in which each sample is a run of members sharing a key
(``{key}.rgb_front.jpg``, …, ``{key}.json``; ``docs/dataset-format.md``). Headers are
deterministic (mtime 0, uid/gid 0, empty uname/gname, mode 0o644), so equal samples give
byte-identical shards. Beside each ``name.tar`` sits ``name.offsets.json`` with the byte offset and
size of every member's data, so a reader can ``pread`` one member (or one sample's contiguous
members) without walking the tar (:class:`ShardFile`, :class:`ShardCache`); :func:`read_shard` is
the plain sequential ``tarfile`` walk, the independent reader of verification and tests.

Writing is crash-safe: a shard and its sidecar are written under a temporary name
(``*.partial``) and renamed only when complete, so a killed run never leaves a partial shard
under its final name.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import sys
import tarfile
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from datakit.errors import ShardCorruptError
from datakit.limits import Limits
from datakit.outputs import TMP_SUFFIX, fsync_dir
from datakit.safejson import JSONDecodeProblem, read_json_file

__all__ = [
    "BLOCK",
    "PARTIAL_SUFFIX",
    "OFFSETS_SUFFIX",
    "ShardInfo",
    "EncodedSample",
    "encode_sample",
    "tar_header",
    "write_all",
    "offsets_path",
    "ShardWriter",
    "InlineHasher",
    "ThreadHasher",
    "close_shards",
    "write_shard",
    "read_shard",
    "load_offsets",
    "ShardFile",
    "ShardCache",
]

BLOCK = 512                          # tar block size, bytes
_END_OF_ARCHIVE = b"\0" * (2 * BLOCK)  # two zero blocks close a tar
PARTIAL_SUFFIX = TMP_SUFFIX           # temporary name of a shard (or sidecar) being written (".partial")
OFFSETS_SUFFIX = ".offsets.json"     # sidecar: shards/train-000000.tar → train-000000.offsets.json

# Fixed parts of a ustar header, byte-identical to tarfile.TarInfo.tobuf(USTAR_FORMAT) for a
# regular file with mode 0o644, uid/gid 0, mtime 0 and empty uname/gname.
_MODE_UID_GID = b"0000644\0" + b"0000000\0" + b"0000000\0"            # 24 bytes
_MTIME = b"00000000000\0"                                              # 12 bytes
_TAIL = (b"0" + b"\0" * 100 + b"ustar\x0000" + b"\0" * 32 + b"\0" * 32
         + b"\0" * 16 + b"\0" * 155 + b"\0" * 12)  # typeflag … dev numbers (empty), prefix, pad
_CHKSUM_BLANK = b" " * 8
_FIXED_SUM = sum(_MODE_UID_GID) + sum(_MTIME) + sum(_CHKSUM_BLANK) + sum(_TAIL)
_MAX_NAME = 100
_MAX_SIZE = 8**11 - 1                # largest size an 11-digit octal field holds (8 GiB)
_SIDECAR_LIMITS = Limits(max_json_bytes=2 * 2**30, max_json_depth=8)   # a sidecar is flat: 4 levels


def tar_header(name: str, size: int) -> bytes:
    """The deterministic 512-byte ustar header of a regular file member.

    Args:
        name: member name (ASCII, at most 100 bytes; sample keys are far shorter).
        size: data size in bytes.

    Returns:
        The header block, identical to what ``tarfile`` writes for the same member with
        mode 0o644, uid/gid 0, mtime 0 and empty owner names.

    Raises:
        ValueError: the name is too long or not ASCII, or the size does not fit a ustar header.
    """
    raw = name.encode("ascii")
    if len(raw) > _MAX_NAME:
        raise ValueError(f"tar member name {name!r} is longer than {_MAX_NAME} bytes")
    if not 0 <= size <= _MAX_SIZE:
        raise ValueError(f"tar member {name!r}: size {size} does not fit a ustar header")
    name_field = raw.ljust(_MAX_NAME, b"\0")
    size_field = b"%011o\0" % size
    chksum = _FIXED_SUM + sum(name_field) + sum(size_field)
    return b"".join((name_field, _MODE_UID_GID, size_field, _MTIME,
                     b"%06o\0 " % chksum, _TAIL))


def _padding(size: int) -> bytes:
    return b"\0" * (-size % BLOCK)


@dataclass(frozen=True)
class EncodedSample:
    """One sample already laid out as tar bytes (headers + data + padding of every member).

    ``members`` maps each member's suffix (``"rgb_front.jpg"``, ``"json"``) to the
    ``(offset, size)`` of its data *relative to the start of this blob*. Building the blob is the
    expensive part of writing and can happen in a worker process; the writer only appends it.
    """

    key: str
    blob: bytes | memoryview            # memoryview when sliced out of a larger buffer
    members: dict[str, tuple[int, int]]


def encode_sample(key: str, members: Sequence[tuple[str, bytes]]) -> EncodedSample:
    """Lay out one sample's members as tar bytes, in the order given.

    Args:
        key: the sample key (no dots).
        members: ``(suffix, data)`` pairs, e.g. ``("rgb_front.jpg", jpeg_bytes)``; the member is
            named ``{key}.{suffix}``.

    Returns:
        The encoded sample.

    Raises:
        ValueError: the key contains a dot, a suffix repeats, a name is too long or not ASCII, or
            a size does not fit a ustar header.
    """
    if "." in key:
        raise ValueError(f"sample key {key!r} must not contain '.'")
    stem = key.encode("ascii") + b"."
    stem_sum = sum(stem)
    parts: list[bytes] = []
    offsets: dict[str, tuple[int, int]] = {}
    pos = 0
    for suffix, data in members:
        if suffix in offsets:
            raise ValueError(f"sample {key!r}: member {suffix!r} given twice")
        size = len(data)
        raw_suffix, suffix_sum = _suffix_bytes(suffix)
        name = stem + raw_suffix
        if len(name) > _MAX_NAME or not 0 <= size <= _MAX_SIZE:
            parts.append(tar_header(f"{key}.{suffix}", size))      # raises, naming the member
        size_field = b"%011o\0" % size
        # tar_header's bytes, with the name's checksum summed once per key (6 headers per frame)
        chksum = _FIXED_SUM + stem_sum + suffix_sum + sum(size_field)
        parts += (name.ljust(_MAX_NAME, b"\0"), _MODE_UID_GID, size_field, _MTIME, b"%06o\0 " % chksum, _TAIL,
                  data, _PADS[size % BLOCK])
        offsets[suffix] = (pos + BLOCK, size)
        pos += BLOCK + size + (-size % BLOCK)
    return EncodedSample(key=key, blob=b"".join(parts), members=offsets)


_PADS = [b"\0" * (-n % BLOCK) for n in range(BLOCK)]   # padding after n % 512 bytes of data
_SUFFIXES: dict[str, tuple[bytes, int]] = {}


def _suffix_bytes(suffix: str) -> tuple[bytes, int]:
    """A member suffix as ASCII bytes and their byte sum (cached: the same six suffixes every frame)."""
    found = _SUFFIXES.get(suffix)
    if found is None:
        raw = suffix.encode("ascii")
        found = _SUFFIXES[suffix] = (raw, sum(raw))
    return found


def write_all(fd: int, buffers: Sequence[bytes | memoryview]) -> int:
    """Write ``buffers`` to ``fd`` in order with as few ``writev`` calls as the OS allows; returns the bytes written.

    One system call for a run of samples instead of one per sample; partial writes are
    continued, so nothing is lost when the kernel writes less than asked.
    """
    total = 0
    views = [memoryview(b).cast("B") for b in buffers if len(b)]
    while views:
        batch = views[:_IOV_MAX]
        n = os.writev(fd, batch)
        total += n
        done = 0
        while done < len(batch) and n >= len(batch[done]):
            n -= len(batch[done])
            done += 1
        views = views[done:]
        if n:
            views[0] = views[0][n:]
    return total


_START_WRITEBACK = getattr(os, "posix_fadvise", None) if sys.platform.startswith("linux") else None
_IOV_MAX = min(os.sysconf("SC_IOV_MAX") if hasattr(os, "sysconf") and "SC_IOV_MAX" in os.sysconf_names else 16, 1024)


def offsets_path(shard: Path) -> Path:
    """The offsets sidecar of a shard: ``train-000000.tar`` → ``train-000000.offsets.json``."""
    return shard.with_name(shard.name.removesuffix(".tar") + OFFSETS_SUFFIX)


@dataclass
class ShardInfo:
    """What a finished shard holds; ``path``/``offsets`` are relative to the dataset root when
    the writer was given one, else absolute."""

    path: str
    split: str
    samples: int
    bytes: int
    sha256: str
    episodes: list[str]
    offsets: str

    def to_dict(self) -> dict[str, Any]:
        """The ``index.json`` ``shards`` entry."""
        return {"path": self.path, "split": self.split, "samples": self.samples,
                "bytes": self.bytes, "sha256": self.sha256, "episodes": list(self.episodes),
                "offsets": self.offsets}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ShardInfo":
        """Inverse of :meth:`to_dict`."""
        return cls(path=d["path"], split=d["split"], samples=int(d["samples"]),
                   bytes=int(d["bytes"]), sha256=d["sha256"], episodes=list(d["episodes"]),
                   offsets=d["offsets"])


def close_shards(writers: Sequence["ShardWriter"], sync_dir: bool = True) -> list[ShardInfo]:
    """Finish several shards at once, as :meth:`ShardWriter.close` does each: end blocks, fsync, sidecar, rename.

    The tars are fsynced concurrently (one thread each) and each directory once after the renames, so the
    end of a run with a train and a val shard waits for the disk once, not four times. Every tar
    is durable before it is renamed; every sidecar is renamed before its tar. ``sync_dir=False`` leaves the
    directory's fsync to the caller (ingest does it once, before ``index.json``: a rename a crash lost is
    a shard its journal's check finds missing, and writes again).

    Returns:
        The shards' index entries, in the order given.
    """
    sizes = []
    for w in writers:
        write_all(w._file.fileno(), [_END_OF_ARCHIVE])
        w._sha.update_all([_END_OF_ARCHIVE])
        sizes.append(w._pos + len(_END_OF_ARCHIVE))
    durable = [w for w in writers if w.fsync]
    if len(durable) == 1:
        os.fsync(durable[0]._file.fileno())
    elif durable:
        errors: list[BaseException] = []

        def sync(fd: int) -> None:
            try:
                os.fsync(fd)
            except BaseException as e:  # noqa: BLE001 - re-raised in the caller below
                errors.append(e)
        threads = [threading.Thread(target=sync, args=(w._file.fileno(),)) for w in durable]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
    infos = []
    for w, size in zip(writers, sizes):
        w._file.close()
        side = offsets_path(w.path)
        side_tmp = side.with_name(side.name + PARTIAL_SUFFIX)
        side_tmp.write_text(json.dumps({"shard": w.path.name, "samples": w._samples}, separators=(",", ":")) + "\n")
        os.replace(side_tmp, side)     # sidecar first: a shard under its final name has one
        os.replace(w._tmp, w.path)
        infos.append(w._info(size))
    if sync_dir:
        for folder in dict.fromkeys(w.path.parent for w in writers):
            fsync_dir(folder)
    return infos


class InlineHasher:
    """A sha256 computed as the bytes come (a shard's as it is written, a part's as a merge copies it)."""

    def __init__(self) -> None:
        self._sha = hashlib.sha256()

    def update_all(self, chunks: Sequence[bytes | memoryview]) -> None:
        for chunk in chunks:
            self._sha.update(chunk)

    def hexdigest(self) -> str:
        return self._sha.hexdigest()


class ThreadHasher(InlineHasher):
    """A sha256 computed by a thread of its own from the chunks queued to it: hashlib releases the GIL, so
    in the serial part of a run — the main process of a run with workers, a merge of parts — hashing an
    episode (≈ 9 ms for 9 MB) runs beside writing the next one and closing the shard. :meth:`hexdigest`
    waits for the queue to drain (the chunks must stay valid until then)."""

    def __init__(self) -> None:
        super().__init__()
        self._queue: queue.SimpleQueue[list[bytes | memoryview] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="datakit-shard-sha256", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (chunks := self._queue.get()) is not None:
            super().update_all(chunks)

    def update_all(self, chunks: Sequence[bytes | memoryview]) -> None:
        self._queue.put(list(chunks))

    def hexdigest(self) -> str:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        return self._sha.hexdigest()


@dataclass
class ShardWriter:
    """Append encoded samples to one shard; :meth:`close` makes it appear under its final name.

    The tar is written to ``{path}.partial`` while its sha256 is computed on the fly; on close the
    end-of-archive blocks are added, the offsets sidecar is written (also via a temporary name),
    the tar is fsynced and renamed. :meth:`abort` removes the temporary files.
    """

    path: Path                        # final shard path, e.g. dataset/shards/train-000000.tar
    split: str = ""                   # recorded in ShardInfo
    root: Path | None = None          # make ShardInfo paths relative to this directory
    fsync: bool = True                # fsync the tar before renaming (crash safety)
    hash_in_thread: bool = False      # compute the sha256 in a thread beside the writes (see ThreadHasher)
    _file: Any = field(init=False, repr=False)
    _sha: Any = field(init=False, repr=False)
    _pos: int = field(init=False, default=0)
    _samples: list[dict[str, Any]] = field(init=False, default_factory=list)
    _episodes: list[str] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self._tmp = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self._file = open(self._tmp, "wb", buffering=0)     # samples are large: written as they come (write_all)
        self._sha = ThreadHasher() if self.hash_in_thread else InlineHasher()

    @property
    def samples(self) -> int:
        """Samples written so far."""
        return len(self._samples)

    @property
    def bytes(self) -> int:
        """Bytes written so far (without the end-of-archive blocks)."""
        return self._pos

    def add(self, sample: EncodedSample, episode: str | None = None) -> None:
        """Append one encoded sample; ``episode`` is recorded in the shard's episode list."""
        self.add_run([sample], episode)

    def add_run(self, samples: Sequence[EncodedSample], episode: str | None = None,
                joined: bytes | memoryview | None = None) -> None:
        """Append encoded samples in order with one ``writev`` (all of ``episode``, when given).

        ``joined``, when given, is the samples' blobs as one contiguous buffer (a worker's spill
        file): it is written and hashed in one piece.
        """
        fd, start = self._file.fileno(), self._pos
        blobs = [s.blob for s in samples] if joined is None else [joined]
        assert joined is None or len(joined) == sum(len(s.blob) for s in samples)
        write_all(fd, blobs)
        self._sha.update_all(blobs)
        entries, base = self._samples, self._pos
        for sample in samples:
            entries.append({"key": sample.key, "members": {
                suffix: [base + off, size] for suffix, (off, size) in sample.members.items()}})
            base += len(sample.blob)
        self._pos = base
        if self.fsync and _START_WRITEBACK is not None and base > start:
            # Linux: start writing these pages to disk now, so the fsync at close finds them written
            # (14 ms → 0.3 ms for the last shard of a run; dirty pages stay cached)
            _START_WRITEBACK(fd, start, base - start, os.POSIX_FADV_DONTNEED)
        if samples and episode is not None and (not self._episodes or self._episodes[-1] != episode):
            self._episodes.append(episode)

    def close(self) -> ShardInfo:
        """Finish the shard: end blocks, sidecar, fsync, rename. Returns its index entry."""
        return close_shards([self])[0]

    def _info(self, size: int) -> ShardInfo:
        def rel(p: Path) -> str:
            return p.relative_to(self.root).as_posix() if self.root is not None else str(p)

        return ShardInfo(path=rel(self.path), split=self.split, samples=len(self._samples),
                         bytes=size, sha256=self._sha.hexdigest(), episodes=list(self._episodes),
                         offsets=rel(offsets_path(self.path)))

    def abort(self) -> None:
        """Drop the shard being written (removes the temporary file)."""
        self._sha.hexdigest()             # a hashing thread ends
        if not self._file.closed:
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._file.closed:
            self.close()


def write_shard(path: Path, samples: Iterable[tuple[str, Sequence[tuple[str, bytes]]]],
                split: str = "") -> ShardInfo:
    """Write one whole shard from ``(key, [(suffix, data), ...])`` samples, in order.

    Args:
        path: final shard path (``*.tar``); its sidecar is written beside it.
        samples: the samples; members keep the order given.
        split: recorded in the returned info.

    Returns:
        The shard's index entry (absolute paths).
    """
    with ShardWriter(Path(path), split=split) as w:
        for key, members in samples:
            w.add(encode_sample(key, members))
        return w.close()


def read_shard(path: Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Walk a shard with ``tarfile`` and yield ``(key, {suffix: data})`` per sample, in order.

    This is the sequential reader (it needs no sidecar); for random access use
    :class:`ShardFile`.

    Raises:
        ShardCorruptError: the tar is truncated or unreadable, or holds a non-file member.
    """
    path = Path(path)
    key: str | None = None
    members: dict[str, bytes] = {}
    try:
        with open(path, "rb") as raw, tarfile.open(fileobj=raw, mode="r:") as tar:
            for info in tar:
                if not info.isfile():
                    raise ShardCorruptError(f"{path}: member {info.name!r} is not a regular file")
                k, _, suffix = info.name.partition(".")
                if k != key:
                    if key is not None:
                        yield key, members
                    key, members = k, {}
                f = tar.extractfile(info)
                assert f is not None  # regular file, checked above
                data = f.read()
                if len(data) != info.size:
                    raise tarfile.ReadError(f"member {info.name!r} has {len(data)} of {info.size} bytes")
                members[suffix] = data
            # tarfile stops quietly at end of file; a complete tar ends with two zero blocks
            raw.seek(tar.offset)
            if raw.read(len(_END_OF_ARCHIVE)) != _END_OF_ARCHIVE:
                raise tarfile.ReadError(f"no end-of-archive blocks after byte {tar.offset}")
    except (tarfile.TarError, OSError, EOFError) as e:
        raise ShardCorruptError(f"{path}: unreadable tar ({e}); re-run `datakit ingest` "
                                f"or `datakit verify` to find the damaged shard") from e
    if key is not None:
        yield key, members


def load_offsets(shard: Path) -> list[dict[str, Any]]:
    """Read a shard's offsets sidecar: ``[{"key": k, "members": {suffix: [offset, size]}}]``.

    Every entry is checked for the documented types (a key string, members mapping to two
    integers >= 0), so a damaged sidecar fails here with its name rather than later in a read.

    Raises:
        ShardCorruptError: the sidecar is missing, not valid JSON, or not of the documented shape.
    """
    side = offsets_path(Path(shard))
    try:
        doc = read_json_file(side, str(side), _SIDECAR_LIMITS)
    except FileNotFoundError as e:
        raise ShardCorruptError(f"{side}: offsets sidecar missing for shard {Path(shard).name}") from e
    except (JSONDecodeProblem, OSError) as e:
        raise ShardCorruptError(f"{side}: malformed offsets sidecar ({e})") from e
    samples = doc.get("samples") if isinstance(doc, dict) else None
    if not isinstance(samples, list):
        why = "'samples' is not a list"
        raise ShardCorruptError(f"{side}: malformed offsets sidecar ({why})") from ValueError(why)
    for i, entry in enumerate(samples):
        problem = _entry_problem(entry)
        if problem is not None:
            why = f"sample {i}: {problem}"
            raise ShardCorruptError(f"{side}: malformed offsets sidecar ({why}); "
                                    "run `datakit verify`") from ValueError(why)
    return samples


def _entry_problem(entry: Any) -> str | None:
    if (not isinstance(entry, dict) or not isinstance(entry.get("key"), str)
            or not isinstance(entry.get("members"), dict)):
        return "needs a string 'key' and an object 'members'"
    for suffix, where in entry["members"].items():
        if not (isinstance(where, list) and len(where) == 2 and all(type(v) is int and v >= 0 for v in where)):
            return f"member {suffix!r:.40} must be [offset, size], two integers >= 0, got {where!r:.40}"
    return None


class ShardFile:
    """Random access to one shard: an open descriptor read with ``os.pread`` at the sidecar offsets.

    ``pread`` has no file position, so a descriptor inherited through ``fork`` is safe to share,
    and nothing is mapped (page-cache pages are not counted in the process's RSS, unlike
    ``mmap``). :meth:`read` takes a raw ``(offset, size)`` range (the loader's hot path, offsets
    precomputed per frame); :meth:`read_member`/:meth:`read_sample` look a key up in the offsets
    sidecar, loaded on first use. Errors are :class:`ShardCorruptError` naming the shard (``name``,
    e.g. its URL) and the sample. Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path: Path, offsets: list[dict[str, Any]] | None = None, name: str = "") -> None:
        self.path = Path(path)
        self.name = name or str(self.path)
        self._samples = offsets
        self._position: dict[str, int] | None = None
        try:
            self._fd = os.open(self.path, os.O_RDONLY)
        except OSError as e:
            raise ShardCorruptError(f"{self.name}: cannot open shard ({e.strerror})") from e
        self.size = os.fstat(self._fd).st_size        # bytes, for messages

    @property
    def samples(self) -> list[dict[str, Any]]:
        """The sidecar entries ``[{"key", "members": {suffix: [offset, size]}}]``, in shard order."""
        if self._samples is None:
            self._samples = load_offsets(self.path)
        return self._samples

    @property
    def keys(self) -> list[str]:
        """Sample keys in shard order."""
        return [s["key"] for s in self.samples]

    def __len__(self) -> int:
        return len(self.samples)

    def position(self, key: str) -> int:
        """Index of a key inside the shard. Raises KeyError when absent."""
        if self._position is None:
            self._position = {s["key"]: i for i, s in enumerate(self.samples)}
        return self._position[key]

    def read(self, offset: int, size: int, what: str = "data") -> bytes:
        """``size`` bytes at ``offset`` with one ``pread``; ``what`` names them in the error.

        Raises:
            ShardCorruptError: the range lies (partly) outside the file, e.g. a truncated shard,
                or the read fails.
        """
        if type(offset) is not int or type(size) is not int or offset < 0 or size < 0 or offset + size > self.size:
            # checked before reading: a damaged sidecar saying [1e15, 1e12] must not allocate a terabyte
            end = offset + size if type(offset) is int and type(size) is int else f"{offset!r:.20} + {size!r:.20}"
            raise ShardCorruptError(f"{self.name}: {what} at [{offset!r:.20}, {end}) lies outside the "
                                    f"{self.size}-byte shard (truncated?); run `datakit verify`")
        try:
            data = os.pread(self._fd, size, offset)
        except OSError as e:
            raise ShardCorruptError(f"{self.name}: cannot read {what} ({e.strerror}); run `datakit verify`") from e
        if len(data) != size:
            raise ShardCorruptError(f"{self.name}: {what} at [{offset}, {offset + size}) lies outside "
                                    f"the {self.size}-byte shard (truncated?); run `datakit verify`")
        return data

    def check_headers(self, entry: Mapping[str, Any]) -> None:
        """Check that the tar header before each member of a sidecar entry names that member and its size.

        One 512-byte read per member: cheap next to the data, and what makes a reader that follows
        a sidecar (``export-zarr``, ``show``) notice swapped or shifted offsets.

        Raises:
            ShardCorruptError: a header names another member or size; the message names both.
        """
        key = entry["key"]
        for suffix, (offset, size) in entry["members"].items():
            if offset < BLOCK:
                raise ShardCorruptError(f"{self.name}: sample {key} member {suffix}: offset {offset} leaves no room "
                                        f"for its tar header; run `datakit verify`")
            header = self.read(offset - BLOCK, BLOCK, f"the tar header of sample {key} member {suffix}")
            name = header[:_MAX_NAME].rstrip(b"\0").decode("utf-8", "replace")
            try:
                stored = int(header[124:135].rstrip(b"\0 ") or b"0", 8)
            except ValueError:
                stored = -1
            if name != f"{key}.{suffix}" or stored != size:
                raise ShardCorruptError(f"{self.name}: the offsets sidecar puts sample {key} member {suffix} "
                                        f"({size} bytes) at byte {offset}, but the tar header there is {name!r:.80} "
                                        f"({stored} bytes); run `datakit verify`")

    def read_member(self, key: str, member: str) -> bytes:
        """One member of one sample, e.g. ``read_member(k, "json")``. Raises KeyError when absent."""
        o, n = self.samples[self.position(key)]["members"][member]
        return self.read(o, n, f"sample {key} member {member}")

    def _entry(self, entry: Mapping[str, Any]) -> dict[str, bytes]:
        # One pread spanning every member (they are contiguous in a shard: headers and padding
        # between them), sliced by the sidecar offsets.
        members = entry["members"]
        if not members:
            return {}
        begin = min(o for o, _ in members.values())
        end = max(o + n for o, n in members.values())
        blob = self.read(begin, end - begin, f"sample {entry['key']}")
        return {s: blob[o - begin:o - begin + n] for s, (o, n) in members.items()}

    def read_sample(self, key: str) -> dict[str, bytes]:
        """All members of one sample by key, ``{suffix: bytes}``. Raises KeyError when absent."""
        return self._entry(self.samples[self.position(key)])

    def __getitem__(self, i: int) -> dict[str, bytes]:
        return self._entry(self.samples[i])

    def __iter__(self) -> Iterator[tuple[str, dict[str, bytes]]]:
        for entry in self.samples:
            yield entry["key"], self._entry(entry)

    def close(self) -> None:
        """Close the descriptor (idempotent)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "ShardFile":
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except (OSError, AttributeError):  # pragma: no cover - half-built object, interpreter exit
            pass


class ShardCache:
    """The shards one process reads, kept open as :class:`ShardFile` (at most ``max_open``, LRU).

    ``open_shard(name)`` opens a shard (e.g. fetching a remote one first). Pickling drops the open
    files, so a spawned worker opens its own; forked workers share the inherited descriptors,
    which ``pread`` makes safe.
    """

    def __init__(self, open_shard: Callable[[str], ShardFile] = ShardFile, max_open: int = 256) -> None:
        self.open_shard, self.max_open = open_shard, max_open
        self._files: OrderedDict[str, ShardFile] = OrderedDict()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_files": OrderedDict()}

    def get(self, name: str) -> ShardFile:
        """The open shard ``name``, opening it (and closing the least recently used) if needed."""
        f = self._files.get(name)
        if f is not None:
            self._files.move_to_end(name)
            return f
        f = self._files[name] = self.open_shard(name)
        while len(self._files) > self.max_open:
            self._files.popitem(last=False)[1].close()
        return f

    def close(self) -> None:
        """Close every open shard."""
        while self._files:
            self._files.popitem()[1].close()
