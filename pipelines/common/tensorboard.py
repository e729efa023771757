"""TensorBoard event files beside ``metrics.jsonl`` (``--tensorboard``): the same records, as scalars.

``metrics.jsonl`` stays the run's record (every later stage and the report read it); the event files are a
view of it for ``tensorboard --logdir runs/``, written through ``torch.utils.tensorboard`` (the
``tensorboard`` extra of datakit: ``pip install 'datakit[tensorboard]'``). Each numeric field of a record
becomes the scalar ``<split>/<field>`` at the record's step (nested fields joined by ``.``; lists such as
per-class IoU and confusion matrices are left to ``metrics.jsonl``).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any, Iterator, Mapping

from datakit.errors import ConfigError

__all__ = ["TensorBoardLog", "require_tensorboard", "scalars"]

_NOT_SCALARS = ("split", "step", "epoch")


def require_tensorboard() -> None:
    """Raise a one-line :class:`ConfigError` when the ``tensorboard`` package is not installed."""
    if importlib.util.find_spec("tensorboard") is None:
        raise ConfigError("--tensorboard: the tensorboard package is not installed; pip install "
                          "'datakit[tensorboard]' (or tensorboard) into this environment")


def scalars(record: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, float]]:
    """``(name, value)`` of every finite number in a ``metrics.jsonl`` record, nested names joined by ``.``."""
    for k, v in record.items():
        if not prefix and k in _NOT_SCALARS:
            continue
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            yield from scalars(v, f"{name}.")
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            yield name, float(v)


class TensorBoardLog:
    """Mirror of :class:`~pipelines.common.rundir.MetricsLog` into TensorBoard event files in ``log_dir``.

    Args:
        log_dir: the run directory (the event files lie beside ``metrics.jsonl``).
        purge_step: on resume, the first step replayed: TensorBoard hides what an earlier, interrupted pass
            logged from there on (as ``MetricsLog.truncate_after`` drops those lines).
    """

    def __init__(self, log_dir: Path, purge_step: int | None = None) -> None:
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step, flush_secs=10)

    def append(self, record: Mapping[str, Any]) -> None:
        """Write one record's scalars."""
        split, step = str(record.get("split", "train")), int(record.get("step", 0))
        for name, value in scalars(record):
            self.writer.add_scalar(f"{split}/{name}", value, step)

    def close(self) -> None:
        """Flush and close the event file."""
        self.writer.close()
