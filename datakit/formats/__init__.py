"""Readers of raw-log layouts; each yields the same normalised frame records."""

from __future__ import annotations

from importlib import import_module

from datakit.errors import ConfigError
from datakit.formats.base import Detection, ImageRef, RawEpisode, RawFrame, Reader

__all__ = ["Detection", "ImageRef", "RawEpisode", "RawFrame", "Reader", "READERS", "get_reader"]

# Format name → "module:class" of its Reader, imported on first use (readers pull in their own
# dependencies). A new raw layout registers here and every stage can read it by name.
READERS: dict[str, str] = {
    "native": "datakit.formats.native:NativeReader",
    "collector": "datakit.formats.collector:CollectorReader",
    "transfuser": "datakit.formats.transfuser:TransfuserReader",
}
# Auto-detection over READERS (which format a root is, and why): datakit.formats.detect.detect_format.


def get_reader(name: str) -> Reader:
    """A fresh reader of the named raw format.

    Raises:
        ConfigError: no reader is registered under that name.
    """
    target = READERS.get(name)
    if target is None:
        raise ConfigError(f"format must be one of {', '.join(sorted(READERS))}, got {name!r}")
    module, _, cls = target.partition(":")
    return getattr(import_module(module), cls)()
