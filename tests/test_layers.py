"""The import layers of docs/architecture.md, checked on the source; the guard itself is tested on planted violations.

What is checked (docs/architecture.md § Packages and layers says the same):

1. every import is resolved first: relative imports (``from . import x``, ``from ..store import y``) against the
   importing module, ``from pkg import sub`` to the sub-module ``pkg.sub`` when one exists, and
   ``importlib.import_module("literal")`` / ``__import__("literal")`` as imports of that module; imports at any
   depth count (a lazy import inside a function is still an import);
2. ``datakit`` imports nothing of ``models`` or ``pipelines``; ``models`` imports only itself (and torch);
3. inside ``datakit`` and inside ``pipelines`` every import points down the ranks of :data:`RANKS` (a
   sub-package imports its own package and lower ranks, never a sibling of the same rank or a higher one);
4. every sub-package of ``datakit`` and ``pipelines`` has a rank: a new one is refused until it is ranked here;
5. no private name (``_x``) and no private module (``pkg._x``) is taken across sub-packages — inside ``datakit``,
   ``pipelines`` and ``models`` alike — and ``bench/`` takes none from anywhere;
6. no import cycle inside a sub-package (module → module, ``__init__`` included; imports under
   ``if TYPE_CHECKING:`` never run and do not count).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOPS = ("datakit", "models", "pipelines")
#: Rank of each sub-package, bottom up; the top-level modules of a tree (its "ground") are the tree's own name.
RANKS: dict[str, dict[str, int]] = {
    "datakit": {"datakit": 0, "datakit.formats": 1, "datakit.synth": 1, "datakit.store": 2, "datakit.ingest": 3,
                "datakit.load": 3, "datakit.vectors": 3, "datakit.cli": 4},
    "pipelines": {"pipelines": 0, "pipelines.common": 0, "pipelines.scoring": 1, "pipelines.cache": 2,
                  "pipelines.policy": 3, "pipelines.evaluate": 4, "pipelines.drive": 4, "pipelines.train": 4,
                  "pipelines.report": 5, "pipelines.study": 6, "pipelines.cli": 7},
    "models": {"models": 0},
}


# ---- reading the tree ---------------------------------------------------------------------------------

def _modules(top: str) -> dict[str, Path]:
    """Module name → file of every module under ``ROOT/top`` (a package is its ``__init__.py``)."""
    out = {}
    for path in sorted((ROOT / top).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_module(name: str) -> bool:
    base = ROOT.joinpath(*name.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _package(module: str) -> str:
    """The ranked unit a module belongs to: ``datakit.store.shards`` → ``datakit.store``; a top-level module → its
    tree (``datakit.schema`` → ``datakit``); ``models.x`` → ``models``."""
    parts = module.split(".")
    if parts[0] == "models" or len(parts) == 1:
        return parts[0]
    sub = ".".join(parts[:2])
    return sub if _is_module(sub) and (ROOT.joinpath(*parts[:2]) / "__init__.py").is_file() else parts[0]


def _literal_import(node: ast.Call) -> str | None:
    f = node.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
    if name in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant) \
            and isinstance(node.args[0].value, str):
        return node.args[0].value
    return None


def _typing_only(tree: ast.AST) -> set[int]:
    """Line numbers of the imports under ``if TYPE_CHECKING:`` (never run, so never part of a cycle)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            lines |= {n.lineno for stmt in node.body for n in ast.walk(stmt) if isinstance(n, ast.stmt)}
    return lines


def _imports(module: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(resolved module, imported names, line) of every import in a file, at any depth (lazy ones included)."""
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            plain = []
            for a in node.names:
                if _is_module(f"{target}.{a.name}"):
                    found.append((f"{target}.{a.name}", [], node.lineno))    # from pkg import sub: the sub-module
                else:
                    plain.append(a.name)
            if plain or not node.names:
                found.append((target, plain, node.lineno))
        elif isinstance(node, ast.Call):
            literal = _literal_import(node)
            if literal:
                found.append((literal, [], node.lineno))
    return found


# ---- the rules ----------------------------------------------------------------------------------------

def _private(target: str, names: list[str]) -> list[str]:
    return [p for p in [*target.split(".")[1:], *names] if p.startswith("_") and not p.startswith("__")]


def _violations(top: str) -> list[str]:
    bad: list[str] = []
    modules = _modules(top)
    ranks = RANKS.get(top, {})
    for package in sorted({_package(m) for m in modules}):
        if top in RANKS and package not in ranks:
            bad.append(f"{package}: a sub-package without a rank; give it one in tests/test_layers.py RANKS and "
                       f"docs/architecture.md before anything imports it")
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        mine = _package(module)
        typing_only = _typing_only(ast.parse(path.read_text()))
        for target, names, line in _imports(module, path):
            top_target = target.split(".")[0]
            if top_target not in TOPS:
                continue
            where = f"{path.relative_to(ROOT)}:{line}: {module} imports {target}"
            theirs = _package(target)
            private = _private(target, names)
            if top == "bench":
                if private:
                    bad.append(f"{where}: private name(s) {', '.join(private)} taken by a benchmark")
                continue
            if top == "datakit" and top_target != "datakit":
                bad.append(f"{where} (datakit never imports {top_target})")
                continue
            if top == "models" and top_target != "models":
                bad.append(f"{where} (models imports only torch and itself)")
                continue
            if top_target == top and theirs != mine and mine in ranks and theirs in ranks \
                    and ranks[theirs] >= ranks[mine]:
                way = "sideways" if ranks[theirs] == ranks[mine] else "up"
                bad.append(f"{where} (runs {way}: {mine} is rank {ranks[mine]}, {theirs} rank {ranks[theirs]})")
            if private and theirs != mine:
                bad.append(f"{where}: private name(s) {', '.join(private)} taken across packages")
            if theirs == mine and target in graph and target != module and line not in typing_only:
                graph[module].add(target)
    bad += [f"import cycle inside {_package(c[0])}: {' → '.join([*c, c[0]])}" for c in _cycles(graph)]
    return bad


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on.add(start)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                elif nxt in on:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


# ---- the tree as it is ----------------------------------------------------------------------------------

@pytest.mark.parametrize("top", [*TOPS, "bench"])
def test_imports_point_down(top: str) -> None:
    assert _violations(top) == []


def test_every_package_says_what_lives_there() -> None:
    for top in TOPS:
        for init in (ROOT / top).rglob("__init__.py"):
            doc = ast.get_docstring(ast.parse(init.read_text()))
            assert doc and doc.strip(), f"{init.relative_to(ROOT)} needs a one-line docstring saying what lives there"


# ---- the guard on planted violations (one per rule) ------------------------------------------------------

def _plant(tmp_path: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        for parent in path.relative_to(tmp_path).parents:     # every folder is a package
            init = tmp_path / parent / "__init__.py"
            if parent != Path(".") and not init.exists():
                init.write_text('"""x."""\n')


@pytest.fixture
def tree(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A scratch tree with the real ranks' packages; returns a function planting files and checking one tree."""
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    base = {f"{p.replace('.', '/')}/base.py": "X = 1\n" for ranks in RANKS.values() for p in ranks
            if "." in p}
    base.update({"datakit/schema.py": "X = 1\n", "models/net.py": "X = 1\n", "bench/x.py": "X = 1\n"})
    _plant(tmp_path, base)
    for top in (*TOPS, "bench"):
        assert _violations(top) == [], top                 # the scratch tree itself is clean

    def check(top: str, files: dict[str, str]) -> list[str]:
        _plant(tmp_path, files)
        return _violations(top)
    return check


def test_guard_resolves_from_package_import_submodule(tree) -> None:
    found = tree("datakit", {"datakit/store/x.py": "from datakit import load\n"})
    assert len(found) == 1 and "imports datakit.load (runs up" in found[0]


def test_guard_resolves_relative_imports(tree) -> None:
    found = tree("datakit", {"datakit/store/x.py": "from ..load import base\nfrom . import base as b\n"})
    assert len(found) == 1 and "imports datakit.load.base (runs up" in found[0]


def test_guard_reads_import_module_with_a_literal(tree) -> None:
    found = tree("datakit", {"datakit/formats/x.py": "import importlib\nm = importlib.import_module('datakit.store')\n"
                                                      "n = __import__('pipelines.cli')\n"})
    assert len(found) == 2 and "imports datakit.store (runs up" in found[0]
    assert "datakit never imports pipelines" in found[1]


def test_guard_finds_a_cycle_inside_a_package(tree) -> None:
    found = tree("datakit", {"datakit/store/a.py": "def f():\n    from datakit.store import b\n",
                             "datakit/store/b.py": "from datakit.store.a import f\n",
                             "datakit/store/c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                                   "    from datakit.store.d import X\n",
                             "datakit/store/d.py": "from datakit.store.c import TYPE_CHECKING\n"})
    assert found == ["import cycle inside datakit.store: datakit.store.a → datakit.store.b → datakit.store.a"]


def test_guard_ranks_the_pipelines_sub_packages(tree) -> None:
    found = tree("pipelines", {"pipelines/scoring/x.py": "from pipelines.drive.base import X\n",
                               "pipelines/train/y.py": "from pipelines.evaluate import base\n"})
    assert len(found) == 2 and "runs up: pipelines.scoring is rank 1, pipelines.drive rank 4" in found[0]
    assert "runs sideways: pipelines.train is rank 4, pipelines.evaluate rank 4" in found[1]


def test_guard_finds_private_names_across_sub_packages(tree) -> None:
    found = tree("pipelines", {"pipelines/drive/x.py": "from pipelines.common.base import _helper\n"
                                                        "from pipelines.drive.base import _ok\n"})
    assert len(found) == 1 and "private name(s) _helper taken across packages" in found[0]
    found = tree("models", {"models/_config.py": "X = 1\n", "models/y.py": "from models._config import X\n"})
    assert found == []                                     # a private module inside its own package is fine
    found = tree("pipelines", {"pipelines/train/z.py": "from models._config import X\n"})
    assert len(found) == 2 and "pipelines.train.z imports models._config: private name(s) _config taken" in found[1]


def test_guard_refuses_an_unranked_sub_package(tree) -> None:
    found = tree("pipelines", {"pipelines/newthing/x.py": "X = 1\n"})
    assert len(found) == 1 and "pipelines.newthing: a sub-package without a rank" in found[0]


def test_guard_checks_bench_for_private_names(tree) -> None:
    found = tree("bench", {"bench/y.py": "from datakit.synth.base import _encode\nfrom datakit.store import base\n"})
    assert len(found) == 1 and "private name(s) _encode taken by a benchmark" in found[0]


def test_guard_keeps_datakit_and_models_apart(tree) -> None:
    found = tree("datakit", {"datakit/store/m.py": "import models\n"})
    assert len(found) == 1 and "datakit never imports models" in found[0]
    found = tree("models", {"models/d.py": "from datakit.schema import X\n"})
    assert len(found) == 1 and "models imports only torch and itself" in found[0]
