"""Writing the embedding cache: the plan (which shards to compute), per-shard vector files, the manifest.

A caching run (``docs/embedding-cache.md``)::

    writer = VectorWriter(dataset, components, fields={"latent_t": 128, "latent_t1": 128}, name="mpn")
    plan = writer.plan()                       # on every process, before any of them writes
    print(plan.summary())                      # "0 of 12 shards to compute (12 reused)"
    for shard in assign_shards(plan.compute, part, parts):
        writer.write(shard, keys, {"latent_t": lt, "latent_t1": lt1})   # or open_shard(shard).add(...)
    # barrier; then one process:
    writer.write_manifest()

Each shard's ``.npy`` files are written as ``*.partial`` and renamed, then its ``.keys.json``
record (which marks the shard complete), so a killed run leaves no half-written file under its
final name and the rerun continues at shard granularity. Only files a manifest of this cache listed (and the
temporaries of datakit's writers of those names) are ever deleted, in a directory whose ``cache.json`` marks it
as a cache, never through a link (``datakit/outputs.py``); one process writes a cache at a time
(``datakit.outputs.output_lock``, taken by the caching stage).
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from datakit.errors import CacheCorruptError, ConfigError, OutputNotWritableError, SchemaError
from datakit.outputs import LOCK_FILE, check_apart, create_temp, fsync_dir, refuse_foreign, remove_own, temporaries
from datakit.runfiles import problems_of
from datakit.safejson import write_json_atomic
from datakit.store.shards import load_offsets
from datakit.vectors.key import (
    CACHE_FORMAT_VERSION,
    VECTOR_DTYPES,
    base_key,
    cache_key,
    canonical_json,
    check_components,
    describe_changes,
)
from datakit.vectors.store import (
    CACHE_DIR,
    CACHE_FORMAT_NAME,
    FIELD_RE,
    KEYS_RECORD,
    MANIFEST,
    MANIFEST_FILE,
    MARKER_FILE,
    NAME_RE,
    default_cache_dir,
    field_file,
    keys_file,
    read_json,
    shard_stem,
)

__all__ = ["assign_shards", "CachePlan", "ShardVectorWriter", "VectorWriter"]


def assign_shards(shards: Sequence[str], part: int, parts: int) -> list[str]:
    """The shards one of ``parts`` processes computes: every ``parts``-th, from position ``part``.

    Deterministic and disjoint: the parts together take each shard exactly once. For torchrun
    ranks × ``--workers`` use ``part = rank * workers + worker``, ``parts = world_size * workers``.
    Every process must pass the same list: :attr:`CachePlan.compute` of plans made before any
    process writes (plan, then barrier), or :attr:`CachePlan.shards` with the shards not in
    ``compute`` skipped (needs no barrier, balances less well on a partial rerun).
    """
    if not 0 <= part < parts:
        raise ConfigError(f"assign_shards: part must be in 0 … {parts - 1}, got {part}")
    return list(shards[part::parts])


@dataclass(frozen=True)
class CachePlan:
    """What a caching run has to do: which shards need computing and which files are reusable."""

    cache_dir: Path
    shards: tuple[str, ...]          # every shard of the key, in index order
    compute: tuple[str, ...]         # shards without a complete file set for this key (new, changed, unfinished)
    reuse: tuple[str, ...]           # shards whose files match the key
    manifest_current: bool           # manifest.json already lists exactly this key, its files intact by size

    def summary(self) -> str:
        """E.g. ``0 of 12 shards to compute (12 reused)``."""
        return f"{len(self.compute)} of {len(self.shards)} shards to compute ({len(self.reuse)} reused)"


def _size_is(path: Path, size: int) -> bool:
    try:
        return path.stat().st_size == size
    except OSError:
        return False


def _npy_header(dtype: np.dtype, shape: tuple[int, int]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(dtype),
                                               "fortran_order": False, "shape": shape})
    return buf.getvalue()


class ShardVectorWriter:
    """Writes one shard's vector files: rows appended in the shard's sample order, keys checked as they come.

    Each field goes to ``<stem>.<field>.npy.<pid>.partial``: the ``.npy`` header first (the shape is
    fixed by the shard's sample count in its offsets sidecar), then the rows, hashed on the fly.
    :meth:`close` checks that every row arrived, fsyncs, renames, and writes the ``.keys.json``
    record last. Leaving a ``with`` block by an exception (or :meth:`abort`) removes the temporaries;
    leaving it normally closes.
    """

    def __init__(self, owner: "VectorWriter", shard: str) -> None:
        self.owner, self.shard = owner, shard
        self.where = f"{owner.cache_dir.name}/{shard_stem(shard)}"
        self.keys: list[str] = [s["key"] for s in load_offsets(owner.dataset / shard)]   # sidecar order
        self.rows = 0
        self.closed = False
        self.record_path = owner.cache_dir / keys_file(shard)
        self.record_path.unlink(missing_ok=True)     # ours (own name, marked dir): invalidate before replacing
        self._files: dict[str, tuple[Path, Path, Any, Any]] = {}
        for name, dim in owner.fields.items():
            final = owner.cache_dir / field_file(shard, name)
            tmp = create_temp(final)             # <final>.<pid>.partial, created anew: never through a link
            header = _npy_header(owner.dtype, (len(self.keys), dim))
            f = open(tmp, "r+b")
            f.write(header)
            self._files[name] = (final, tmp, f, hashlib.sha256(header))

    def add(self, keys: Sequence[str], vectors: Mapping[str, Any]) -> None:
        """Append rows: ``keys`` continue the shard's sample order; ``vectors[field]`` is ``(len(keys), D)``.

        Raises:
            SchemaError: a key out of order, a field missing or of the wrong shape, or a value not
                finite in the storage dtype (NaN, inf, or beyond ±65504 for fp16).
        """
        n = len(keys)
        expected = self.keys[self.rows:self.rows + n]
        if list(keys) != expected:
            i = next((i for i, (a, b) in enumerate(zip(keys, expected)) if a != b), min(n, len(expected)))
            got = repr(keys[i]) if i < n else "(none)"
            want = repr(expected[i]) if i < len(expected) else "(end of shard)"
            raise SchemaError(f"{self.where}: row {self.rows + i} must be sample {want} (the order of "
                              f"{shard_stem(self.shard)}.offsets.json), got {got}")
        missing = sorted(set(self.owner.fields) - set(vectors))
        if missing:
            raise SchemaError(f"{self.where}: vectors of field(s) {', '.join(missing)} missing")
        arrays = {}
        for name, dim in self.owner.fields.items():
            with np.errstate(over="ignore", invalid="ignore"):
                a = np.ascontiguousarray(vectors[name], dtype=self.owner.dtype)   # (n, D)
            if a.shape != (n, dim):
                raise SchemaError(f"{self.where}: field {name}: expected shape ({n}, {dim}), "
                                  f"got {tuple(np.shape(vectors[name]))}")
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            if len(bad):
                raise SchemaError(f"{self.where}: field {name}: sample {keys[bad[0]]!r} is not finite in "
                                  f"{self.owner.dtype_name} (NaN, inf or out of range; {len(bad)} row(s))")
            arrays[name] = a
        for name, (_, _, f, sha) in self._files.items():   # checked all first: a bad batch writes nothing
            data = arrays[name].data
            f.write(data)
            sha.update(data)
        self.rows += n

    def close(self) -> dict[str, Any]:
        """Finish the shard: check the row count, fsync and rename each field file, write the record last.

        Returns:
            The shard's record (what ``.keys.json`` holds).
        """
        if self.rows != len(self.keys):
            self.abort()
            raise SchemaError(f"{self.where}: {self.rows} of {len(self.keys)} rows written; a shard's file "
                              f"holds every sample of the shard")
        fields = {}
        for name, (final, tmp, f, sha) in self._files.items():
            f.flush()
            if self.owner.fsync:
                os.fsync(f.fileno())
            f.close()
            size = tmp.stat().st_size
            os.replace(tmp, final)
            fields[name] = {"file": final.name, "dim": self.owner.fields[name], "bytes": size,
                            "sha256": sha.hexdigest()}
        record = {"shard": self.shard, "shard_sha256": self.owner.components["shards"][self.shard],
                  "base_key": self.owner.base_key, "dtype": self.owner.dtype_name, "rows": self.rows,
                  "fields": fields, "keys": self.keys}
        write_json_atomic(self.record_path, record, indent=None, nan="refuse", fsync=self.owner.fsync)
        if self.owner.fsync:
            fsync_dir(self.owner.cache_dir)          # make the renames durable
        self.closed = True
        return record

    def abort(self) -> None:
        """Drop the shard being written (removes its temporaries)."""
        for _, tmp, f, _ in self._files.values():
            f.close()
            tmp.unlink(missing_ok=True)
        self.closed = True

    def __enter__(self) -> "ShardVectorWriter":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self.closed:
            self.close()


class VectorWriter:
    """Writes a cache: one file set per input shard, from any process, then one manifest.

    Args:
        dataset: the dataset directory (its offsets sidecars give each shard's keys and order).
        components: the key components (:mod:`datakit.vectors.key`); ``shards`` lists every
            shard to cache, normally ``dataset_shards(load_index(dataset))``.
        fields: the vector fields of each sample and their dimension, e.g. ``{"latent_t": 128}``.
        name: cache name, e.g. ``"mpn"``; the default directory is ``DATASET/cache/<name>-<base_key[:16]>``.
        cache_dir: an explicit directory instead (outside the dataset, or under ``DATASET/cache/``).
        info: recorded in the manifest but not part of the key (e.g. the checkpoint's path).
        fsync: fsync each file before its rename (crash safety; off only for benchmarks and tests).

    Raises:
        ConfigError: malformed components or fields; a cache directory elsewhere inside the dataset.
        OutputNotWritableError: the directory holds another cache, or files datakit did not write.
    """

    def __init__(self, dataset: Path, components: Mapping[str, Any], fields: Mapping[str, int],
                 name: str = "vectors", cache_dir: Path | None = None, info: Mapping[str, Any] | None = None,
                 fsync: bool = True) -> None:
        check_components(components)
        if components["format_version"] != CACHE_FORMAT_VERSION:
            raise ConfigError(f"cache key components: format_version {components['format_version']!r}, this "
                              f"datakit writes {CACHE_FORMAT_VERSION}")
        bad = [f for f, d in fields.items() if not FIELD_RE.fullmatch(f) or type(d) is not int or d <= 0]
        if not fields or bad:
            raise ConfigError(f"fields: expected {{name: dim > 0}}, names of letters, digits and '_', "
                              f"got {dict(fields)!r}")
        stems = [shard_stem(s) for s in components["shards"]]
        clash = sorted({s for s in stems if stems.count(s) > 1 or not NAME_RE.fullmatch(s)})
        if clash:
            raise ConfigError(f"shards: file stems {', '.join(clash)} repeat or are not plain names")
        self.dataset, self.name, self.fsync = Path(dataset), name, fsync
        self.components, self.fields = dict(components), dict(fields)
        self.dtype_name, self.dtype = components["dtype"], VECTOR_DTYPES[components["dtype"]]
        self.key, self.base_key = cache_key(components), base_key(components)
        self.info = dict(info or {})
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(dataset, name, components)
        self._prepare()

    def _marker(self) -> dict[str, Any]:
        return {"format": CACHE_FORMAT_NAME, "format_version": CACHE_FORMAT_VERSION, "name": self.name,
                "base_key": self.base_key, "components": {**self.components, "shards": {}},
                "fields": self.fields, "dtype": self.dtype_name}

    def _prepare(self) -> None:
        """Check where the cache goes, then create it with its marker (or check the marker found)."""
        if (self.dataset / CACHE_DIR).resolve() not in self.cache_dir.resolve().parents:
            check_apart(self.cache_dir, {"the dataset": self.dataset}, option="the cache directory")
        marker = self.cache_dir / MARKER_FILE
        if marker.exists():
            found, mine = read_json(marker, "cache marker"), self._marker()
            same = ("base_key", "fields", "dtype")
            if not isinstance(found, dict) or found.get("format") != CACHE_FORMAT_NAME or canonical_json(
                    {k: found.get(k) for k in same}) != canonical_json({k: mine[k] for k in same}):
                found = found if isinstance(found, dict) else {}
                changes = describe_changes(found.get("components", {}), mine["components"])
                if found.get("fields") != self.fields:
                    changes.append(f"fields {found.get('fields')} → {self.fields}")
                raise OutputNotWritableError(f"{self.cache_dir}: holds another cache ({'; '.join(changes)}); "
                                             f"choose another cache directory")
            return
        if self.cache_dir.is_dir():
            refuse_foreign(self.cache_dir, [p for p in self.cache_dir.iterdir() if p.name != LOCK_FILE],
                           "write a cache there")
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            write_json_atomic(marker, self._marker(), indent=None, nan="refuse", fsync=self.fsync)
        except OSError as e:
            raise OutputNotWritableError(f"{self.cache_dir}: cannot create the cache directory ({e})") from e

    def _record(self, shard: str) -> dict[str, Any] | None:
        """The shard's ``.keys.json`` record if it matches this key and its field files have the recorded sizes."""
        try:
            rec = read_json(self.cache_dir / keys_file(shard), "keys record")
        except (FileNotFoundError, CacheCorruptError):
            return None
        if problems_of(rec, KEYS_RECORD):          # damaged or edited: the shard is recomputed
            return None
        ok = (rec["shard"] == shard and rec["shard_sha256"] == self.components["shards"][shard]
              and rec["base_key"] == self.base_key and rec["dtype"] == self.dtype_name
              and {f: v["dim"] for f, v in rec["fields"].items()} == self.fields
              and all(v["file"] == field_file(shard, f) for f, v in rec["fields"].items())
              and len(rec["keys"]) == rec["rows"])
        if not ok or not all(_size_is(self.cache_dir / v["file"], v["bytes"]) for v in rec["fields"].values()):
            return None
        return rec

    def _manifest(self) -> dict[str, Any] | None:
        """The manifest found here if it is one of this cache (same base key) and undamaged, else None."""
        try:
            m = read_json(self.cache_dir / MANIFEST_FILE, "manifest")
        except (FileNotFoundError, CacheCorruptError):
            return None
        if problems_of(m, MANIFEST) or m.get("base_key") != self.base_key:
            return None
        if any(f["file"] != (keys_file(f["shard"]) if f["field"] is None else field_file(f["shard"], f["field"]))
               for f in m["files"]):
            return None
        return m

    def plan(self) -> CachePlan:
        """Which shards need computing: those without a complete file set for this key.

        A shard the manifest lists with this key costs a ``stat`` per file; any other one a read of
        its small ``.keys.json``. Nothing is hashed (:meth:`write_manifest` does that).
        """
        m = self._manifest() or {}
        listed: dict[str, list[dict[str, Any]]] = {}
        for f in m.get("files", []):
            listed.setdefault(f["shard"], []).append(f)
        was = m.get("components", {}).get("shards", {})
        shards, reuse = tuple(self.components["shards"]), []
        for s in shards:
            vouched = (s in listed and was.get(s) == self.components["shards"][s]
                       and all(_size_is(self.cache_dir / f["file"], f["bytes"]) for f in listed[s]))
            if vouched or self._record(s) is not None:
                reuse.append(s)
        current = m.get("key") == self.key and all(s in listed for s in shards) and len(reuse) == len(shards)
        done = set(reuse)
        return CachePlan(self.cache_dir, shards, tuple(s for s in shards if s not in done), tuple(reuse), current)

    def open_shard(self, shard: str) -> ShardVectorWriter:
        """A writer for one shard's rows, appended in batches (a context manager; ends with ``close()``)."""
        if shard not in self.components["shards"]:
            raise ConfigError(f"{shard}: not among the shards of the cache key")
        return ShardVectorWriter(self, shard)

    def write(self, shard: str, keys: Sequence[str], vectors: Mapping[str, Any]) -> dict[str, Any]:
        """Write one whole shard: ``keys`` in sample order, ``vectors[field]`` ``(N, D)``; returns its record."""
        with self.open_shard(shard) as w:
            w.add(keys, vectors)
            return w.close()

    def write_manifest(self, rehash: bool = False) -> dict[str, Any]:
        """List every shard's files in ``manifest.json`` (written last, atomically); one process, after all shards.

        Every file is re-hashed and must match the record written with it (rows, bytes, sha256). A
        manifest already current (same key, files intact by size) is kept as it is unless
        ``rehash``. Afterwards the directory's leftovers of datakit's own naming — temporaries,
        files of shards no longer in the key — are removed; anything else is left alone.

        Returns:
            The manifest.

        Raises:
            CacheCorruptError: a shard was not (completely) computed, or a file differs from its record.
        """
        plan = self.plan()
        if plan.manifest_current and not rehash:
            return self._manifest()  # type: ignore[return-value]
        before = self._manifest()
        records = {s: self._record(s) for s in plan.shards}
        missing = [shard_stem(s) for s, r in records.items() if r is None]
        if missing:
            raise CacheCorruptError(f"{self.cache_dir}: cannot write {MANIFEST_FILE}: {len(missing)} of "
                                    f"{len(plan.shards)} shard(s) not computed ({', '.join(missing[:3])}"
                                    f"{' …' if len(missing) > 3 else ''}); rerun the caching to finish them")
        files = []
        for shard, rec in records.items():
            assert rec is not None
            keys_path = self.cache_dir / keys_file(shard)
            data = keys_path.read_bytes()
            files.append({"file": keys_path.name, "shard": shard, "field": None, "rows": rec["rows"],
                          "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()})
            for name, f in rec["fields"].items():
                files.append({"file": f["file"], "shard": shard, "field": name, "rows": rec["rows"],
                              **_check_file(self.cache_dir / f["file"], rec["rows"], f)})
        manifest = {"format": CACHE_FORMAT_NAME, "format_version": CACHE_FORMAT_VERSION, "name": self.name,
                    "key": self.key, "base_key": self.base_key, "components": self.components,
                    "dtype": self.dtype_name, "fields": self.fields,
                    "rows": sum(f["rows"] for f in files if f["field"] is None), "info": self.info,
                    "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "files": files}
        write_json_atomic(self.cache_dir / MANIFEST_FILE, manifest, indent=None, nan="refuse", fsync=self.fsync)
        self._remove_unlisted(before, {f["file"] for f in files})
        return manifest

    def _remove_unlisted(self, before: Mapping[str, Any] | None, keep: set[str]) -> None:
        """Delete what the previous manifest listed and this one does not (shards no longer in the key), and the
        temporaries datakit's killed writers left of every listed name; nothing else (issue 20 §1)."""
        listed = {f["file"] for f in (before or {}).get("files", [])}
        for name in sorted(listed - keep):
            remove_own(self.cache_dir / name)
        for name in sorted(listed | keep):
            for tmp in temporaries(self.cache_dir / name):
                remove_own(tmp)


def _check_file(path: Path, rows: int, rec: Mapping[str, Any]) -> dict[str, Any]:
    """Re-hash a field file and check it against its record; returns its bytes and sha256."""
    sha, size = hashlib.sha256(), 0
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape = read(f)[0]
            f.seek(0)
            while chunk := f.read(1 << 20):
                sha.update(chunk)
                size += len(chunk)
    except (OSError, ValueError) as e:
        raise CacheCorruptError(f"{path}: unreadable vector file ({e}); recompute the shard") from e
    if shape != (rows, rec["dim"]) or size != rec["bytes"] or sha.hexdigest() != rec["sha256"]:
        raise CacheCorruptError(f"{path}: differs from the record written with it: shape {shape}, {size} bytes, "
                                f"sha256 {sha.hexdigest()[:16]}…; recorded ({rows}, {rec['dim']}), {rec['bytes']} "
                                f"bytes, {rec['sha256'][:16]}…; recompute the shard")
    return {"bytes": size, "sha256": sha.hexdigest()}
