"""The random-access zarr store of a processed dataset: `datakit export-zarr` and the :class:`ZarrFrames` Dataset.

Layout (zarr format 3, consolidated metadata; ``docs/formats.md``)::

    dataset.zarr/                      root attrs: format, version, dataset_schema_version, source,
                                       episodes [{episode, split, frames}] in dataset order
      episodes/<episode_id>/           attrs: split, frames, members, fields {name: {kind, shape}},
                                       ragged {name: length-array name}, meta (index.json entry)
        keys        (N,) str           sample keys, dataset order
        frame       (N,) int64         frame numbers (gaps where ingest quarantined frames)
        rgb_front   (N, H, W, 3) uint8 decoded RGB, chunks of ``chunk_frames`` frames (also rgb_left …)
        seg_front   (N, H, W) uint8    CARLA tags
        json        (N,) str           the sample's JSON document, verbatim
        measurement.<path>  (N, ...) float64   numeric leaves (NaN: null or absent); bools as int8 (-1 absent)
        targets.<name>      (N, ...)           derived targets, same rules

The export reads the dataset only through ``index.json`` and :class:`datakit.store.shards.ShardFile`.
Numbers are stored as float64 so every value equals the one in the shard's JSON exactly.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from datakit.errors import (
    ConfigError,
    DatakitError,
    IndexMismatchError,
    InputNotFoundError,
    MissingKeyError,
    OutputNotWritableError,
    ShardCorruptError,
)
from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS
from datakit.logs import logs_summary
from datakit.media import decode_image, decode_seg
from datakit.options import Flag, Int, Names, check_options
from datakit.outputs import check_apart
from datakit.schema import DATASET_SCHEMA_VERSION, IMAGE_MEMBERS, JSON_MEMBER, SEG_MEMBER, S, parse_sample_key
from datakit.store.index import load_index, shard_entries
from datakit.store.shards import ShardFile
from datakit.store.verify import check_structure

__all__ = ["ZarrExportConfig", "ZarrExportSummary", "export_zarr", "ZarrFrames", "ZARR_FORMAT_NAME",
           "flatten_numeric"]

ZARR_FORMAT_NAME = "datakit-zarr"
ZARR_LAYOUT_VERSION = 1
EPISODES_GROUP = "episodes"
KEYS, FRAME = "keys", "frame"
_SECTIONS = (S.MEASUREMENT, S.TARGETS)
_BOOL_ABSENT = -1


@contextmanager
def _quiet() -> Iterator[None]:
    """Consolidated metadata is not (yet) in the zarr v3 spec; zarr-python warns on every use."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        yield


@dataclass
class ZarrExportConfig:
    """Options of ``datakit export-zarr``."""

    chunk_frames: int = 8        # frames per image chunk (a training window reads one or two chunks)
    field_chunk: int = 4096      # frames per chunk of the numeric and key arrays
    zstd_level: int = 3          # zstd compression level of every array (1 fast … 22 small)
    splits: tuple[str, ...] = () # splits to export (empty: all)
    overwrite: bool = False      # replace an existing store at the output path

    def __post_init__(self) -> None:
        self.splits = tuple(self.splits)
        check_options(self, chunk_frames=Int(1, 100_000), field_chunk=Int(1, 10_000_000), zstd_level=Int(1, 22),
                      splits=Names(least=0), overwrite=Flag())


@dataclass
class ZarrExportSummary:
    """What an export wrote."""

    out: str
    episodes: int
    frames: int
    bytes: int
    seconds: float
    skipped: list[str] = field(default_factory=list)   # "episode: field: why" not stored as an array

    def line(self) -> str:
        """The one-line summary the CLI prints."""
        note = (f"; {len(self.skipped)} field(s) not stored as arrays, kept in the json array "
                f"(e.g. {self.skipped[0]})" if self.skipped else "")
        return (f"exported {self.frames:,} frames in {self.episodes:,} episodes to {self.out} "
                f"({self.bytes / 2**20:,.1f} MiB, {self.seconds:.1f} s){note}")


# ---- numeric leaves ------------------------------------------------------------------------

def _leaves(prefix: str, value: Any, out: dict[str, Any]) -> None:
    """Leaves of a JSON value: numbers, bools, null, and lists of numbers (kept whole as arrays)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _leaves(f"{prefix}.{k}", v, out)
    elif isinstance(value, list) and not _numeric_list(value):
        return          # lists of objects/strings: only in the json array
    elif not isinstance(value, str):
        out[prefix] = value


def _numeric_list(v: Any) -> bool:
    if isinstance(v, list):
        return all(_numeric_list(x) for x in v)
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) or isinstance(v, bool)


def flatten_numeric(docs: Sequence[Mapping[str, Any]]) -> tuple[dict[str, np.ndarray], dict[str, Any], list[str]]:
    """Stack the numeric leaves of sample documents into arrays, one per leaf path.

    Args:
        docs: sample JSON documents (``{"measurement": ..., "targets": ...}``), one per frame.

    Returns:
        ``(arrays, info, skipped)``: ``arrays[name]`` is ``(N, ...)`` float64 (NaN for null/absent)
        or int8 for bools (-1 absent); a leaf whose first dimension varies (e.g. ``route``) is padded
        with NaN and gets a ``name + ".len"`` int64 array; ``info`` holds ``{"fields": {name: {kind,
        shape}}, "ragged": {name: len_name}}``; ``skipped`` names leaves whose shapes cannot be stacked.
    """
    per_frame = []
    for d in docs:
        out: dict[str, Any] = {}
        for sec in _SECTIONS:
            _leaves(sec, d.get(sec, {}), out)
        per_frame.append(out)
    names = sorted({n for f in per_frame for n in f})
    arrays: dict[str, np.ndarray] = {}
    info: dict[str, Any] = {"fields": {}, "ragged": {}}
    skipped: list[str] = []
    n = len(docs)
    for name in names:
        present = [(i, f[name]) for i, f in enumerate(per_frame) if name in f]
        values = [v for _, v in present if v is not None]
        is_bool = bool(values) and all(_all_bool(v) for v in values)
        kind = "bool" if is_bool else ("int" if values and all(_all_int(v) for v in values) else "float")
        try:
            shaped = [(i, np.asarray(v, dtype=np.float64)) for i, v in present if v is not None]
        except ValueError:
            skipped.append(f"{name}: rows of different shapes")
            continue
        shapes = {a.shape for _, a in shaped}
        if len(shapes) > 1 and len({s[1:] for s in shapes}) == 1 and all(len(s) >= 1 for s in shapes):
            width = max(s[0] for s in shapes)
            rest = next(iter(shapes))[1:]
            arr = np.full((n, width, *rest), np.nan)
            lengths = np.zeros(n, np.int64)
            for i, a in shaped:
                arr[i, :a.shape[0]] = a
                lengths[i] = a.shape[0]
            arrays[name], arrays[name + ".len"] = arr, lengths
            info["ragged"][name] = name + ".len"
        elif len(shapes) > 1:
            skipped.append(f"{name}: shapes {sorted(shapes)} cannot be stacked")
            continue
        else:
            shape = next(iter(shapes)) if shapes else ()
            if is_bool:
                arr = np.full((n, *shape), _BOOL_ABSENT, np.int8)
            else:
                arr = np.full((n, *shape), np.nan)
            for i, a in shaped:
                arr[i] = a
            arrays[name] = arr
        info["fields"][name] = {"kind": kind, "shape": list(arrays[name].shape[1:])}
    return arrays, info, skipped


def _all_bool(v: Any) -> bool:
    return all(_all_bool(x) for x in v) if isinstance(v, list) else isinstance(v, bool)


def _all_int(v: Any) -> bool:
    return all(_all_int(x) for x in v) if isinstance(v, list) else isinstance(v, int) and not isinstance(v, bool)


# ---- export -------------------------------------------------------------------------------

def _iter_samples(root: Path, index: Mapping[str, Any],
                  splits: tuple[str, ...]) -> Iterator[tuple[str, dict[str, bytes]]]:
    for info in shard_entries(index):
        if splits and info.split not in splits:
            continue
        with ShardFile(root / info.path) as shard:
            yield from iter(shard)


def _decoded(member: str, data: bytes, key: str) -> np.ndarray:
    bomb = pixels_problem(declared_size(data), len(data), DEFAULT_LIMITS.max_image_pixels)
    if bomb is not None:          # judged by its header, never decoded
        raise ShardCorruptError(f"{key}: member {member} {bomb}; run `datakit verify`")
    try:
        return decode_seg(data) if member == SEG_MEMBER else decode_image(data, "rgb")
    except ValueError as e:
        raise ShardCorruptError(f"{key}: member {member}: {e}; run `datakit verify`") from e


class _EpisodeWriter:
    """Writes one episode group; image frames are buffered one chunk at a time."""

    def __init__(self, parent: Any, episode: str, frames: int, meta: Mapping[str, Any], cfg: ZarrExportConfig,
                 compressor: Any) -> None:
        self.group = parent.create_group(episode, attributes={"episode": episode, "split": meta.get("split"),
                                                              "frames": frames, "meta": dict(meta)})
        self.n, self.cfg, self.compressor = frames, cfg, compressor
        self.keys: list[str] = []
        self.docs: list[dict[str, Any]] = []
        self.texts: list[str] = []
        self.images: dict[str, Any] = {}
        self.buffers: dict[str, list[np.ndarray]] = {}
        self.counts: dict[str, int] = {}
        self.skipped: list[str] = []     # numeric leaves flatten_numeric could not stack (set by close)

    def add(self, key: str, sample: Mapping[str, bytes]) -> None:
        try:
            doc_text = bytes(sample[JSON_MEMBER]).decode("utf-8")
            doc = json.loads(doc_text)
        except KeyError:
            raise ShardCorruptError(f"{key}: no {JSON_MEMBER} member; run `datakit verify`") from None
        except (ValueError, RecursionError) as e:     # UnicodeDecodeError is a ValueError
            raise ShardCorruptError(f"{key}: the {JSON_MEMBER} member is not valid JSON ({str(e)[:120]}); "
                                    f"run `datakit verify`") from e
        if not isinstance(doc, dict) or not all(isinstance(doc.get(k), dict) for k in _SECTIONS) \
                or type(doc.get(S.FRAME)) is not int:
            raise ShardCorruptError(f"{key}: the {JSON_MEMBER} member is not a datakit sample (an object with "
                                    f"an integer frame, measurement and targets); run `datakit verify`")
        self.keys.append(key)
        self.texts.append(doc_text)
        self.docs.append(doc)
        pos = len(self.keys) - 1
        for suffix, data in sample.items():
            member = suffix.split(".", 1)[0]
            if member == JSON_MEMBER:
                continue
            if member not in IMAGE_MEMBERS:   # ingest writes no other member: refuse rather than drop it
                raise IndexMismatchError(f"{key}: unexpected member {suffix!r} (a datakit sample holds "
                                         f"{', '.join(IMAGE_MEMBERS)} and {JSON_MEMBER}); run `datakit verify`")
            img = _decoded(member, data, key)
            if member not in self.images:
                if pos != 0:
                    raise IndexMismatchError(f"{key}: member {member} appears mid-episode; run `datakit verify`")
                self.images[member] = self.group.create_array(
                    member, shape=(self.n, *img.shape), dtype="uint8", compressors=self.compressor,
                    chunks=(min(self.cfg.chunk_frames, self.n), *img.shape))
                self.buffers[member] = []
            self.buffers[member].append(img)
            self.counts[member] = self.counts.get(member, 0) + 1
            if len(self.buffers[member]) == self.cfg.chunk_frames:
                self._flush(member, pos + 1)

    def _flush(self, member: str, end: int) -> None:
        buf = self.buffers[member]
        if buf:
            self.images[member][end - len(buf):end] = np.stack(buf)
            buf.clear()

    def close(self) -> None:
        short = {m: c for m, c in self.counts.items() if c != len(self.keys)}
        if short:
            raise IndexMismatchError(f"episode {self.group.attrs['episode']}: members {short} are not in every one "
                                     f"of its {len(self.keys)} samples; run `datakit verify`")
        if len(self.keys) != self.n:
            raise IndexMismatchError(f"episode {self.group.attrs['episode']}: index.json lists {self.n} frames, "
                                     f"shards hold {len(self.keys)}; run `datakit verify`")
        for member in self.images:
            self._flush(member, self.n)
        chunk = (min(self.cfg.field_chunk, max(self.n, 1)),)
        self._put(KEYS, np.array(self.keys, dtype=str), chunk, dtype=str)
        self._put(JSON_MEMBER, np.array(self.texts, dtype=str), chunk, dtype=str)
        self._put(FRAME, np.array([d["frame"] for d in self.docs], np.int64), chunk)
        arrays, info, skipped = flatten_numeric(self.docs)
        for name, arr in arrays.items():
            self._put(name, arr, chunk + arr.shape[1:])
        self.group.attrs.update({"members": list(self.images), **info, "skipped": skipped})
        self.skipped = skipped

    def _put(self, name: str, arr: np.ndarray, chunks: tuple[int, ...], dtype: Any = None) -> None:
        a = self.group.create_array(name, shape=arr.shape, dtype=dtype or arr.dtype, chunks=chunks,
                                    compressors=self.compressor)
        a[...] = arr


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _own_store(path: Path) -> bool:
    """True when ``path`` is a zarr group that datakit's export wrote (its root attributes say so)."""
    try:
        doc = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and isinstance(doc.get("attributes"), dict) and \
        doc["attributes"].get("format") == ZARR_FORMAT_NAME


@logs_summary
def export_zarr(dataset: Path, out: Path, cfg: ZarrExportConfig | None = None,
                progress: Callable[[int, int], None] | None = None) -> ZarrExportSummary:
    """Export a processed dataset to a zarr v3 store (one group per episode, consolidated metadata).

    The store is written under ``out + ".partial"`` and renamed when complete.

    Args:
        dataset: the dataset directory (``index.json`` + shards).
        out: the store directory to create, e.g. ``dataset.zarr``.
        cfg: chunking, compression, splits.
        progress: called as ``progress(frames_done, frames_total)`` while frames are written.

    Returns:
        What was written.

    Raises:
        InputNotFoundError: ``dataset`` is not a dataset.
        IndexMismatchError: its shards disagree with ``index.json`` (frame counts, members).
        OutputNotWritableError: ``out`` exists (without ``overwrite``) or cannot be written.
    """
    import zarr

    t0 = time.perf_counter()
    cfg = cfg or ZarrExportConfig()
    dataset, out = Path(dataset), Path(out)
    index = load_index(dataset)
    check_apart(out, {"the dataset": dataset})
    problems = check_structure(dataset, index)   # as verify does: a lost shard entry or swapped offsets stop here
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        shown = "; ".join(str(p) for p in problems[:3]) + more
        raise IndexMismatchError(f"{dataset}: index.json, frames.parquet and the offsets sidecars disagree, so "
                                 f"nothing was exported: {shown}; run `datakit verify {dataset}`")
    if out.exists() and not cfg.overwrite:
        raise OutputNotWritableError(f"{out}: already exists; pass --overwrite to replace it")
    if out.exists() and not _own_store(out):
        raise OutputNotWritableError(f"{out}: not a datakit zarr store, so --overwrite will not remove it; "
                                     f"choose another --out")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists() and not _own_store(tmp):
        raise OutputNotWritableError(f"{tmp}: exists and is not a datakit zarr store (an unfinished export "
                                     f"would be); move it away or choose another --out")
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs.update({"format": ZARR_FORMAT_NAME})     # marks it ours from the first byte
    except OSError as e:
        raise OutputNotWritableError(f"{out}: cannot be written ({e})") from e
    try:
        listed, frames, skipped = _write_episodes(root, dataset, index, cfg, progress)
        root.attrs.update({"format": ZARR_FORMAT_NAME, "version": ZARR_LAYOUT_VERSION,
                           "dataset_schema_version": index.get("schema_version", DATASET_SCHEMA_VERSION),
                           "source": str(dataset.resolve()), "episodes": listed})
        with _quiet():
            zarr.consolidate_metadata(str(tmp))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except DatakitError:
        raise
    except OSError as e:            # disk full, quota: the partial store stays, marked ours, for the next run
        raise OutputNotWritableError(f"{out}: writing the store failed ({e.strerror or e}); free space and "
                                     f"export again (the unfinished {tmp.name} is replaced then)") from e
    return ZarrExportSummary(str(out), len(listed), frames, _dir_bytes(out), time.perf_counter() - t0, skipped)


def _write_episodes(root: Any, dataset: Path, index: Mapping[str, Any], cfg: ZarrExportConfig,
                    progress: Callable[[int, int], None] | None = None) -> tuple[list[dict[str, Any]], int, list[str]]:
    """Write every episode group of the export; returns (episodes listed, frames, fields skipped)."""
    from zarr.codecs import ZstdCodec

    compressor = ZstdCodec(level=cfg.zstd_level)
    episodes_group = root.create_group(EPISODES_GROUP)
    listed: list[dict[str, Any]] = []
    writer: _EpisodeWriter | None = None
    frames = 0
    skipped: list[str] = []
    total = sum(int(s.get("samples", 0)) for s in index.get("shards", [])
                if isinstance(s, Mapping) and (not cfg.splits or s.get("split") in cfg.splits))
    for key, sample in _iter_samples(dataset, index, cfg.splits):
        episode, _ = parse_sample_key(key)
        if writer is None or episode != listed[-1]["episode"]:
            if writer is not None:
                writer.close()
                skipped += [f"{writer.group.attrs['episode']}: {s}" for s in writer.skipped]
            if any(e["episode"] == episode for e in listed):
                raise IndexMismatchError(f"{dataset}: episode {episode} appears in two places of the shards "
                                         f"(at {key}); run `datakit verify {dataset}`")
            entry = index["episodes"].get(episode, {})
            n = int(entry.get("frames_ingested", 0))
            writer = _EpisodeWriter(episodes_group, episode, n, entry, cfg, compressor)
            listed.append({"episode": episode, "split": entry.get("split"), "frames": n})
        writer.add(key, sample)
        frames += 1
        if progress is not None:
            progress(frames, total)
    if writer is not None:
        writer.close()
        skipped += [f"{writer.group.attrs['episode']}: {s}" for s in writer.skipped]
    return listed, frames, skipped


# ---- the map-style Dataset ----------------------------------------------------------------

@dataclass
class _Episode:
    name: str
    frames: np.ndarray              # (N,) frame numbers
    keys: list[str]
    starts: np.ndarray              # positions where a window of T consecutive frame numbers starts


class ZarrFrames:
    """Map-style torch ``Dataset`` over a zarr store: windows of ``window`` consecutive frames of one episode.

    (A map-style Dataset is anything with ``__len__`` and ``__getitem__``; torch is imported only when
    an item is built, as datakit imports torch only where it makes tensors.)

    ``ds[i]`` (int) is the i-th window in store order; ``ds[key]`` (str) the window whose last frame is
    that sample. Frames are consecutive by frame number, so no window spans a quarantined frame.

    Item keys (T = window)::

        keys        list[str] (T,)     sample keys, oldest first
        episode     str
        frame       int64 (T,)
        rgb_front … uint8 (T, C, H, W)  decoded RGB (``members``)
        seg_front   uint8 (T, H, W)
        measurement.<path>, targets.<name>   float64 (T, ...) / int8 bools (``fields``)
    """

    def __init__(self, path: Path | str, window: int = 1, members: Sequence[str] | None = None,
                 fields: Sequence[str] | None = None, split: str | None = None) -> None:
        """Open a store written by :func:`export_zarr`.

        Args:
            path: the store directory.
            window: T, frames per item (>= 1).
            members: cameras/segmentation to return (None: all the store has).
            fields: numeric arrays to return (None: all).
            split: only episodes of this split (None: all).

        Raises:
            ConfigError: ``window`` < 1.
            InputNotFoundError: ``path`` is not a datakit zarr store.
        """
        if not isinstance(window, int) or window < 1:
            raise ConfigError(f"window must be an integer >= 1, got {window!r}")
        self.path, self.window = str(path), window
        self.members, self.fields, self.split = members, fields, split
        self._root: Any = None
        self._cache: dict[str, tuple[dict[str, Any], dict[str, np.ndarray]]] = {}
        root = self._open()
        attrs = root.attrs.asdict()
        if attrs.get("format") != ZARR_FORMAT_NAME:
            raise InputNotFoundError(f"{path}: not a datakit zarr store (written by `datakit export-zarr`)")
        self.episodes: list[_Episode] = []
        for e in attrs["episodes"]:
            if split is not None and e["split"] != split:
                continue
            g = root[f"{EPISODES_GROUP}/{e['episode']}"]
            frames = g[FRAME][...]
            ok = np.arange(max(len(frames) - window + 1, 0))
            ok = ok[frames[ok + window - 1] - frames[ok] == window - 1] if len(ok) else ok
            self.episodes.append(_Episode(e["episode"], frames, [str(k) for k in g[KEYS][...]], ok))
        self._offsets = np.cumsum([0] + [len(e.starts) for e in self.episodes])
        self._by_key = {k: (i, p) for i, e in enumerate(self.episodes) for p, k in enumerate(e.keys)}

    def _open(self) -> Any:
        if self._root is None:
            import zarr
            if not (Path(self.path) / "zarr.json").exists():
                raise InputNotFoundError(f"{self.path}: no zarr.json, not a zarr store "
                                         "(write one with `datakit export-zarr DATASET --out STORE`)")
            with _quiet():
                self._root = zarr.open_consolidated(self.path, mode="r")
        return self._root

    def __getstate__(self) -> dict[str, Any]:   # DataLoader workers reopen the store themselves
        state = dict(self.__dict__)
        state["_root"], state["_cache"] = None, {}
        return state

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def index_of(self, key: str) -> int:
        """The index of the window whose last frame is ``key``.

        Raises:
            MissingKeyError: no such sample, or fewer than T consecutive frames end at it.
        """
        if key not in self._by_key:
            raise MissingKeyError(f"{key}: no such sample key in {self.path}")
        e, pos = self._by_key[key]
        start = pos - self.window + 1
        j = np.searchsorted(self.episodes[e].starts, start)
        if start < 0 or j >= len(self.episodes[e].starts) or self.episodes[e].starts[j] != start:
            raise MissingKeyError(f"{key}: fewer than {self.window} consecutive frames end at this sample")
        return int(self._offsets[e] + j)

    def __getitem__(self, item: int | str) -> dict[str, Any]:
        import torch

        i = self.index_of(item) if isinstance(item, str) else int(item)
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        i %= len(self)
        e = int(np.searchsorted(self._offsets, i, side="right") - 1)
        ep = self.episodes[e]
        start = int(ep.starts[i - self._offsets[e]])
        sl = slice(start, start + self.window)
        images, numeric = self._episode(ep.name)
        out: dict[str, Any] = {"keys": ep.keys[sl], "episode": ep.name, FRAME: torch.from_numpy(ep.frames[sl].copy())}
        for member in images if self.members is None else self.members:
            if member not in images:
                raise MissingKeyError(f"{member}: no such camera/segmentation in episode {ep.name} of {self.path}")
            arr = images[member][sl]
            out[member] = torch.from_numpy(arr if arr.ndim == 3 else np.ascontiguousarray(arr.transpose(0, 3, 1, 2)))
        for name in numeric if self.fields is None else self.fields:
            if name not in numeric:
                raise MissingKeyError(f"{name}: no such field in episode {ep.name} of {self.path}")
            out[name] = torch.from_numpy(numeric[name][sl].copy())
        return out

    def _episode(self, episode: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """The episode's image arrays (handles) and numeric arrays (read whole once: they are small), kept."""
        if episode not in self._cache:
            g = self._open()[f"{EPISODES_GROUP}/{episode}"]
            names = list(g.attrs["fields"]) + list(g.attrs["ragged"].values())
            self._cache[episode] = ({m: g[m] for m in g.attrs["members"]}, {n: g[n][...] for n in names})
        return self._cache[episode]
