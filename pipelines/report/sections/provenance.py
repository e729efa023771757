"""The provenance section: what made the numbers — package version and revision, library versions, every
``config.json`` under DIR with its hash and seeds, dataset fingerprints, cache keys, route-log digest and the
penalty-table version, and the report's own options."""

from __future__ import annotations

import hashlib
import json
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

import datakit
from datakit.errors import DatakitError
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, read_bytes_limited
from datakit.safejson import JSONDecodeProblem, parse_json
from datakit.store.index import INDEX_FILE, load_index
from pipelines.report.config import ReportConfig
from pipelines.report.html import Raw, heading, note, table
from pipelines.report.section import Fragment, Section, find_dirs_with
from pipelines.scoring import EVENTS_FILE, LEADERBOARD_2X, ROUTE_FILE, find_route_dirs

__all__ = ["SECTION", "config_hash", "seeds_of", "source_revision"]

CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
_KEY_FIELDS = ("key", "cache_key", "content_key")          # where an embedding-cache manifest keeps its key
_LIBRARIES = ("numpy", "torch", "matplotlib", "opencv-python-headless", "pyarrow", "webdataset")


def _detect(root: Path) -> Path:
    return root


def config_hash(obj: Any) -> str:
    """sha256 of a JSON value in canonical form (sorted keys, no spaces): equal configs, equal hashes."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
                          .encode()).hexdigest()


def seeds_of(obj: Any, prefix: str = "") -> list[str]:
    """``path=value`` of every field whose name contains ``seed``, at any depth, in key order."""
    out = []
    if isinstance(obj, dict):
        for k in sorted(obj, key=str):
            path = f"{prefix}.{k}" if prefix else str(k)
            if "seed" in str(k).lower() and not isinstance(obj[k], (dict, list)):
                out.append(f"{path}={obj[k]}")
            else:
                out += seeds_of(obj[k], path)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += seeds_of(v, f"{prefix}[{i}]")
    return out


def source_revision() -> str:
    """The git revision of the checkout datakit runs from (``+dirty`` with uncommitted changes), or ``unknown``."""
    repo = Path(datakit.__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return head + ("+dirty" if dirty else "")


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _files(root: Path, name: str) -> list[Path]:
    return [d / name for d in find_dirs_with(root, name, below_match=True)]


def _read(path: Path, limit: int = DEFAULT_LIMITS.max_json_bytes) -> bytes:
    """A file's bytes within ``limit`` (regular files only: a FIFO is refused, not waited on).

    Raises:
        RunFileError: too large, not a regular file, or unreadable (the message names the file).
    """
    from datakit.errors import RunFileError

    try:
        return read_bytes_limited(path, limit, str(path), "max_json_bytes")
    except (OSError, LimitExceeded) as e:
        raise RunFileError(f"{path}: cannot be read for the provenance ({getattr(e, 'strerror', None) or e})") from e


def _parsed(raw: bytes, path: Path) -> Any:
    """The JSON value of ``raw`` (bounded in depth and integers), or None when it is not JSON."""
    try:
        return parse_json(raw, str(path))
    except JSONDecodeProblem:
        return None


def _configs(root: Path, cfg: ReportConfig) -> list[dict[str, Any]]:
    out = []
    for path in _files(root, CONFIG_FILE):
        raw = _read(path)
        obj = _parsed(raw, path)
        if obj is not None:
            out.append({"path": cfg.rel(path), "sha256": config_hash(obj), "seeds": seeds_of(obj), "json": True})
        else:
            out.append({"path": cfg.rel(path), "sha256": hashlib.sha256(raw).hexdigest(), "seeds": [], "json": False})
    return out


def _datasets(root: Path, cfg: ReportConfig) -> list[dict[str, Any]]:
    out = []
    for d in find_dirs_with(root, INDEX_FILE):
        try:
            index = load_index(d)
        except DatakitError as e:
            out.append({"path": cfg.rel(d), "error": cfg.scrub(str(e))})
            continue
        shards = "\n".join(f"{s.get('path')} {s.get('sha256')}" for s in index["shards"])
        out.append({"path": cfg.rel(d), "schema_version": index["schema_version"], "shards": len(index["shards"]),
                    "fingerprint": hashlib.sha256(shards.encode()).hexdigest()})
    return out


def _cache_keys(root: Path, cfg: ReportConfig) -> list[dict[str, Any]]:
    out = []
    for path in _files(root, MANIFEST_FILE):
        raw = _read(path)
        obj = _parsed(raw, path)
        key = next((str(obj[k]) for k in _KEY_FIELDS if isinstance(obj, dict) and k in obj), None)
        out.append({"path": cfg.rel(path), "key": key, "sha256": hashlib.sha256(raw).hexdigest()})
    return out


def _route_logs(root: Path, cfg: ReportConfig) -> dict[str, Any] | None:
    dirs = find_route_dirs(root)
    if not dirs:
        return None
    h = hashlib.sha256()
    for d in dirs:
        for name in (ROUTE_FILE, EVENTS_FILE):
            p = d / name
            data = _read(p, DEFAULT_LIMITS.max_member_bytes) if p.exists() or p.is_symlink() else b""
            h.update(f"{cfg.rel(p)}\0".encode() + data + b"\0")
    return {"route_dirs": len(dirs), "digest": h.hexdigest(), "penalty_table": LEADERBOARD_2X.version}


def _short(h: str | None) -> str:
    return h[:16] if h else "—"


def _rows(items: Iterable[dict[str, Any]], *cols: str) -> list[tuple[Any, ...]]:
    return [tuple(_short(i.get(c)) if c in ("sha256", "fingerprint") else i.get(c, "—") for c in cols) for i in items]


def _render(root: Path, cfg: ReportConfig) -> Fragment:
    software = {"datakit": datakit.__version__, "revision": source_revision(),
                **{lib: _version(lib) for lib in _LIBRARIES}}
    configs, datasets, caches = _configs(root, cfg), _datasets(root, cfg), _cache_keys(root, cfg)
    routes = _route_logs(root, cfg)
    parts = [table(["package", "version"], list(software.items()), caption="software", id="provenance-software"),
             table(["option", "value"], [(k, v) for k, v in cfg.to_dict().items()], caption="report options")]
    parts.append(heading(3, "configs") + (table(
        ["config", "sha256 (canonical JSON)", "seeds"],
        [(c["path"], _short(c["sha256"]) + ("" if c["json"] else " (bytes: not JSON)"), ", ".join(c["seeds"]) or "—")
         for c in configs]) if configs else note("no config.json under DIR")))
    if datasets:
        parts.append(heading(3, "datasets") + table(["dataset", "schema", "shards", "fingerprint (shard sha256s)"],
                                                    _rows(datasets, "path", "schema_version", "shards", "fingerprint")))
    parts.append(heading(3, "cache keys")
                 + (table(["manifest", "key", "sha256"], _rows(caches, "path", "key", "sha256"))
                    if caches else note("no embedding-cache manifest.json under DIR")))
    if routes:
        parts.append(heading(3, "closed loop") + table(
            ["route dirs", "digest of route.json + events.jsonl", "penalty table"],
            [(routes["route_dirs"], _short(routes["digest"]), routes["penalty_table"])]))
    data = {"software": software, "report": cfg.to_dict(), "configs": configs, "datasets": datasets,
            "cache_keys": caches, "route_logs": routes}
    return Fragment(html=Raw("".join(parts)), data=data)


SECTION = Section(name="provenance", title="Provenance", detect=_detect, render=_render, always=True)
