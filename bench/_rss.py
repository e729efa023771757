"""Peak memory of a benchmark subprocess and its children, shared by the bench/ scripts."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import psutil

__all__ = ["peak_rss"]


def peak_rss(cmd: list[str], cwd: Path | None = None, interval_s: float = 0.02) -> int:
    """Run ``cmd`` and return the peak summed RSS (bytes) of it and its children, sampled every ``interval_s``.

    Raises:
        RuntimeError: the command exited non-zero (its stderr is in the message).
    """
    proc = psutil.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=cwd)
    peak = 0
    while proc.poll() is None:
        try:
            tree = [proc, *proc.children(recursive=True)]
            peak = max(peak, sum(p.memory_info().rss for p in tree if p.is_running()))
        except psutil.Error:  # a child exited between listing and reading it
            pass
        time.sleep(interval_s)
    if proc.returncode:
        raise RuntimeError(f"{cmd} failed with exit code {proc.returncode}: {proc.stderr.read().decode()}")
    return peak
