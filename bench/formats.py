"""Benchmark of reading the paper's collector format directly vs reading ingested datakit shards.

Prints one JSON object. The same frames are read three ways, each decoding what a training step
needs — the front RGB image (H×W×3 uint8), the segmentation (H×W uint8) and the measurements:

- ``collector_samples_per_s``: the collector shards as a training script reads them: walk the tar
  (``tarfile``), ``json.loads`` the ``json`` member including its flat ``semseg`` list (H·W ints),
  reshape the list to an array, ``cv2.imdecode`` the JPEG;
- ``collector_webdataset_samples_per_s``: the same through ``webdataset.WebDataset`` (its tar reader,
  our decoding), the authors' loader library;
- ``datakit_samples_per_s``: the ingested dataset's shards (``datakit.store.shards.read_shard``), decoding
  the JPEG, the segmentation PNG and the small sample JSON;
- ``datakit_random_samples_per_s``: the same frames in random order by the shards' offsets sidecars
  (``datakit.store.shards.ShardFile``), decoded;
- ``zarr_random_samples_per_s``: single frames in random order from ``datakit export-zarr``'s store
  (``ZarrFrames(window=1)``), stored decoded (``--chunk-frames`` frames per image chunk);
- ``ratio_datakit_to_collector`` = datakit / collector (tarfile).

Best of ``--repeats`` passes, warm page cache, one process. Fixtures are written with the test
writers (``tests/datakit/formats/writers.py``): 256×256 front JPEG and a CARLA-like segmentation.
Usage: ``.venv/bin/python bench/formats.py [--quick] [--frames N] [--size PX]``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(_ROOT))

from datakit.ingest import IngestConfig, ingest  # noqa: E402
from datakit.media import decode_image, decode_seg  # noqa: E402
from datakit.store.index import load_index  # noqa: E402
from datakit.store.shards import ShardFile, load_offsets, read_shard  # noqa: E402
from datakit.store.zarrstore import ZarrExportConfig, ZarrFrames, export_zarr  # noqa: E402
from tests.datakit.formats.writers import CollectorSample, collector_record, write_collector_series  # noqa: E402


def _scene(size: int, t: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A road-like image with texture and its segmentation (sky 0/road 7/buildings 1/cars 10)."""
    h = w = size
    seg = np.zeros((h, w), np.uint8)
    seg[h // 2:, :] = 7
    seg[h // 4:h // 2, : w // 3] = 1
    x0 = (t * 3) % (w - w // 5)
    seg[h // 2 + h // 8: h // 2 + h // 4, x0:x0 + w // 5] = 10
    palette = np.array([[180, 130, 70], [70, 70, 70]] + [[0, 0, 0]] * 5 + [[128, 64, 128]] + [[0, 0, 0]] * 2
                       + [[142, 0, 0]] + [[0, 0, 0]] * 12, np.uint8)
    img = palette[seg].astype(np.int16) + rng.integers(-20, 20, (h, w, 3), dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8), seg


def _write_collector(root: Path, frames: int, size: int) -> None:
    rng = np.random.default_rng(0)
    samples = []
    for j in range(frames):
        img, seg = _scene(size, j, rng)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        rec = collector_record(3 * j, 1.5 * j, 0.0, 0.0, 5.0, direction=4, seg=seg)
        samples.append(CollectorSample(3 * j, rec, {"jpeg": jpg.tobytes()}))
    write_collector_series(root, "Town01_ClearNoon_normal", samples, per_shard=100, jsonpickle=False)


def _read_collector_tarfile(shards: list[Path], size: int) -> int:
    n = 0
    for path in shards:
        with tarfile.open(path, mode="r|*") as tar:
            members: dict[str, bytes] = {}
            for info in tar:
                key, _, suffix = info.name.partition(".")
                members[suffix] = tar.extractfile(info).read()
                if suffix == "json":                      # the json member closes a sample (writer order)
                    rec = json.loads(members["json"])
                    seg = np.asarray(rec["semseg"], np.uint8).reshape(size, size)
                    img = cv2.imdecode(np.frombuffer(members["jpeg"], np.uint8), cv2.IMREAD_COLOR_RGB)
                    assert img.shape[:2] == seg.shape and "speed" in rec
                    n += 1
                    members = {}
    return n


def _read_collector_webdataset(shards: list[Path], size: int) -> int:
    import webdataset as wds

    n = 0
    for sample in wds.WebDataset([str(p) for p in shards], shardshuffle=False, empty_check=False):
        rec = json.loads(sample["json"])
        seg = np.asarray(rec["semseg"], np.uint8).reshape(size, size)
        img = cv2.imdecode(np.frombuffer(sample["jpeg"], np.uint8), cv2.IMREAD_COLOR_RGB)
        assert img.shape[:2] == seg.shape
        n += 1
    return n


def _read_datakit(dataset: Path) -> int:
    n = 0
    for entry in load_index(dataset)["shards"]:
        for _, members in read_shard(dataset / entry["path"]):
            doc = json.loads(members["json"])
            img = decode_image(members["rgb_front.jpg"])
            seg = decode_seg(members["seg_front.png"])
            assert img.shape[:2] == seg.shape and "speed" in doc["measurement"]
            n += 1
    return n


def _read_datakit_random(dataset: Path) -> int:
    entries = [(dataset / e["path"], s) for e in load_index(dataset)["shards"]
               for s in load_offsets(dataset / e["path"])]
    random.Random(0).shuffle(entries)
    for shard, entry in entries:
        with ShardFile(shard, offsets=[entry]) as f:   # opened per sample, as random access would
            members = f[0]
        doc = json.loads(members["json"])
        img, seg = decode_image(members["rgb_front.jpg"]), decode_seg(members["seg_front.png"])
        assert img.shape[:2] == seg.shape and "speed" in doc["measurement"]
    return len(entries)


def _read_zarr(store: Path) -> int:
    ds = ZarrFrames(store, window=1, members=["rgb_front", "seg_front"], fields=["measurement.speed"])
    order = list(range(len(ds)))
    random.Random(0).shuffle(order)
    for i in order:
        item = ds[i]
        assert item["rgb_front"].shape[-1] == item["seg_front"].shape[-1]
    return len(order)


def _best(fn, repeats: int) -> tuple[float, int]:
    best, n = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        best = min(best, time.perf_counter() - t0)
    return best, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="60 frames, 2 repeats (< 1 min)")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--size", type=int, default=256, help="image side, px (the collector logs 256)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk-frames", type=int, default=8, help="zarr image chunk, frames (export-zarr default 8)")
    args = ap.parse_args()
    frames, repeats = (60, 2) if args.quick else (args.frames, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        raw, dataset, store = tmp_path / "raw", tmp_path / "dataset", tmp_path / "dataset.zarr"
        _write_collector(raw, frames, args.size)
        shards = sorted(raw.glob("*.tar"))
        t0 = time.perf_counter()
        ingest(IngestConfig(raw=raw, out=dataset, format="collector", val_fraction=0.0, fsync=False))
        ingest_s = time.perf_counter() - t0
        export_zarr(dataset, store, ZarrExportConfig(chunk_frames=args.chunk_frames))
        t_col, n_col = _best(lambda: _read_collector_tarfile(shards, args.size), repeats)
        t_wds, n_wds = _best(lambda: _read_collector_webdataset(shards, args.size), repeats)
        t_dk, n_dk = _best(lambda: _read_datakit(dataset), repeats)
        t_dr, n_dr = _best(lambda: _read_datakit_random(dataset), repeats)
        t_z, n_z = _best(lambda: _read_zarr(store), repeats)
        assert n_col == n_wds == n_dk == n_dr == n_z == frames, (n_col, n_wds, n_dk, n_dr, n_z)
        raw_bytes = sum(p.stat().st_size for p in shards)
        ds_bytes = sum(p.stat().st_size for p in (dataset / "shards").glob("*.tar"))
        zarr_bytes = sum(p.stat().st_size for p in store.rglob("*") if p.is_file())
    out = {
        "frames": frames, "size_px": args.size, "repeats": repeats,
        "collector_mb": round(raw_bytes / 2**20, 2), "datakit_shards_mb": round(ds_bytes / 2**20, 2),
        "zarr_mb": round(zarr_bytes / 2**20, 2),
        "ingest_s": round(ingest_s, 3),
        "collector_samples_per_s": round(n_col / t_col, 1),
        "collector_webdataset_samples_per_s": round(n_wds / t_wds, 1),
        "datakit_samples_per_s": round(n_dk / t_dk, 1),
        "datakit_random_samples_per_s": round(n_dr / t_dr, 1),
        "zarr_random_samples_per_s": round(n_z / t_z, 1), "zarr_chunk_frames": args.chunk_frames,
        "ratio_datakit_to_collector": round(t_col / t_dk, 2),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
