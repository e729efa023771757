"""The import layers of docs/architecture.md, checked on the source: every import points down, none is private.

Layers, bottom up (a module may import its own package and any lower layer, never a sibling or a
higher one): ground (the top-level modules: ``datakit.schema``, ``errors``, ``media``, ``imagesize``, ``limits``,
``safejson``, ``outputs``) → ``datakit.formats``,
``datakit.synth`` → ``datakit.store`` → ``datakit.ingest``, ``datakit.load`` → ``datakit.cli``.
``models`` imports nothing of ``datakit`` or ``pipelines``; ``datakit`` imports nothing of ``models``
or ``pipelines``; nothing in ``datakit`` or ``models`` imports ``pipelines``.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RANK = {"datakit": 0, "datakit.formats": 1, "datakit.synth": 1, "datakit.store": 2, "datakit.ingest": 3,
        "datakit.load": 3, "datakit.cli": 4}


def _package(module: str) -> str:
    """The layer a module belongs to: ``datakit.store.shards`` → ``datakit.store``; ground modules → ``datakit``."""
    parts = module.split(".")
    if parts[0] != "datakit":
        return parts[0]
    return ".".join(parts[:2]) if len(parts) > 1 and ".".join(parts[:2]) in RANK else "datakit"


def _modules(top: str) -> list[tuple[str, Path]]:
    out = []
    for path in sorted((ROOT / top).rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) of every import in a file, at any depth (lazy imports included)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module, [a.name for a in node.names], node.lineno))
    return found


def _violations(top: str) -> list[str]:
    bad = []
    for module, path in _modules(top):
        mine = _package(module)
        for target, names, line in _imports(path):
            top_target = target.split(".")[0]
            if top_target not in ("datakit", "models", "pipelines"):
                continue
            where = f"{path.relative_to(ROOT)}:{line}: {module} imports {target}"
            theirs = _package(target)
            if top == "datakit" and top_target != "datakit":
                bad.append(f"{where} (datakit never imports {top_target})")
            elif top == "models" and top_target != "models":
                bad.append(f"{where} (models imports only torch and itself)")
            elif top == "datakit" and theirs != mine and RANK[theirs] >= RANK[mine]:
                bad.append(f"{where} (runs {'sideways' if RANK[theirs] == RANK[mine] else 'up'}: "
                           f"{mine} is layer {RANK[mine]}, {theirs} layer {RANK[theirs]})")
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and theirs != mine:
                bad.append(f"{where}: private name(s) {', '.join(private)} taken across packages")
    return bad


@pytest.mark.parametrize("top", ["datakit", "models", "pipelines"])
def test_imports_point_down(top: str) -> None:
    assert _violations(top) == []


def test_the_checker_catches_an_upward_import(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a fake tree: a store module importing the loader (up) and the models (out of datakit)
    (tmp_path / "datakit" / "store").mkdir(parents=True)
    (tmp_path / "datakit" / "store" / "x.py").write_text("from datakit.load.loader import Loader\nimport models\n"
                                                         "from datakit.ingest.run import _private\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    found = _violations("datakit")
    assert len(found) == 4, found
    assert any("runs up" in v for v in found) and any("never imports models" in v for v in found)
    assert any("private name(s) _private" in v for v in found)


def test_every_package_says_what_lives_there() -> None:
    for top in ("datakit", "models", "pipelines"):
        for init in (ROOT / top).rglob("__init__.py"):
            doc = ast.get_docstring(ast.parse(init.read_text()))
            assert doc and doc.strip(), f"{init.relative_to(ROOT)} needs a one-line docstring saying what lives there"
