"""JSON in and out: untrusted bytes parsed within bounds, and the one file writer/reader pair of every command.

Writing: :func:`write_json_atomic` is the only way datakit writes a JSON file (run configs, metrics
summaries, manifests, index.json, drive and study files), through :func:`datakit.outputs.write_atomic`:
a reader sees the old or the new file, never half of one, and a symbolic link at the target's name is
replaced, never written through. Non-finite floats are
written as ``null`` (a mean over nothing) unless ``nan="refuse"``. :func:`read_json` is its pair.

Reading untrusted bytes: bounded size, nesting and integer range, and bounded gzip inflation.

Every JSON document datakit reads from a file it did not just write — raw measurements,
``episode.json``, collector members, and a dataset's ``index.json``, sidecars, ``stats.json`` —
goes through :func:`parse_json` (or :func:`read_json_file`), so no input can make a reader recurse
without bound, allocate without bound or raise anything but :class:`JSONDecodeProblem`, whose
message names the source and, for a limit, the limit:

- the document is at most ``Limits.max_json_bytes`` (gzip members are inflated incrementally and
  stopped at that size, :func:`inflate`);
- arrays/objects nest at most ``Limits.max_json_depth`` levels;
- integers fit 64 bits (Python would parse a 4000-digit integer, and later ``float()`` of it fails).
"""

from __future__ import annotations

import json
import math
import re
import zlib
from pathlib import Path
from typing import Any, Callable

from datakit.errors import ConfigError, DatakitError, InputNotFoundError
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, Limits, format_bytes, read_bytes_limited
from datakit.outputs import write_atomic

__all__ = ["JSONDecodeProblem", "GZIP_MAGIC", "INT_BOUND", "inflate", "tree_problem", "parse_json",
           "read_json_file", "finite_json", "jsonable", "json_bytes", "write_json_atomic", "read_json",
           "loads_finite"]

GZIP_MAGIC = b"\x1f\x8b"
INT_BOUND = 2**63 - 1             # largest integer magnitude accepted in a JSON document
_CHUNK = 1 << 16


class JSONDecodeProblem(ValueError):
    """A JSON document could not be decoded safely; the message names the source and the position or limit."""


def inflate(data: bytes, max_bytes: int, source: str) -> bytes:
    """Inflate gzip data (any number of members), stopping as soon as the output passes ``max_bytes``.

    Raises:
        JSONDecodeProblem: corrupt or truncated gzip data, or more than ``max_bytes`` after inflation.
    """
    out: list[bytes] = []
    size = 0
    rest = data
    try:
        while rest:
            d = zlib.decompressobj(wbits=31)         # one gzip member
            buf = rest
            while True:
                chunk = d.decompress(buf, _CHUNK)
                size += len(chunk)
                if size > max_bytes:
                    raise JSONDecodeProblem(f"{source}: inflates to more than max_json_bytes "
                                            f"({format_bytes(max_bytes)}); not read")
                out.append(chunk)
                buf = d.unconsumed_tail
                if d.eof or (not buf and not chunk):
                    break
            if not d.eof:
                raise JSONDecodeProblem(f"{source}: gzip data is truncated (no end-of-stream marker)")
            rest = d.unused_data.lstrip(b"\0")          # trailing zero padding is allowed
            if rest and rest[:2] != GZIP_MAGIC:
                raise JSONDecodeProblem(f"{source}: {len(rest):,} bytes of garbage after the gzip data")
    except zlib.error as e:
        raise JSONDecodeProblem(f"{source}: gzip data is corrupt ({e})") from e
    return b"".join(out)


def tree_problem(value: Any, max_depth: int) -> str | None:
    """What is wrong with a parsed JSON value's shape: nesting deeper than ``max_depth`` or an
    integer beyond 64 bits; None when nothing is. Iterative, so any depth is safe to check."""
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        t = type(v)
        if t is int:
            if not -INT_BOUND <= v <= INT_BOUND:
                return "holds an integer beyond 64 bits"
            continue
        if t is not dict and t is not list:
            continue
        if depth > max_depth:
            return f"nests deeper than max_json_depth ({max_depth} levels)"
        for x in (v.values() if t is dict else v):
            tx = type(x)
            if tx is dict or tx is list:
                stack.append((x, depth + 1))
            elif tx is int and not -INT_BOUND <= x <= INT_BOUND:
                stack.append((x, depth + 1))
    return None


def parse_json(data: bytes | str, source: str, limits: Limits = DEFAULT_LIMITS,
               loads: Callable[[str], Any] = json.loads) -> Any:
    """Parse one JSON document within ``limits``.

    Args:
        data: the document (bytes are decoded as UTF-8, a BOM allowed; gzip is *not* undone here).
        source: file or member name used in messages.
        limits: size and nesting bounds.
        loads: the parser (``json.loads`` by default; non-strict parsers pass their own).

    Returns:
        The parsed value (NaN/Infinity literals parse, as Python's ``json`` does; callers that
        need finite numbers check them).

    Raises:
        JSONDecodeProblem: larger than ``max_json_bytes``, not UTF-8, not JSON, too deep, or an
            integer beyond 64 bits; the message names ``source``.
    """
    if len(data) > limits.max_json_bytes:
        raise JSONDecodeProblem(f"{source}: {format_bytes(len(data))}, larger than max_json_bytes "
                                f"({format_bytes(limits.max_json_bytes)}); not read")
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            text = bytes(data).decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise JSONDecodeProblem(f"{source}: not UTF-8 text ({e})") from e
    else:
        text = data
    try:
        value = loads(text)
    except RecursionError as e:
        raise JSONDecodeProblem(f"{source}: nests deeper than max_json_depth ({limits.max_json_depth} "
                                f"levels)") from e
    except json.JSONDecodeError as e:
        raise JSONDecodeProblem(f"{source}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from e
    except JSONDecodeProblem:
        raise
    except (ValueError, OverflowError) as e:
        if "integer string conversion" in str(e):   # Python refuses integers of more than 4300 digits
            raise JSONDecodeProblem(f"{source}: holds an integer of more than 4300 digits, beyond 64 bits") from e
        raise JSONDecodeProblem(f"{source}: not valid JSON ({str(e).splitlines()[0][:120]})") from e
    if not _plainly_within(text, limits.max_json_depth):
        problem = tree_problem(value, limits.max_json_depth)
        if problem is not None:
            raise JSONDecodeProblem(f"{source}: {problem}")
    return value


_LONG_DIGITS = re.compile(r"[0-9]{19}")     # an integer beyond 64 bits (INT_BOUND) has at least 19 digits


def _plainly_within(text: str, max_depth: int) -> bool:
    """True when the text alone proves what :func:`tree_problem` checks: no more opening brackets than
    ``max_depth`` (so no deeper nesting) and no run of 19 digits (so no integer beyond 64 bits). A raw
    measurement passes in 2 µs instead of walking its tree; anything else is walked."""
    return text.count("[") + text.count("{") <= max_depth and _LONG_DIGITS.search(text) is None


def read_json_file(path: Path, source: str, limits: Limits = DEFAULT_LIMITS) -> Any:
    """Read and parse one JSON file within ``limits`` (a gzip file is inflated within them too).

    Raises:
        JSONDecodeProblem: see :func:`parse_json`; also a file larger than ``max_json_bytes``.
        OSError: the file cannot be read.
    """
    try:
        data = read_bytes_limited(path, limits.max_json_bytes, source, "max_json_bytes")
    except LimitExceeded as e:
        raise JSONDecodeProblem(str(e)) from e
    if data[:2] == GZIP_MAGIC:
        data = inflate(data, limits.max_json_bytes, source)
    return parse_json(data, source, limits)


def finite_json(value: Any) -> bool:
    """True when every number inside ``value`` is finite (``json.dumps(allow_nan=False)`` accepts it)."""
    stack = [value]
    while stack:
        v = stack.pop()
        t = type(v)
        if t is float:
            if not math.isfinite(v):
                return False
        elif t is dict:
            stack.extend(v.values())
        elif t is list or t is tuple:
            stack.extend(v)
    return True


# ---- the one writer/reader pair ---------------------------------------------------------------------

def jsonable(v: Any) -> Any:
    """``v`` with every non-finite float (NaN: a mean over nothing) as None, so it is valid JSON (``null``)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    return v


def json_bytes(obj: Any, indent: int | None = 1, nan: str = "null", where: str = "") -> bytes:
    """The bytes :func:`write_json_atomic` writes: ``indent`` None is compact (no spaces), a newline at the end.

    Raises:
        ValueError: ``nan="refuse"`` and a value is NaN or infinite (the message names ``where``).
    """
    if nan not in ("null", "refuse"):
        raise ValueError(f"nan must be 'null' or 'refuse', got {nan!r}")
    try:
        text = json.dumps(jsonable(obj) if nan == "null" else obj, indent=indent, allow_nan=False,
                          separators=(",", ":") if indent is None else None)
    except ValueError as e:   # json's own message names neither the file nor the cause
        raise ValueError(f"{where}: not written, a value is NaN or infinite, which JSON cannot hold ({e})") from e
    return (text + "\n").encode()


def write_json_atomic(path: Path, obj: Any, indent: int | None = 1, nan: str = "null", fsync: bool = True) -> bytes:
    """Write ``obj`` as JSON to ``path`` atomically (:func:`datakit.outputs.write_atomic`); returns the bytes.

    Args:
        path: the target; whatever is at that name (a file, a symbolic link) is replaced, never written into.
        obj: the document.
        indent: spaces per level, or None for compact JSON.
        nan: ``"null"`` writes non-finite floats as null; ``"refuse"`` raises instead.
        fsync: flush the file to disk before the rename (a durable write).

    Raises:
        ValueError: ``nan="refuse"`` and a value is not finite.
        OSError: the folder cannot be written.
    """
    data = json_bytes(obj, indent, nan, str(path))
    write_atomic(Path(path), data, fsync)
    return data


def read_json(path: Path, what: str, error: type[DatakitError] = ConfigError, limits: Limits = DEFAULT_LIMITS,
              allow_nan: bool = False) -> Any:
    """Read one JSON file datakit wrote (or a user edited): the pair of :func:`write_json_atomic`.

    Bounded like every untrusted read (``limits``: size, nesting, integer range), regular files only (a
    FIFO at the name is refused, not waited on), and NaN/Infinity literals refused unless ``allow_nan``
    (datakit writes them as null, so one in a file was put there by someone else).

    Args:
        path: the file.
        what: what it should be, for the message (``"the run's config"``).
        error: the error raised for a damaged file (e.g. :class:`~datakit.errors.CacheCorruptError`).
        limits: the bounds.
        allow_nan: accept NaN/Infinity literals.

    Raises:
        InputNotFoundError: the file is missing.
        error: unreadable, not a regular file, too large, not JSON, too deep, or holds NaN.
    """
    path = Path(path)
    try:
        data = read_bytes_limited(path, limits.max_json_bytes, str(path), "max_json_bytes")
    except FileNotFoundError as e:
        raise InputNotFoundError(f"{path}: missing ({what})") from e
    except LimitExceeded as e:
        raise error(f"{e} ({what})") from e
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror or e})") from e
    loads: Callable[[str], Any] = json.loads if allow_nan else loads_finite
    try:
        return parse_json(data, str(path), limits, loads=loads)
    except JSONDecodeProblem as e:
        raise error(f"{e} ({what}); truncated or edited?") from e


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"holds {name}, which datakit never writes")


def loads_finite(text: str) -> Any:
    """``json.loads`` refusing NaN and Infinity literals (datakit writes them as null)."""
    return json.loads(text, parse_constant=_refuse_constant)
