"""The embedding cache on disk: its layout, the manifest, and the memory-mapped reader that plugs into the Loader.

Layout (``docs/embedding-cache.md``)::

    DATASET/cache/<name>-<base_key[:16]>/      (or any directory outside the dataset)
      cache.json                   marker, written first: name, base key, components but the shards, fields, dtype
      train-000000.<field>.npy     (N, D) float16|float32, rows in the shard's sample order, one file per field
      train-000000.keys.json       the shard's sample keys, its sha256, each field file's bytes + sha256
      manifest.json                written last: the cache key, every component, every file's rows/bytes/sha256

Writing is :mod:`datakit.vectors.writer`, finding the cache a reader needs :mod:`datakit.vectors.lookup`.
:class:`VectorStore` opens a cache only when its key equals the one recomputed from the expected components,
else it refuses with
:class:`StaleCacheError` naming what changed (no option turns this off); it re-hashes every listed file against
the manifest's sha256 as it opens (issue 20 §2: vectors swapped between shards, flipped bytes or another
network's vectors copied over a field are refused, naming the file — measured in ``bench/cache.py``,
``open_verify_share_of_epoch``), and every path the manifest holds must be the file name datakit gives that
shard and field (:func:`datakit.runfiles.inside`). It serves each vector
field as a :class:`VectorField`: a ``SideData`` for the loader (``get(keys) -> (len(keys), D)``,
one vectorised gather per batch over memory-mapped files opened lazily). :mod:`datakit.vectors.compare`
checks cached against recomputed vectors (``--verify N``).
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import re
import stat
import sys
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from datakit.errors import CacheCorruptError, ConfigError, InputNotFoundError, MissingKeyError, StaleCacheError
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, read_bytes_limited
from datakit.runfiles import ANY, Enum, Int, List, Map, Obj, Opt, Spec, Str, check, inside, read_record
from datakit.safejson import JSONDecodeProblem, parse_json
from datakit.vectors.key import VECTOR_DTYPES, base_key, cache_key, describe_changes

__all__ = ["BoundVectors",
    "CACHE_FORMAT_NAME",
    "CACHE_DIR",
    "MARKER_FILE",
    "MANIFEST_FILE",
    "KEYS_SUFFIX",
    "default_cache_dir",
    "shard_stem",
    "read_manifest",
    "MANIFEST",
    "KEYS_RECORD",
    "field_file",
    "keys_file",
    "VectorStore",
    "VectorField",
]

CACHE_FORMAT_NAME = "datakit-vector-cache"
CACHE_DIR = "cache"                  # DATASET/cache/ holds the dataset's caches (inside it, by design)
MARKER_FILE = "cache.json"
MANIFEST_FILE = "manifest.json"
KEYS_SUFFIX = ".keys.json"
NAME_RE = re.compile(r"[A-Za-z0-9_-]+")        # cache names and shard stems (no dots)
FIELD_RE = re.compile(r"[A-Za-z0-9_]+")        # field names
_RECOMPUTE = "; recompute it (datakit cache-embeddings)"
# Python ≥ 3.13 can map a file without keeping a descriptor open; before, each map holds one.
_NO_FD: dict[str, Any] = {"trackfd": False} if sys.version_info >= (3, 13) else {}


_SHA256 = Str(re.compile(r"[0-9a-f]{64}"), what="a sha256 (64 hex digits)")
_FILE_NAME = Str(re.compile(r"[A-Za-z0-9_-]+\.(keys\.json|[A-Za-z0-9_]+\.npy)"),
                 what="a cache file name (<shard>.keys.json or <shard>.<field>.npy)")
_FIELDS = Map(Int(1), key=Str(FIELD_RE, what="a field name (letters, digits, '_')"))
#: What the readers of ``manifest.json`` rely on (``datakit.runfiles``); paths are checked again where followed.
MANIFEST = Obj({"format": Enum((CACHE_FORMAT_NAME,)), "key": Str(nonempty=True),
                "components": Obj({"shards": Map(Str())}), "name": Str(NAME_RE, what="a cache name"),
                "dtype": Enum(tuple(VECTOR_DTYPES)), "fields": _FIELDS,
                "files": List(Obj({"file": _FILE_NAME, "shard": Str(nonempty=True),
                                   "field": Opt(Str(FIELD_RE, what="a field name")), "rows": Int(0), "bytes": Int(0),
                                   "sha256": _SHA256}))},
               {"info": Obj(optional={"run": Str(), "which": Str(), "model": Str()}), "rows": Int(0),
                "base_key": Str()})
#: A shard's ``.keys.json`` record (what the writer reuses a shard by).
KEYS_RECORD = Obj({"shard": Str(nonempty=True), "shard_sha256": Str(), "base_key": Str(), "dtype": Str(),
                   "rows": Int(0), "fields": Map(Obj({"file": _FILE_NAME, "dim": Int(1), "bytes": Int(0),
                                                      "sha256": _SHA256}), key=Str(FIELD_RE)),
                   "keys": List(Str())})


def read_json(path: Path, what: str, spec: Spec = ANY) -> Any:
    """A cache JSON file (:func:`datakit.runfiles.read_record`: bounded, checked against ``spec``); damage is a
    CacheCorruptError naming the file and field."""
    return read_record(path, f"the {what}", spec, error=CacheCorruptError)


def keys_file(shard: str) -> str:
    """The name of a shard's keys record: ``shards/train-000003.tar`` → ``train-000003.keys.json``."""
    return f"{shard_stem(shard)}{KEYS_SUFFIX}"


def field_file(shard: str, field: str) -> str:
    """The name of a shard's vectors of one field: ``train-000003.latent_t.npy``."""
    return f"{shard_stem(shard)}.{field}.npy"


def default_cache_dir(dataset: Path, name: str, components: Mapping[str, Any]) -> Path:
    """``DATASET/cache/<name>-<base_key[:16]>``: one directory per network, weights, preprocessing, window, dtype.

    The shards are left out of the directory name (not out of the key), so a rerun after more
    episodes were ingested writes into the same directory and computes only the new shards.
    """
    if not NAME_RE.fullmatch(name):
        raise ConfigError(f"cache name {name!r}: use letters, digits, '_' and '-' only")
    return Path(dataset) / CACHE_DIR / f"{name}-{base_key(components)[:16]}"


def shard_stem(shard: str) -> str:
    """The file stem of a shard's cache files: ``shards/train-000003.tar`` → ``train-000003``."""
    return Path(shard).name.removesuffix(".tar")


def read_manifest(cache_dir: Path) -> dict[str, Any]:
    """Read a cache's ``manifest.json`` and check that its key is the key of its own components.

    Raises:
        InputNotFoundError: no such directory, or no manifest (caching did not finish).
        CacheCorruptError: the manifest is unreadable, not a cache manifest, or was edited.
    """
    cache_dir = Path(cache_dir)
    path = cache_dir / MANIFEST_FILE
    try:
        m = read_json(path, "cache manifest")
    except FileNotFoundError:
        what = ("caching did not finish (killed or still running); rerun it to complete the cache"
                if cache_dir.is_dir() else "no such cache directory")
        raise InputNotFoundError(f"{path}: no manifest, {what}") from None
    if not isinstance(m, dict) or m.get("format") != CACHE_FORMAT_NAME or "components" not in m:
        raise CacheCorruptError(f"{path}: not a datakit vector-cache manifest (format "
                                f"{m.get('format') if isinstance(m, dict) else None!r})")
    check(m, MANIFEST, str(path), CacheCorruptError)
    try:
        own = cache_key(m["components"])
    except ConfigError as e:
        raise CacheCorruptError(f"{path}: malformed components ({e})") from e
    if own != m.get("key"):
        raise CacheCorruptError(f"{path}: key {str(m.get('key'))[:16]}… is not the key of its own components "
                                f"({own[:16]}…); the manifest was edited{_RECOMPUTE}")
    return m


# ---- reading -------------------------------------------------------------------------------------

def _as_bytes(keys: Sequence[str]) -> np.ndarray:
    try:
        return np.array(keys, dtype=np.bytes_)
    except UnicodeEncodeError:                      # non-ASCII episode ids: UTF-8 bytes sort the same
        return np.array([k.encode() for k in keys], dtype=np.bytes_)


@dataclass
class _Gather:
    """Where one batch's keys are.

    ``order`` groups them by file, ``rows`` in that order, ``(file, start, end)`` runs.
    """

    keys: list[str]
    order: np.ndarray
    rows: np.ndarray
    runs: list[tuple[int, int, int]]


class _KeyIndex:
    """Sample key → (file number, row) for the shards of a cache: sorted key bytes, file numbers, rows.

    Caches over the same shards (the ``mpn`` and ``dpn`` caches of one dataset) hold the same keys in
    the same files, so their stores share one index (:data:`_INDEXES`), and with it the lookup of
    the batch the loader asks each of them for in turn.
    """

    def __init__(self, parts: list[np.ndarray], shapes: list[int]) -> None:
        raw = np.concatenate(parts) if parts else np.zeros(0, "S1")   # (M,) every file's keys, file order
        order = np.argsort(raw, kind="stable")
        self.keys = raw[order]
        self.file = np.repeat(np.arange(len(shapes), dtype=np.int32), shapes)[order]
        self.row = np.concatenate([np.arange(n, dtype=np.int64) for n in shapes] or [np.zeros(0, np.int64)])[order]
        self._last: _Gather | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_last": None}

    def locate(self, keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(found, file, row)`` of each key; ``file``/``row`` are meaningless where not found."""
        q = _as_bytes(keys)                                          # (n,)
        if not len(self.keys):
            z = np.zeros(len(q), np.int64)
            return np.zeros(len(q), bool), z, z
        pos = np.minimum(np.searchsorted(self.keys, q), len(self.keys) - 1)
        return self.keys[pos] == q, self.file[pos], self.row[pos]

    def gather_plan(self, keys: Sequence[str]) -> _Gather | int:
        """The batch's keys grouped by file, kept for the next call with equal keys; or the position of
        the first key not found."""
        keys = keys if isinstance(keys, list) else list(keys)
        last = self._last
        if last is not None and last.keys == keys:
            return last
        found, files, rows = self.locate(keys)
        if not found.all():
            return int(np.flatnonzero(~found)[0])
        order = np.argsort(files, kind="stable")                     # (n,) keys grouped by file
        fs = files[order]
        cuts = (np.flatnonzero(fs[1:] != fs[:-1]) + 1).tolist()
        starts, ends = [0, *cuts], [*cuts, len(keys)]
        runs = list(zip(fs[starts].tolist() if len(keys) else [], starts, ends))
        self._last = _Gather(list(keys), order, rows[order], runs)
        return self._last


# Indexes of the stores open in this process, by a digest of their keys in file order.
_INDEXES: "weakref.WeakValueDictionary[str, _KeyIndex]" = weakref.WeakValueDictionary()


def _shared_index(parts: list[np.ndarray], shapes: list[int]) -> _KeyIndex:
    """The index of these keys (per file, in file order): one already open in this process, or a new one."""
    h = hashlib.sha256(json.dumps(shapes).encode())
    for p in parts:
        h.update(p.dtype.str.encode())
        h.update(p.tobytes())
    index = _INDEXES.get(h.hexdigest())
    if index is None:
        index = _INDEXES[h.hexdigest()] = _KeyIndex(parts, shapes)
    return index


def _check_listed(path: Path, listed: Mapping[str, Any]) -> None:
    """A file the manifest lists: a regular file of the listed size whose sha256 is the listed one (read whole:
    the vectors a reader is about to use are the vectors that were cached, not a copy of another shard's)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise CacheCorruptError(f"{path}: missing (listed in {MANIFEST_FILE} with {listed['rows']} rows)"
                                f"{_RECOMPUTE}") from None
    except OSError as e:
        raise CacheCorruptError(f"{path}: unreadable ({e.strerror or e}){_RECOMPUTE}") from e
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CacheCorruptError(f"{path}: not a regular file (a FIFO, device or folder); delete it{_RECOMPUTE}")
        if st.st_size != listed["bytes"]:
            what = "truncated" if st.st_size < listed["bytes"] else "longer than listed"
            raise CacheCorruptError(f"{path}: {what}: {st.st_size} of {listed['bytes']} bytes (listed in "
                                    f"{MANIFEST_FILE}){_RECOMPUTE}")
        digest = hashlib.file_digest(f, "sha256").hexdigest()
    if digest != listed["sha256"]:
        raise CacheCorruptError(f"{path}: sha256 {digest[:16]}… differs from {MANIFEST_FILE} "
                                f"({listed['sha256'][:16]}…): changed after caching (flipped bytes, another "
                                f"shard's or network's vectors); delete it and rerun datakit cache-embeddings, "
                                f"which recomputes that shard")


def _npy_offset(path: Path, shape: tuple[int, int], dtype: np.dtype) -> int:
    """Byte offset of the data of a ``.npy`` file whose header must say C-order ``dtype`` of ``shape``."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        found, fortran, found_dtype = read(f)
        offset = f.tell()
        size = os.fstat(f.fileno()).st_size
    if found != shape or fortran or found_dtype != dtype:
        raise ValueError(f"holds {found_dtype} {found}{' (Fortran order)' if fortran else ''}, the manifest lists "
                         f"{dtype} {shape}")
    if size != offset + shape[0] * shape[1] * dtype.itemsize:
        raise ValueError(f"{size} bytes, its header says {offset + shape[0] * shape[1] * dtype.itemsize}")
    return offset


class VectorStore:
    """A cache opened for reading: key → (file, row) index, files memory-mapped on first use.

    Opening reads the manifest and every small ``.keys.json`` (checking their sha256), ``stat``s
    every field file and refuses a stale, foreign or damaged cache; the vectors themselves are not
    read. The index is three arrays (sorted keys as bytes, file number, row: ~key length + 8 bytes
    per sample), so forked loader workers share it without copying; pickling (spawned workers)
    drops the open maps, which are reopened lazily (~10 µs each), at most ``max_open`` at a time
    (the oldest dropped first; before Python 3.13 each map holds a file descriptor).

    Args:
        cache_dir: the cache directory.
        expected: the key components recomputed for this read (checkpoint, preprocessing, window,
            dtype, format version, the dataset's shards).
        max_open: most files kept mapped at once.

    Raises:
        InputNotFoundError: no cache there, or caching did not finish.
        StaleCacheError: the cache's key differs from the expected one; the message names each changed component.
        CacheCorruptError: a listed file is missing, truncated, or differs from the manifest.
    """

    def __init__(self, cache_dir: Path, expected: Mapping[str, Any], max_open: int = 256) -> None:
        self.cache_dir, self.max_open = Path(cache_dir), max_open
        m = read_manifest(self.cache_dir)
        key = cache_key(expected)
        if m["key"] != key:
            changes = describe_changes(m["components"], expected) or ["cache key differs"]
            raise StaleCacheError(f"{self.cache_dir}: stale cache: {'; '.join(changes)}{_RECOMPUTE}")
        self.manifest, self.key = m, key
        self.name: str = m["name"]
        self.dtype = VECTOR_DTYPES[m["dtype"]]
        self.fields: dict[str, int] = dict(m["fields"])
        self._files: list[dict[str, Path]] = []       # file number → {field: path}
        self._shapes: list[int] = []                  # file number → rows
        self._build_index(m)
        self._offsets: dict[tuple[int, str], int] = {}   # (file, field) → data offset, from a checked header
        self._maps: dict[tuple[int, str], np.ndarray] = {}  # open maps, oldest first

    def _build_index(self, m: Mapping[str, Any]) -> None:
        by_shard: dict[str, dict[str | None, Mapping[str, Any]]] = {}
        where = self.cache_dir / MANIFEST_FILE
        for i, f in enumerate(m["files"]):
            name = keys_file(f["shard"]) if f["field"] is None else field_file(f["shard"], f["field"])
            if f["file"] != name:           # another shard's (or field's) file listed here: a swap
                raise CacheCorruptError(f"{where}: files[{i}] lists {f['file']} for shard {f['shard']}"
                                        f"{'' if f['field'] is None else ' field ' + f['field']}, whose file is "
                                        f"{name} (edited){_RECOMPUTE}")
            path = inside(self.cache_dir, f["file"], f"{where}: files[{i}].file", CacheCorruptError)
            _check_listed(path, f)
            by_shard.setdefault(f["shard"], {})[f["field"]] = f
        parts: list[np.ndarray] = []                 # each file's keys as bytes (not a list of str objects)
        for shard in m["components"]["shards"]:
            entry = by_shard.get(shard, {})
            lacking = [k or "keys" for k in (None, *self.fields) if k not in entry]
            if lacking:
                raise CacheCorruptError(f"{self.cache_dir / MANIFEST_FILE}: lists no {', '.join(lacking)} file "
                                        f"for shard {shard}")
            path = self.cache_dir / entry[None]["file"]
            try:
                data = read_bytes_limited(path, entry[None]["bytes"], str(path), "the size manifest.json lists")
            except (OSError, LimitExceeded) as e:
                raise CacheCorruptError(f"{path}: unreadable keys record ({e}){_RECOMPUTE}") from e
            if hashlib.sha256(data).hexdigest() != entry[None]["sha256"]:
                raise CacheCorruptError(f"{path}: sha256 differs from {MANIFEST_FILE} (edited or damaged)"
                                        f"{_RECOMPUTE}")
            try:
                record = parse_json(data, str(path), DEFAULT_LIMITS)
            except JSONDecodeProblem as e:
                raise CacheCorruptError(f"{e}{_RECOMPUTE}") from e
            shard_keys = check(record, Obj({"keys": List(Str())}), str(path), CacheCorruptError)["keys"]
            if len(shard_keys) != entry[None]["rows"]:
                raise CacheCorruptError(f"{path}: {len(shard_keys)} keys, {MANIFEST_FILE} lists "
                                        f"{entry[None]['rows']} rows")
            self._files.append({f: self.cache_dir / entry[f]["file"] for f in self.fields})
            self._shapes.append(len(shard_keys))
            parts.append(_as_bytes(shard_keys))
        self._index = _shared_index(parts, self._shapes)
        dup = np.flatnonzero(self._index.keys[1:] == self._index.keys[:-1])
        if len(dup):
            raise CacheCorruptError(f"{self.cache_dir}: sample key {self._index.keys[dup[0]].decode()!r} is stored "
                                    f"in more than one shard's file")

    def __getstate__(self) -> dict[str, Any]:
        # never pickle open maps (nor their data): a spawned worker reopens what it reads
        return {**self.__dict__, "_maps": {}}

    def __len__(self) -> int:
        return len(self._index.keys)

    def __contains__(self, key: str) -> bool:
        return bool(self._index.locate([key])[0][0])

    def _open(self, number: int, field: str) -> np.ndarray:
        """Map one file read-only: its ``(rows, D)`` array. Maps beyond ``max_open`` are dropped oldest first."""
        path, rows, dim = self._files[number][field], self._shapes[number], self.fields[field]
        offset = self._offsets.get((number, field))
        try:
            if offset is None:                       # first open in this process tree: check the header
                offset = self._offsets[(number, field)] = _npy_offset(path, (rows, dim), self.dtype)
            fd = os.open(path, os.O_RDONLY)
            try:
                buf = mmap.mmap(fd, 0, prot=mmap.PROT_READ, **_NO_FD)
            finally:
                os.close(fd)                          # the map keeps its own reference to the file
        except (OSError, ValueError) as e:
            raise CacheCorruptError(f"{path}: unreadable vector file ({e}){_RECOMPUTE}") from e
        m = np.frombuffer(buf, self.dtype, count=rows * dim, offset=offset).reshape(rows, dim)   # (N, D)
        while len(self._maps) >= self.max_open:
            del self._maps[next(iter(self._maps))]    # unmapped once no array refers to it
        self._maps[(number, field)] = m
        return m

    def get(self, keys: Sequence[str], field: str, dtype: Any = None) -> np.ndarray:
        """Vectors of ``field`` for ``keys``, in key order: ``(len(keys), D)``.

        One lookup of the keys (shared by the fields and by stores over the same shards), one
        gather per file they touch, one scatter back into key order.

        Args:
            keys: sample keys.
            field: one of :attr:`fields`.
            dtype: cast to this dtype (e.g. ``np.float32``); None keeps the stored one.

        Raises:
            MissingKeyError: naming the first key the cache lacks.
        """
        if field not in self.fields:
            raise ConfigError(f"{self.cache_dir}: no field {field!r}; it holds {', '.join(self.fields)}")
        g = self._index.gather_plan(keys)
        if isinstance(g, int):
            raise MissingKeyError(f"{self.name} cache {self.cache_dir.name}: no vector for sample key "
                                  f"{keys[g]!r} ({len(self)} keys stored)")
        return self._gather(g.order, g.rows, g.runs, field, dtype)

    def _gather(self, order: np.ndarray, rows: np.ndarray, runs: list[tuple[int, int, int]], field: str,
                dtype: Any) -> np.ndarray:
        """Rows grouped by file (``runs``: (file, start, end)) gathered, then scattered back by ``order``."""
        grouped = np.empty((len(rows), self.fields[field]), self.dtype)   # (n, D), rows grouped by file
        maps = self._maps
        for number, start, end in runs:
            m = maps.get((number, field))
            if m is None:
                m = self._open(number, field)
            grouped[start:end] = m[rows[start:end]]
        out = np.empty_like(grouped, dtype=self.dtype if dtype is None else dtype)
        out[order] = grouped                                          # back to the caller's order
        return out

    def side(self, field: str, dtype: Any = None) -> "VectorField":
        """One field as a loader ``SideData``: ``Loader(cfg, side={"mpn_t": store.side("latent_t")})``."""
        if field not in self.fields:
            raise ConfigError(f"{self.cache_dir}: no field {field!r}; it holds {', '.join(self.fields)}")
        return VectorField(self, field, dtype)

    def sample_keys(self, n: int, seed: int = 0) -> list[str]:
        """``n`` distinct keys drawn at random (``default_rng(seed)``), e.g. the samples ``--verify N`` recomputes."""
        pick = np.random.default_rng(seed).choice(len(self), size=min(n, len(self)), replace=False)
        return [k.decode() for k in self._index.keys[np.sort(pick)]]

    def verify_files(self) -> int:
        """Re-hash every listed file against the manifest (opening the store already did); returns the bytes read.

        Raises:
            CacheCorruptError: naming the first file whose sha256 differs.
        """
        total = 0
        for f in self.manifest["files"]:
            _check_listed(self.cache_dir / f["file"], f)
            total += f["bytes"]
        return total

    def close(self) -> None:
        """Drop the open maps (they are reopened on the next read)."""
        self._maps.clear()


@dataclass
class VectorField:
    """One field of a :class:`VectorStore` as a loader ``SideData`` (``datakit.load.side``)."""

    store: VectorStore
    field: str
    dtype: Any = None               # cast on read (e.g. np.float32); None keeps the stored dtype

    def get(self, keys: Sequence[str]) -> np.ndarray:
        """``(len(keys), D)`` vectors in key order; MissingKeyError naming an absent key."""
        return self.store.get(keys, self.field, self.dtype)

    def bind(self, keys: Sequence[str]) -> "BoundVectors":
        """Bound to the frame rows whose sample keys are ``keys`` (``datakit.load.side``): every key is
        located once, so a batch costs one vectorised gather and no key lookup."""
        return BoundVectors(self, keys)


class BoundVectors:
    """A :class:`VectorField` bound to a loader's frame rows: ``take(rows)`` → ``(len(rows), D)``."""

    def __init__(self, field: VectorField, keys: Sequence[str]) -> None:
        self.field, self.keys = field, keys
        found, files, rows = field.store._index.locate(keys)          # (N,) each
        self.found, self.files, self.rows = found, files.astype(np.int32), rows.astype(np.int64)

    def take(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, np.int64)
        ok = self.found[rows]
        if not ok.all():
            store = self.field.store
            raise MissingKeyError(f"{store.name} cache {store.cache_dir.name}: no vector for sample key "
                                  f"{self.keys[int(rows[int(np.argmin(ok))])]!r} ({len(store)} keys stored)")
        files = self.files[rows]
        order = np.argsort(files, kind="stable")                      # (n,) rows grouped by file
        fs = files[order]
        cuts = (np.flatnonzero(fs[1:] != fs[:-1]) + 1).tolist()
        starts, ends = [0, *cuts], [*cuts, len(rows)]
        runs = list(zip(fs[starts].tolist() if len(rows) else [], starts, ends))
        return self.field.store._gather(order, self.rows[rows][order], runs, self.field.field, self.field.dtype)
