"""Finding the directories under a root that hold a given file: the one search every reader of a study,
a grid or a drive folder makes (run directories, route directories, datasets)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["find_dirs_with", "SKIP_DIRS"]

SKIP_DIRS = frozenset({"shards", "checkpoints", "__pycache__", "node_modules"})   # never searched (nor hidden ones)


def find_dirs_with(root: Path | str, filename: str, max_depth: int = 6, below_match: bool = False) -> list[Path]:
    """Directories at or under ``root`` holding ``filename``, sorted (hidden folders, ``shards/``,
    ``checkpoints/`` not searched; a match's subfolders only when ``below_match``)."""
    root = Path(root)
    found = []
    for here, dirs, files in os.walk(root):
        depth = len(Path(here).relative_to(root).parts)
        if filename in files:
            found.append(Path(here))
            if not below_match:
                dirs[:] = []
                continue
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d not in SKIP_DIRS and depth < max_depth)
    return sorted(found)
