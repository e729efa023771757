"""The plan of a partitioned ingest: ``DATASET/.parts/plan.json``, written once, read by every part and the merge.

A plan freezes everything the parts must agree on (``docs/scale-out.md``)::

    {"format": "datakit-ingest-plan", "version": 1,
     "config": {...}, "config_digest": "<sha256>",     the runtime-free IngestConfig, and its digest
     "episodes": [...], "splits": [...],                the episode order; each one's split (null: by its metadata)
     "bytes": [...], "parts": [[start, end], ...],      raw bytes per episode; N contiguous, balanced ranges
     "base": null | {...},                              an append: the dataset it continues
     "datakit": "0.1.0", "platform": {...},
     "digest": "<sha256 of everything above>"}

It is created exclusively (a second ``--plan`` with the same content is a no-op, with other content an
error), so every part of one plan reads the same order and splits wherever it runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from bisect import bisect_left
from pathlib import Path
from typing import Any, Mapping, Sequence

from datakit import __version__
from datakit.errors import ConfigError, InputNotFoundError
from datakit.limits import Limits
from datakit.outputs import fsync_dir, temp_name
from datakit.runfiles import ANY, Int, List, Map, Obj, Opt, Str, read_record

__all__ = ["PARTS_DIR", "PLAN_FILE", "PLAN_FORMAT", "platform_fingerprint", "balanced_ranges", "episode_bytes",
           "make_plan", "write_plan", "load_plan", "canonical_digest", "create_exclusive", "parts_dir"]

PARTS_DIR = ".parts"                 # DATASET/.parts/: the plan and the committed parts
PLAN_FILE = "plan.json"
PLAN_FORMAT = "datakit-ingest-plan"
_PLAN_LIMITS = Limits(max_json_bytes=1 << 30, max_json_depth=16)
_PLAN_SPEC = Obj({"format": Str(), "version": Int(1, 1), "config": Map(ANY), "config_digest": Str(),
                  "episodes": List(Str()), "splits": List(Opt(Str())), "bytes": List(Int(0)),
                  "parts": List(List(Int(0))), "base": ANY, "datakit": Str(), "platform": Map(ANY),
                  "digest": Str()})


def parts_dir(out: Path) -> Path:
    """``DATASET/.parts``."""
    return Path(out) / PARTS_DIR


def canonical_digest(value: Any) -> str:
    """The sha256 of a value's canonical JSON (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":"),
                                     allow_nan=False).encode("utf-8")).hexdigest()


def platform_fingerprint() -> dict[str, Any]:
    """What may change the bytes a part computes from the same input: numpy's version and the CPU
    kernels it dispatches to here, the C library, the architecture (parts from different platforms are
    refused at merge unless ``--allow-mixed-platforms``)."""
    import numpy as np

    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
        dispatch = [k for k in __cpu_dispatch__ if __cpu_features__.get(k)]
    except ImportError:          # another numpy layout: its version stands for it
        dispatch = []
    libc, libc_version = platform.libc_ver()
    return {"numpy": np.__version__, "numpy_dispatch": dispatch, "libc": f"{libc} {libc_version}".strip(),
            "machine": platform.machine()}


def episode_bytes(root: Path, episode: str) -> int:
    """The raw bytes of one episode where the layout gives it a folder (native, TransFuser/LBC); 1 elsewhere
    (a collector shard series: the ranges are then balanced by episode count)."""
    folder = Path(root) / episode
    if not folder.is_dir():
        return 1
    total = 0
    for dirpath, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(dirpath, name)).st_size
            except OSError:
                pass
    return max(total, 1)


def balanced_ranges(sizes: Sequence[int], n: int) -> list[tuple[int, int]]:
    """``n`` contiguous ranges ``[start, end)`` tiling ``range(len(sizes))``, cut where the running total of
    ``sizes`` crosses each ``k/n`` of the whole (some are empty when ``n`` exceeds the episodes)."""
    cumulative, total = [], 0
    for s in sizes:
        total += s
        cumulative.append(total)
    cuts = [0]
    for k in range(1, n):
        cut = bisect_left(cumulative, total * k / n) + 1 if sizes else 0
        cuts.append(min(max(cut, cuts[-1]), len(sizes)))
    cuts.append(len(sizes))
    return [(cuts[k], cuts[k + 1]) for k in range(n)]


def make_plan(config: Mapping[str, Any], episodes: Sequence[str], splits: Sequence[str | None],
              sizes: Sequence[int], parts: int, base: Mapping[str, Any] | None = None,
              ranges: Sequence[tuple[int, int]] | None = None) -> dict[str, Any]:
    """A plan document (its ``digest`` included).

    Args:
        config: ``IngestConfig.to_dict(runtime=False)``.
        episodes: the episode order (an append: the dataset's episodes, then the new ones).
        splits: each episode's split, None where its metadata decides.
        sizes: each episode's raw bytes (:func:`episode_bytes`).
        parts: how many parts.
        base: an append's dataset (``datakit.ingest.partition``), else None.
        ranges: the parts' ranges when the caller fixes them (an append), else balanced by ``sizes``.
    """
    ranges = list(ranges) if ranges is not None else balanced_ranges(list(sizes), parts)
    doc: dict[str, Any] = {"format": PLAN_FORMAT, "version": 1, "config": dict(config),
                           "config_digest": canonical_digest(dict(config)), "episodes": list(episodes),
                           "splits": list(splits), "bytes": list(sizes), "parts": [list(r) for r in ranges],
                           "base": dict(base) if base is not None else None, "datakit": __version__,
                           "platform": platform_fingerprint()}
    doc["digest"] = canonical_digest(doc)
    return json.loads(json.dumps(doc))


def create_exclusive(path: Path, data: bytes) -> bool:
    """Create ``path`` holding ``data`` only if nothing is there (written aside, then hard-linked: the link
    fails when the name exists, so of two writers exactly one creates it). Returns whether this call did."""
    tmp = temp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.link(tmp, path)
    except FileExistsError:
        return False
    finally:
        os.unlink(tmp)
    fsync_dir(path.parent)
    return True


def write_plan(out: Path, plan: Mapping[str, Any]) -> bool:
    """Create ``.parts/plan.json`` exclusively. Returns False when the same plan was there already.

    Raises:
        ConfigError: another plan is there (other options, input or platform); it names what differs.
    """
    folder = parts_dir(out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / PLAN_FILE
    data = (json.dumps(plan, indent=1, allow_nan=False) + "\n").encode("utf-8")
    if create_exclusive(path, data):
        return True
    there = load_plan(out)
    if there["digest"] == plan["digest"]:
        return False
    differs = sorted(k for k in plan if k != "digest" and there.get(k) != plan[k])
    raise ConfigError(f"{path}: another plan is there ({', '.join(differs)} differ{'s' if len(differs) == 1 else ''}); "
                      f"run its parts and merge, or remove {folder} (rm -r) to plan again")


def _first(plan: Mapping[str, Any]) -> int:
    """The first episode the parts hold (an append keeps the dataset's episodes before it)."""
    base = plan.get("base")
    start = base.get("start") if isinstance(base, dict) else 0
    return start if type(start) is int else -1


def _tiles(ranges: Sequence[Sequence[int]], first: int, n: int) -> bool:
    """The ranges are contiguous, in order, from ``first`` to ``n``."""
    at = first
    for r in ranges:
        if len(r) != 2 or r[0] != at or r[1] < r[0]:
            return False
        at = r[1]
    return bool(ranges) and at == n and first >= 0


def load_plan(out: Path) -> dict[str, Any]:
    """Read and check ``.parts/plan.json`` (fields, types, its own digest, ranges inside the order).

    Raises:
        InputNotFoundError: there is no plan (run ``datakit ingest RAW --out DS --plan N`` first).
        ConfigError: the plan is damaged or was edited (named).
    """
    path = parts_dir(out) / PLAN_FILE
    if not path.is_file():
        raise InputNotFoundError(f"{path}: no plan; run `datakit ingest RAW --out {out} --plan N` first")
    plan = read_record(path, "the ingest plan", _PLAN_SPEC, limits=_PLAN_LIMITS)
    body = {k: v for k, v in plan.items() if k != "digest"}
    n = len(plan["episodes"])
    if (plan["format"] != PLAN_FORMAT or canonical_digest(body) != plan["digest"] or len(plan["splits"]) != n
            or len(plan["bytes"]) != n or canonical_digest(plan["config"]) != plan["config_digest"]
            or not _tiles(plan["parts"], _first(plan), n)):
        raise ConfigError(f"{path}: damaged or edited (its digest, ranges or lengths disagree); remove "
                          f"{parts_dir(out)} (rm -r) and plan again")
    return plan
