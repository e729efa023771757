"""The repository is lint-clean: ``ruff check`` with the rules of ``[tool.ruff]`` in pyproject.toml."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_check_is_clean() -> None:
    # not a skip: CI installs ruff through `.[test]` (make venv), so a missing ruff is a broken environment
    assert importlib.util.find_spec("ruff") is not None, \
        "ruff is not installed: install the test extra (pip install -e '.[test]', or make venv)"
    result = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", str(ROOT)], cwd=ROOT,
                            capture_output=True, text=True)
    assert result.returncode == 0, f"ruff check found problems (fix them, or `ruff check --fix` the safe ones):\n" \
                                   f"{result.stdout}{result.stderr}"
