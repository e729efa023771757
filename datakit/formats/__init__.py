"""Readers of raw-log layouts; each yields the same normalised frame records."""

from datakit.formats.base import Detection, ImageRef, RawEpisode, RawFrame, Reader

__all__ = ["Detection", "ImageRef", "RawEpisode", "RawFrame", "Reader"]
