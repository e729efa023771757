"""Every error datakit raises on purpose: one module, each subclassing a builtin (and the one check of
unknown keys every config's ``from_dict`` makes, :func:`refuse_unknown_options`).

Messages say what was expected, what was found and where, e.g.
``measurements/000123.json: speed must be finite, got NaN``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

__all__ = [
    "refuse_unknown_options",
    "DatakitError",
    "ConfigError",
    "SchemaError",
    "InputNotFoundError",
    "FormatDetectionError",
    "OutputNotWritableError",
    "StrictModeError",
    "ShardCorruptError",
    "IndexMismatchError",
    "MissingKeyError",
    "LoaderError",
    "WorkerCrashError",
    "StaleCacheError",
    "CacheCorruptError",
    "RouteLogError",
    "NameCollisionError",
    "RunLockedError",
    "CheckpointError",
    "TrainingError",
    "RunFileError",
]


class DatakitError(Exception):
    """Base class: the CLI prints these as one line and exits non-zero."""


class ConfigError(DatakitError, ValueError):
    """A stage config has an invalid option; the message names the option."""


class SchemaError(DatakitError, ValueError):
    """A record does not match its schema; the message lists every problem found."""


class InputNotFoundError(DatakitError, FileNotFoundError):
    """An input path is missing or holds nothing datakit can read."""


class FormatDetectionError(DatakitError, ValueError):
    """No raw-log reader recognised the input; the message lists what was looked for."""


class OutputNotWritableError(DatakitError, PermissionError):
    """The output location cannot be created or written."""


class StrictModeError(DatakitError, RuntimeError):
    """``--strict`` was given and at least one frame or episode was quarantined."""


class ShardCorruptError(DatakitError, IOError):
    """A shard is truncated, unreadable or disagrees with its index entry."""


class IndexMismatchError(DatakitError, ValueError):
    """A dataset's files disagree with its ``index.json`` (counts, sizes, hashes)."""


class MissingKeyError(DatakitError, KeyError):
    """A sample key is absent from a side store (e.g. the embedding cache)."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else ""


class LoaderError(DatakitError, RuntimeError):
    """The loader cannot produce the requested epoch (e.g. too few shards for the workers)."""


class WorkerCrashError(DatakitError, RuntimeError):
    """A worker process died (killed, out of memory); the run can be resumed."""


class StaleCacheError(DatakitError, ValueError):
    """An embedding cache was made from other inputs than expected; the message names each changed component."""


class CacheCorruptError(DatakitError, IOError):
    """An embedding cache file is missing, truncated, or differs from its manifest or record."""


class RouteLogError(DatakitError, ValueError):
    """A closed-loop route log (``route.json``, ``events.jsonl``, ``plan.json``) is malformed or inconsistent;
    the message names the file, the line and every problem found."""


class NameCollisionError(DatakitError, ValueError):
    """Two inputs map to the same episode id (or sample key); the message names both."""


class RunLockedError(DatakitError, RuntimeError):
    """Another run holds the output's lock (e.g. two concurrent ``ingest --resume``); the message names its pid."""


class CheckpointError(DatakitError, ValueError):
    """A checkpoint or run directory is missing, truncated, corrupt, or holds another network or size."""


class RunFileError(DatakitError, ValueError):
    """A file a command wrote for a later one (``grid.json``, ``study.json``, ``drive.json``, ``summary.json``,
    ``eval-*.json``, ``results.json``, …) is torn, wrongly typed, holds NaN, or names a path outside its folder;
    the message names the file and the field."""


class TrainingError(DatakitError, RuntimeError):
    """Training cannot go on (a non-finite loss, a resume that would not continue the same run)."""


def refuse_unknown_options(cls: type, options: Mapping[str, Any], what: str) -> None:
    """Raise :class:`ConfigError` naming every key of ``options`` that is not a field of the dataclass ``cls``.

    Args:
        cls: the config dataclass ``options`` is meant for.
        options: the parsed keys (a saved ``config.json``, a JSON file of the user's).
        what: where they come from, the start of the message (``"train-mpn"``, ``"--agent-config X"``).
    """
    unknown = sorted(set(options) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ConfigError(f"{what}: unknown option(s) {', '.join(unknown)}")
