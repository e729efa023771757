"""Run files read back: every JSON and JSON Lines file a command wrote and a later one reads, checked field by field.

A run file (a run's ``config.json``, ``metrics.jsonl``, ``summary.json``, checkpoint pointers, ``grid.json``,
``study.json``, ``drive.json``, a cache manifest, ``eval-*.json``, ``ablation-*.json``, ``results.json``,
``route.json``, ``events.jsonl``, ``plan.json``) may have been torn by a kill, edited by hand or replaced by
something else entirely. Every reader goes through this module (issue 20 §5):

- :func:`read_record` / :func:`read_lines`: bounded like every untrusted read (:mod:`datakit.safejson`: size,
  nesting, 64-bit integers, NaN refused, FIFOs and devices refused instead of waited on), then checked
  against a :class:`Spec`; any problem is one line naming the file and the field
  (``RUN/summary.json: steps must be an integer ≥ 0, got 'x'``), raised as the caller's error class;
- :func:`inside`: a path held in a run file (``grid.json runs[].dir``, a pointer's ``checkpoint``, a cache
  manifest's ``files[].file``, a drive's driver names) is data, not an order: it is resolved against its own
  folder, and anything absolute, with ``..``, or leading outside that folder (through a link too) is refused,
  naming the file and field.

The specs are small combinators (``Obj``, ``List``, ``Map``, ``Int``, ``Num``, ``Str``, ``Enum``, ``Opt``,
``ANY``), so each reader states the fields it relies on next to the code that uses them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Mapping

from datakit.errors import ConfigError, DatakitError
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, Limits, read_bytes_limited
from datakit.safejson import JSONDecodeProblem, loads_finite, parse_json, read_json

__all__ = ["Spec", "Obj", "List", "Map", "Int", "Num", "Str", "Bool", "Enum", "Opt", "ANY", "NAME",
           "NAME_RE", "problems_of", "check", "read_record", "read_lines", "inside"]

_MAX_LISTED = 3                  # problems named in one error line
_REPR = 60                       # characters of a found value shown in a message
NAME_RE = re.compile(r"(?!\.)[^/\\\x00]+")     # one path part, not hidden: a folder or file name datakit writes


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _REPR else text[:_REPR - 1] + "…"


def _at(path: str, key: str | int) -> str:
    return f"{path}[{key}]" if isinstance(key, int) else (f"{path}.{key}" if path else str(key))


class Spec:
    """What one value of a run file must be; :meth:`problems` lists what is wrong with a value (empty: fine)."""

    def problems(self, value: Any, path: str) -> list[str]:  # pragma: no cover - every spec overrides it
        raise NotImplementedError


@dataclass(frozen=True)
class _Any(Spec):
    def problems(self, value: Any, path: str) -> list[str]:
        return []


ANY: Spec = _Any()


def _name(path: str) -> str:
    return path or "the document"


@dataclass(frozen=True)
class Int(Spec):
    """An integer (not a bool) in ``[low, high]``."""

    low: int | None = None
    high: int | None = None

    def problems(self, value: Any, path: str) -> list[str]:
        ok = isinstance(value, int) and not isinstance(value, bool) and (self.low is None or value >= self.low) \
            and (self.high is None or value <= self.high)
        return [] if ok else [f"{_name(path)} must be an integer{_range(self.low, self.high)}, got {_shown(value)}"]


@dataclass(frozen=True)
class Num(Spec):
    """A finite number (int or float, not a bool) in ``[low, high]``."""

    low: float | None = None
    high: float | None = None

    def problems(self, value: Any, path: str) -> list[str]:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
            and (self.low is None or value >= self.low) and (self.high is None or value <= self.high)
        return [] if ok else [f"{_name(path)} must be a finite number{_range(self.low, self.high)}, got "
                              f"{_shown(value)}"]


def _range(low: float | None, high: float | None) -> str:
    if low is not None and high is not None:
        return f" in [{low:g}, {high:g}]"
    if low is not None:
        return f" ≥ {low:g}"
    return f" ≤ {high:g}" if high is not None else ""


@dataclass(frozen=True)
class Str(Spec):
    """A string; ``pattern`` (a full match) and ``nonempty`` narrow it."""

    pattern: re.Pattern[str] | None = None
    nonempty: bool = False
    what: str = "a string"

    def problems(self, value: Any, path: str) -> list[str]:
        ok = isinstance(value, str) and (not self.nonempty or bool(value)) \
            and (self.pattern is None or self.pattern.fullmatch(value) is not None)
        return [] if ok else [f"{_name(path)} must be {self.what}, got {_shown(value)}"]


NAME = Str(NAME_RE, nonempty=True, what="a plain name (one path part, not starting with '.')")


@dataclass(frozen=True)
class Bool(Spec):
    def problems(self, value: Any, path: str) -> list[str]:
        return [] if isinstance(value, bool) else [f"{_name(path)} must be true or false, got {_shown(value)}"]


@dataclass(frozen=True)
class Enum(Spec):
    """One of fixed values (compared with ``==``; a bool never equals an int here)."""

    values: tuple[Any, ...]

    def problems(self, value: Any, path: str) -> list[str]:
        ok = any(value == v and type(value) is type(v) for v in self.values)
        return [] if ok else [f"{_name(path)} must be one of {', '.join(map(repr, self.values))}, got {_shown(value)}"]


@dataclass(frozen=True)
class Opt(Spec):
    """``null`` or the inner spec."""

    inner: Spec

    def problems(self, value: Any, path: str) -> list[str]:
        return [] if value is None else self.inner.problems(value, path)


@dataclass(frozen=True)
class List(Spec):
    """A JSON array whose every item matches ``item``; at least ``min_len`` of them."""

    item: Spec = ANY
    min_len: int = 0

    def problems(self, value: Any, path: str) -> list[str]:
        if not isinstance(value, list):
            return [f"{_name(path)} must be a list, got {_shown(value)}"]
        if len(value) < self.min_len:
            return [f"{_name(path)} must hold at least {self.min_len} item(s), got {len(value)}"]
        out: list[str] = []
        for i, v in enumerate(value):
            out += self.item.problems(v, _at(path, i))
            if len(out) > _MAX_LISTED:
                break
        return out


@dataclass(frozen=True)
class Map(Spec):
    """A JSON object used as a mapping: every key matches ``key`` (a :class:`Str`), every value ``value``."""

    value: Spec = ANY
    key: Str = Str()

    def problems(self, value: Any, path: str) -> list[str]:
        if not isinstance(value, dict):
            return [f"{_name(path)} must be an object, got {_shown(value)}"]
        out: list[str] = []
        for k, v in value.items():
            out += [f"{_name(path)} key {_shown(k)}: must be {self.key.what}"] if self.key.problems(k, "") else []
            out += self.value.problems(v, _at(path, k))
            if len(out) > _MAX_LISTED:
                break
        return out


@dataclass(frozen=True)
class Obj(Spec):
    """A JSON object with ``required`` fields and ``optional`` ones (checked when present); others are ignored."""

    required: Mapping[str, Spec] = field(default_factory=dict)
    optional: Mapping[str, Spec] = field(default_factory=dict)

    def problems(self, value: Any, path: str) -> list[str]:
        if not isinstance(value, dict):
            return [f"{_name(path)} must be an object, got {_shown(value)}"]
        out = [f"{_at(path, k)} is missing" for k in self.required if k not in value]
        for k, spec in (*self.required.items(), *self.optional.items()):
            if k in value:
                out += spec.problems(value[k], _at(path, k))
        return out


def problems_of(value: Any, spec: Spec) -> list[str]:
    """What is wrong with ``value`` against ``spec`` (empty when nothing is)."""
    return spec.problems(value, "")


def check(value: Any, spec: Spec, where: str, error: type[DatakitError] = ConfigError) -> Any:
    """``value`` if it matches ``spec``; else raise ``error`` with one line naming ``where`` and each bad field.

    Args:
        value: a parsed run file (or a part of one).
        spec: what it must be.
        where: the file (``RUN/summary.json``), or the file and line (``RUN/metrics.jsonl:12``).
        error: the error class raised.
    """
    found = problems_of(value, spec)
    if found:
        more = f"; … and {len(found) - _MAX_LISTED} more" if len(found) > _MAX_LISTED else ""
        raise error(f"{where}: " + "; ".join(found[:_MAX_LISTED]) + more + " (damaged or edited? rerun the step "
                    "that writes it)")
    return value


def read_record(path: Path | str, what: str, spec: Spec = ANY, error: type[DatakitError] = ConfigError,
                limits: Limits = DEFAULT_LIMITS) -> Any:
    """Read one JSON run file within ``limits`` and check it against ``spec``.

    Args:
        path: the file.
        what: what it is, for the message (``"the run's summary"``).
        spec: the fields the reader relies on.
        error: the error class for a damaged file.
        limits: size and nesting bounds.

    Raises:
        InputNotFoundError: the file is missing.
        error: not a regular file (a FIFO, a folder), too large, torn, not JSON, too deep, NaN inside, or a field
            that does not match ``spec`` (the message names the file and the field).
    """
    doc = read_json(Path(path), what, error=error, limits=limits)
    return check(doc, spec, str(path), error)


def read_lines(path: Path | str, what: str, spec: Spec = ANY, error: type[DatakitError] = ConfigError,
               limits: Limits = DEFAULT_LIMITS, torn_tail: bool = True) -> list[tuple[int, Any]]:
    """Read a JSON Lines run file: ``(line number, value)`` of every non-blank line, each checked against ``spec``.

    The file may be as large as ``limits.max_member_bytes``, each line as ``limits.max_json_bytes``.

    Args:
        path: the file.
        what: what it is, for the message.
        spec: what every line must be.
        error: the error class for a damaged file.
        limits: the bounds.
        torn_tail: a last line without its newline that does not parse is what a writer killed mid-line
            leaves: skip it (any other bad line is an error).

    Raises:
        InputNotFoundError: the file is missing.
        error: not a regular file, too large, not UTF-8, or a line that is not JSON, too deep, holds NaN or
            does not match ``spec`` (``FILE:LINE: …``).
    """
    from datakit.errors import InputNotFoundError

    path = Path(path)
    try:
        data = read_bytes_limited(path, limits.max_member_bytes, str(path), "max_member_bytes")
    except FileNotFoundError as e:
        raise InputNotFoundError(f"{path}: missing ({what})") from e
    except LimitExceeded as e:
        raise error(f"{e} ({what})") from e
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror or e})") from e
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text ({what}; {e})") from e
    lines = text.split("\n")
    last = len(lines) - 1                      # the piece after the final newline ("" when the file ends in one)
    out: list[tuple[int, Any]] = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            value = parse_json(line, where, limits, loads=loads_finite)
        except JSONDecodeProblem as e:
            if torn_tail and n - 1 == last:
                break
            raise error(f"{e} ({what}); damaged or edited? rerun the step that writes it") from e
        out.append((n, check(value, spec, where, error)))
    return out


def inside(folder: Path | str, name: Any, where: str, error: type[DatakitError] = ConfigError,
           spec: Spec | None = None) -> Path:
    """``folder / name`` for a relative path held in a run file, refused unless it stays inside ``folder``.

    Args:
        folder: the folder the run file's paths are relative to (its own folder, or a named sub-folder).
        name: the value found in the file.
        where: the file and field, for the message (``GRID/grid.json runs[2].dir``).
        error: the error class raised.
        spec: what the value must also match (e.g. :data:`NAME` for a plain name, no ``/``).

    Raises:
        error: not a string, empty, absolute, with a ``..``, ``.`` or empty part, a backslash or NUL, or
            leading outside ``folder`` once links are followed.
    """
    folder = Path(folder)
    bad = f"{where}: {_shown(name)} is not a path inside {folder}"
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name:
        raise error(f"{bad} (expected a relative path); paths in a run file are data, never orders")
    parts = name.split("/")
    if PurePosixPath(name).is_absolute() or any(p in ("", ".", "..") for p in parts):
        raise error(f"{bad}: absolute, or with '..', '.' or an empty part; paths in a run file are data, never "
                    f"orders")
    if spec is not None:
        check(name, spec, where, error)
    target = folder.joinpath(*parts)
    real, base = target.resolve(strict=False), folder.resolve(strict=False)
    if real != base and base not in real.parents:
        raise error(f"{bad}: it leads to {real} through a symbolic link; paths in a run file are data, never orders")
    return target
