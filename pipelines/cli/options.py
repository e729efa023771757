"""Choices several stage commands share, defined once (typer shows them as the option's choices)."""

from __future__ import annotations

from enum import Enum

__all__ = ["Device", "Which"]


class Device(str, Enum):
    """Where the networks run: auto (CUDA if present), cpu or cuda."""

    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Which(str, Enum):
    """A run's checkpoint: the best by validation loss, or the latest."""

    best = "best"
    latest = "latest"
