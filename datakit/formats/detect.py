"""Choosing the reader of a raw-log root: the reader registry and format auto-detection.

Every reader judges the root with ``detect(root) -> Detection``; auto-detection picks the single
matching format and says why, or raises :class:`~datakit.errors.FormatDetectionError` listing what
each reader looked for. A folder with ``measurements/`` matches both the native reader and the
TransFuser reader; it is native only when its episodes carry ``episode.json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from datakit.errors import ConfigError, FormatDetectionError, InputNotFoundError
from datakit.formats import READERS, get_reader as _default_reader
from datakit.formats.base import Detection, Reader
from datakit.formats.collector import CollectorConfig
from datakit.formats.native import is_native_majority, outlier_share
from datakit.formats.transfuser import TransfuserConfig
from datakit.limits import Limits
from datakit.schema import EPISODE_FILE

__all__ = ["FORMATS", "AUTO", "ANY_FORMAT", "make_reader", "reader_config", "build_reader", "detect_format",
           "detect_all", "outlier_share"]

AUTO = "auto"
FORMATS: tuple[str, ...] = tuple(READERS)  # native, collector, transfuser (datakit.formats.READERS)
_CONFIG_TYPES: dict[str, type] = {"collector": CollectorConfig, "transfuser": TransfuserConfig}
# Reader options for whichever format is read, when the flag does not say (``--camera`` without a preset):
# merged into the detected reader's options by build_reader.
ANY_FORMAT = "any"
_ANY_OPTIONS = frozenset({"cameras"})


def make_reader(name: str, config: Any = None, limits: Limits | None = None) -> Reader:
    """The reader of one format, with its config.

    Args:
        name: one of :data:`FORMATS`.
        config: that reader's config (``CollectorConfig``, ``TransfuserConfig``); None for defaults.
            The native reader takes none.
        limits: what one input may cost to read (``IngestConfig.limits``); None for the defaults.

    Raises:
        ConfigError: unknown format name, or a config of the wrong type.
    """
    if name not in FORMATS:
        raise ConfigError(f"format must be one of {', '.join((AUTO, *FORMATS))}, got {name!r}")
    cls = type(_default_reader(name))
    if config is None:
        return cls(limits=limits)  # type: ignore[call-arg]
    expected = _CONFIG_TYPES.get(name)
    if expected is None or not isinstance(config, expected):
        want = expected.__name__ if expected else "no config"
        raise ConfigError(f"format {name!r} takes {want}, got {type(config).__name__}")
    return cls(config, limits=limits)  # type: ignore[call-arg]


def reader_config(name: str, options: Mapping[str, Any] | None) -> Any:
    """Build a reader's config from plain options (e.g. ``{"rotate_images": 90}`` for the collector).

    Args:
        name: one of :data:`FORMATS`.
        options: the config's fields by name; None or empty for the defaults.

    Returns:
        The config object, or None for defaults / a reader without options.

    Raises:
        ConfigError: unknown format, an option the reader does not have, or an invalid value.
    """
    if name == ANY_FORMAT:
        unknown = sorted(set(options or {}) - _ANY_OPTIONS)
        if unknown:
            raise ConfigError(f"reader options: {ANY_FORMAT} takes only {', '.join(sorted(_ANY_OPTIONS))}, got "
                              f"{', '.join(unknown)}")
        TransfuserConfig(**(options or {}))          # validates the camera overrides
        return None
    if name not in FORMATS:
        raise ConfigError(f"reader options: format must be one of {', '.join(FORMATS)}, got {name!r}")
    if not options:
        return None
    cls = _CONFIG_TYPES.get(name)
    if cls is None:
        raise ConfigError(f"reader options: format {name!r} takes none, got {', '.join(sorted(options))}")
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(f"reader options: {name} has no option {', '.join(unknown)} "
                          f"(known: {', '.join(sorted(known))})")
    return cls(**options)


def build_reader(name: str, options: Mapping[str, Mapping[str, Any]] | None = None,
                 limits: Limits | None = None) -> Reader:
    """The reader of ``name`` configured from plain options by format (``IngestConfig.reader_options``).

    Args:
        name: the (resolved, not "auto") format.
        options: ``{format: {option: value}}``, e.g. ``{"collector": {"rotate_images": 90}}``.
        limits: ``IngestConfig.limits`` (None: the defaults).

    Raises:
        ConfigError: options given for another format than ``name`` (they would be ignored), or invalid.
    """
    options = dict(options or {})
    shared = options.pop(ANY_FORMAT, None)
    if shared:
        if name not in _CONFIG_TYPES:
            raise ConfigError(f"--camera given, but the input is read as {name}, whose episode.json records its "
                              f"camera mounts: drop --camera")
        options[name] = {**shared, **(options.get(name) or {})}
    others = sorted(f for f, opts in options.items() if opts and f != name)
    if others:
        raise ConfigError(f"reader options for {', '.join(others)} given, but the input is read as {name}: "
                          "drop them or pass the matching --format")
    return make_reader(name, reader_config(name, options.get(name)), limits)


def detect_all(root: Path, configs: Mapping[str, Any] | None = None) -> list[tuple[Reader, Detection]]:
    """Every reader's verdict on ``root``, in :data:`FORMATS` order."""
    configs = configs or {}
    readers = [make_reader(name, configs.get(name)) for name in FORMATS]
    return [(r, r.detect(root)) for r in readers]


def _has_episode_json(root: Path, native: Reader) -> bool:
    return (root / EPISODE_FILE).exists() or any((root / ep / EPISODE_FILE).exists()
                                                  for ep in native.list_episodes(root))


def _native_majority(root: Path, native: Reader) -> tuple[list[str], list[str], str] | None:
    """When ``root``'s episode folders are native but a few lost their ``episode.json`` (so they look like
    TransFuser routes): ``(native ids, outlier ids, why)``; None when the root is genuinely mixed."""
    if (root / EPISODE_FILE).exists():
        return None
    folders = native.list_episodes(root)
    with_meta = [ep for ep in folders if (root / ep / EPISODE_FILE).is_file()]
    outliers = [ep for ep in folders if ep not in with_meta]
    from datakit.formats.transfuser import find_routes

    deeper = [r for r in find_routes(root) if r.parent != root]
    if deeper or not is_native_majority(len(folders), len(with_meta)):
        return None
    shown = ", ".join(outliers[:5]) + (" …" if len(outliers) > 5 else "")
    return with_meta, outliers, (f"{len(outliers)} folder(s) look like transfuser among {len(with_meta)} native "
                                 f"episodes (measurements/ but no {EPISODE_FILE}: {shown}); decided by the majority, "
                                 f"they are quarantined as episodes missing {EPISODE_FILE}")


def detect_format(root: Path, requested: str = AUTO,
                  configs: Mapping[str, Any] | None = None) -> tuple[Reader, Detection]:
    """Pick the reader for a raw-log root.

    Args:
        root: the raw-log folder (``datakit ingest RAW`` / ``datakit inspect RAW``).
        requested: ``"auto"`` or one of :data:`FORMATS` (``--format``).
        configs: optional reader configs by format name, e.g. ``{"collector": CollectorConfig(jump_m=10)}``.

    Returns:
        ``(reader, detection)``; ``detection.reason`` says what was found and, for auto, why this
        format was chosen.

    Raises:
        InputNotFoundError: ``root`` does not exist or is not a folder.
        FormatDetectionError: the requested format does not match, or auto found no format or
            several; the message lists what each reader looked for.
        ConfigError: unknown ``requested`` name.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputNotFoundError(f"{root}: raw-log folder not found (expected a folder of episodes or shards)")
    if requested != AUTO:
        reader = make_reader(requested, (configs or {}).get(requested))
        d = reader.detect(root)
        if not d.matched:
            raise FormatDetectionError(f"{root}: --format {requested} given, but {d.reason}")
        return reader, Detection(d.format, True, f"--format {requested}: {d.reason}")
    verdicts = detect_all(root, configs)
    matched = {d.format: (r, d) for r, d in verdicts if d.matched}
    ruled_out: list[str] = []
    notes = ""
    if "native" in matched and "transfuser" in matched:
        # Both accept measurements/ folders. Route folders (the transfuser match) lack episode.json by
        # definition, so with no episode.json anywhere it is TransFuser; with some it is native if the
        # route-like folders are a few outliers of native episode folders, else mixed.
        native = matched["native"][0]
        if not _has_episode_json(root, native):
            matched.pop("native")
            ruled_out.append("native (its measurements/ folders have no episode.json)")
        elif (majority := _native_majority(root, native)) is not None:
            matched.pop("transfuser")
            notes = "; " + majority[2]
    looked = "; ".join(f"{d.format}: {d.reason}" for _, d in verdicts)
    if not matched:
        raise FormatDetectionError(f"{root}: no episodes found, no raw-log format recognised ({looked}). "
                                   "Pass --format native|collector|transfuser if the layout is known.")
    if len(matched) > 1:
        found = "; ".join(f"{d.format}: {d.reason}" for _, d in matched.values())
        raise FormatDetectionError(f"{root}: several formats match ({found}); the folder is genuinely mixed (more "
                                   f"than {_mixed_hint(root, matched)} folders of the minority format), so "
                                   f"split the folder by format or pass --format")
    (reader, d), = matched.values()
    others = ", ".join(ruled_out + [f"{v.format} (no: {v.reason})" for _, v in verdicts if not v.matched])
    why = f"auto-detected {d.format}: {d.reason}{notes}" + (f"; ruled out {others}" if others else "")
    return reader, Detection(d.format, True, why)



def _mixed_hint(root: Path, matched: Mapping[str, Any]) -> str:
    """For the "genuinely mixed" message: how many minority folders a majority tolerates."""
    native = matched.get("native")
    if native is None:
        return "a tenth of the"
    return f"{outlier_share(len(native[0].list_episodes(root)))} of the {len(native[0].list_episodes(root))}"
