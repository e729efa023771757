"""The library's log: every stage's warnings and closing line through :mod:`logging`, one decorator for all.

A stage's ``run`` returns a summary; :func:`logs_summary` logs each of its ``warnings`` at WARNING and its
``line()`` at INFO under the stage module's logger (``datakit.ingest.run``, ``pipelines.train.loop``, …), so a
notebook user sees them with ``logging.basicConfig(level=logging.INFO)`` and the command line shows the
warnings as ``warning: …`` lines on stderr (:func:`datakit.cli.common.log_to_stderr`).
"""

from __future__ import annotations

import functools
import logging
from typing import Any, Callable, TypeVar

__all__ = ["logs_summary"]

F = TypeVar("F", bound=Callable[..., Any])


def logs_summary(fn: F) -> F:
    """Wrap a stage's ``run``: log the returned summary's ``warnings`` and ``line()`` (when it has them)."""
    log = logging.getLogger(fn.__module__)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        result = fn(*args, **kwargs)
        for warning in getattr(result, "warnings", None) or ():
            log.warning("%s", warning)
        line = getattr(result, "line", None)
        if callable(line):
            log.info("%s", line())
        return result

    return wrapper  # type: ignore[return-value]
