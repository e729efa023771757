"""The cache's Ray scenarios (run inside the session's Ray cluster by tests/raysession.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def cache_scenarios(tmp: Path) -> dict[str, Any]:
    return {}
