"""Options the network commands share, defined once: ``--device`` and ``--which`` (enums typer shows as the
option's choices), with one help text and one default each (``--device auto`` everywhere)."""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer

__all__ = ["Device", "Which", "VectorDtype", "DeviceOpt", "WhichOpt"]


class Device(str, Enum):
    """Where the networks run: auto (CUDA if present), cpu or cuda."""

    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Which(str, Enum):
    """A run's checkpoint: the best by validation loss, or the latest."""

    best = "best"
    latest = "latest"


class VectorDtype(str, Enum):
    """Storage dtype of an embedding cache's vectors."""

    fp16 = "fp16"
    fp32 = "fp32"


DeviceOpt = Annotated[Device, typer.Option("--device", help="Where the networks run: auto (CUDA when torch sees "
                                                            "a GPU), cpu or cuda.")]
WhichOpt = Annotated[Which, typer.Option("--which", help="Checkpoint of the run: best (lowest validation loss) "
                                                         "or latest.")]
