"""The boundary of models/: it imports nothing of datakit or pipelines, and nobody outside uses its private names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
OUTSIDE = ("datakit", "pipelines", "tests", "bench")  # every other folder with Python that may import models


def _imports(path: Path) -> list[tuple[str, str | None]]:
    """(module, imported name or None) for every import in a file; relative imports are resolved to models."""
    found: list[tuple[str, str | None]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:  # a relative import inside a package
                module = ".".join([*path.relative_to(ROOT).parent.parts[: -node.level + 1 or None], module])
            found += [(module, alias.name) for alias in node.names]
    return found


def _private(module: str, name: str | None) -> bool:
    parts = module.split(".") + ([name] if name else [])
    return parts[0] == "models" and any(p.startswith("_") and p != "__init__" for p in parts[1:])


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.py")), ids=lambda p: p.name)
def test_models_import_nothing_of_datakit_or_pipelines(path: Path) -> None:
    bad = [m for m, _ in _imports(path) if m.split(".")[0] in ("datakit", "pipelines")]
    assert bad == [], f"{path.relative_to(ROOT)} imports {bad}"


def test_no_private_name_of_models_is_used_outside_it() -> None:
    offenders = []
    for folder in OUTSIDE:
        for path in sorted((ROOT / folder).rglob("*.py")):
            offenders += [f"{path.relative_to(ROOT)}: {m}{'.' + n if n else ''}"
                          for m, n in _imports(path) if _private(m, n)]
    assert offenders == []


def test_the_checker_sees_private_imports(tmp_path: Path) -> None:
    # the rule above must be able to fail: each form of a private import is caught
    sample = tmp_path / "sample.py"
    sample.write_text("from models._config import check_positive_int\nfrom models import _config\n"
                      "import models._config\nfrom models.dpn import _masked_ce\nfrom models.dpn import DPN\n")
    hits = [(m, n) for m, n in _imports(sample) if _private(m, n)]
    assert hits == [("models._config", "check_positive_int"), ("models", "_config"), ("models._config", None),
                    ("models.dpn", "_masked_ce")]
