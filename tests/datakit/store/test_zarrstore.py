"""The zarr store: export layout, exact round trip against the shards (plain tarfile + cv2), ZarrFrames windows."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

from datakit.errors import ConfigError, InputNotFoundError, MissingKeyError, OutputNotWritableError
from datakit.ingest import IngestConfig, ingest
from datakit.store.zarrstore import ZarrExportConfig, ZarrFrames, export_zarr, flatten_numeric
from tests.datakit.factories import corrupt_frame, write_native_episode

SIZE = 24


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two native episodes (four cameras + seg) ingested; frame 4 of ep_a quarantined (a gap)."""
    base = tmp_path_factory.mktemp("zarr")
    raw = base / "raw"
    a = write_native_episode(raw, "ep_a", frames=9, size=SIZE, seed=1)
    write_native_episode(raw, "ep_b", frames=6, size=SIZE, seed=2, cameras=("rgb_front", "rgb_left"))
    corrupt_frame(a, 4, "garbage_jpg")
    out = base / "dataset"
    ingest(IngestConfig(raw=raw, out=out, val_fraction=0.0, fsync=False, shard_samples=5))
    return out


@pytest.fixture(scope="module")
def store(dataset: Path) -> Path:
    out = dataset.parent / "dataset.zarr"
    export_zarr(dataset, out, ZarrExportConfig(chunk_frames=3))
    return out


def _shard_samples(dataset: Path) -> dict[str, dict[str, bytes]]:
    """Every sample of the dataset read with plain tarfile (independent of datakit.store.shards)."""
    index = json.loads((dataset / "index.json").read_text())
    out: dict[str, dict[str, bytes]] = {}
    for entry in index["shards"]:
        with tarfile.open(dataset / entry["path"]) as tar:
            for info in tar:
                key, _, suffix = info.name.partition(".")
                out.setdefault(key, {})[suffix] = tar.extractfile(info).read()
    return out


def _leaf(doc: dict, name: str):
    section, *path = name.split(".")
    v = doc[section]
    for p in path:
        if not isinstance(v, dict) or p not in v:
            return None
        v = v[p]
    return v


def test_layout_is_zarr_v3_consolidated(store: Path) -> None:
    meta = json.loads((store / "zarr.json").read_text())
    assert meta["zarr_format"] == 3 and "consolidated_metadata" in meta
    root = zarr.open_group(str(store), mode="r")
    assert [e["episode"] for e in root.attrs["episodes"]] == ["ep_a", "ep_b"]
    g = root["episodes/ep_a"]
    assert g["rgb_front"].shape == (8, SIZE, SIZE, 3) and g["rgb_front"].chunks == (3, SIZE, SIZE, 3)
    assert g["seg_front"].dtype == np.uint8 and g["frame"][:].tolist() == [0, 1, 2, 3, 5, 6, 7, 8]
    assert sorted(g.attrs["members"]) == sorted(["rgb_front", "rgb_left", "rgb_right", "rgb_rear", "seg_front"])
    assert sorted(root["episodes/ep_b"].attrs["members"]) == ["rgb_front", "rgb_left", "seg_front"]


def test_every_value_round_trips(dataset: Path, store: Path) -> None:
    shards = _shard_samples(dataset)
    root = zarr.open_group(str(store), mode="r")
    seen = 0
    for e in root.attrs["episodes"]:
        g = root[f"episodes/{e['episode']}"]
        keys = g["keys"][:].tolist()
        for i, key in enumerate(keys):
            sample = shards[key]
            doc = json.loads(sample["json"])
            assert json.loads(str(g["json"][i])) == doc
            for suffix, data in sample.items():
                member = suffix.split(".")[0]
                if member == "json":
                    continue
                flag = cv2.IMREAD_UNCHANGED if member == "seg_front" else cv2.IMREAD_COLOR_RGB
                np.testing.assert_array_equal(g[member][i], cv2.imdecode(np.frombuffer(data, np.uint8), flag))
            for name in g.attrs["fields"]:
                stored, want = g[name][i], _leaf(doc, name)
                if want is None:
                    assert np.all(np.isnan(stored)) if stored.dtype.kind == "f" else np.all(stored == -1)
                elif name in g.attrs["ragged"]:
                    n = int(g[g.attrs["ragged"][name]][i])
                    assert stored[:n].tolist() == want and np.all(np.isnan(stored[n:]))
                else:
                    assert np.asarray(stored).tolist() == (np.asarray(want, dtype=stored.dtype).tolist())
            seen += 1
    assert seen == len(shards) == 14


def test_frames_windows_by_index_and_key(store: Path) -> None:
    ds = ZarrFrames(store, window=3)
    # ep_a frames 0-3 and 5-8 (4 quarantined): windows start at 0,1 and 5,6; ep_b 0..3
    assert len(ds) == 2 + 2 + 4
    item = ds[0]
    assert item["keys"] == ["ep_a_000000", "ep_a_000001", "ep_a_000002"]
    assert tuple(item["rgb_front"].shape) == (3, 3, SIZE, SIZE) and tuple(item["seg_front"].shape) == (3, SIZE, SIZE)
    assert item["frame"].tolist() == [0, 1, 2]
    assert ds[2]["keys"][0] == "ep_a_000005"
    assert ds["ep_a_000008"]["keys"] == ["ep_a_000006", "ep_a_000007", "ep_a_000008"]
    assert ds.index_of("ep_b_000002") == 4
    with pytest.raises(MissingKeyError, match="fewer than 3 consecutive frames end at this sample"):
        ds.index_of("ep_a_000006")
    with pytest.raises(MissingKeyError, match="no such sample key"):
        ds["ep_z_000000"]
    with pytest.raises(IndexError, match=f"window {len(ds)} out of range for {len(ds)} windows"):
        ds[len(ds)]
    assert ds[-1]["keys"][-1] == "ep_b_000005"
    only = ZarrFrames(store, window=1, members=["rgb_left"], fields=["measurement.speed"])
    assert sorted(only[0]) == ["episode", "frame", "keys", "measurement.speed", "rgb_left"]


def test_frames_work_in_a_torch_dataloader(store: Path) -> None:
    from torch.utils.data import DataLoader

    ds = ZarrFrames(store, window=2, members=["rgb_front"], fields=["targets.speed"])
    batch = next(iter(DataLoader(ds, batch_size=4, num_workers=1)))
    assert tuple(batch["rgb_front"].shape) == (4, 2, 3, SIZE, SIZE)


def test_flatten_ragged_and_absent() -> None:
    docs = [{"measurement": {"route": [[0.0, 1.0, 0.0]], "lead_vehicle": {"distance": None},
                             "events": {"collision": True}}},
            {"measurement": {"route": [[0.0, 1.0, 0.0], [2.0, 3.0, 0.0]], "lead_vehicle": {"distance": 4.5}}}]
    arrays, info, skipped = flatten_numeric(docs)
    assert arrays["measurement.route"].shape == (2, 2, 3) and arrays["measurement.route.len"].tolist() == [1, 2]
    assert np.isnan(arrays["measurement.route"][0, 1]).all()
    distance = arrays["measurement.lead_vehicle.distance"]
    assert np.isnan(distance[0]) and distance[1] == 4.5
    assert arrays["measurement.events.collision"].tolist() == [1, -1]
    assert info["fields"]["measurement.events.collision"]["kind"] == "bool" and skipped == []


def test_errors(dataset: Path, store: Path, tmp_path: Path) -> None:
    with pytest.raises(OutputNotWritableError, match="already exists; pass --overwrite"):
        export_zarr(dataset, store)
    with pytest.raises(InputNotFoundError, match="no index.json"):
        export_zarr(tmp_path, tmp_path / "x.zarr")
    with pytest.raises(ConfigError, match="--chunk-frames: expected an integer in 1..100000, got 0"):
        ZarrExportConfig(chunk_frames=0)
    with pytest.raises(ConfigError, match="window must be an integer >= 1"):
        ZarrFrames(store, window=0)
    with pytest.raises(InputNotFoundError, match="not a zarr store"):
        ZarrFrames(tmp_path)


def test_unknown_member_is_refused_not_dropped() -> None:
    from datakit.errors import IndexMismatchError
    from datakit.store.zarrstore import _EpisodeWriter

    group = zarr.group(store=zarr.storage.MemoryStore())
    w = _EpisodeWriter(group, "e", 1, {"split": "train"}, ZarrExportConfig(), None)
    with pytest.raises(IndexMismatchError, match="e_000000: unexpected member 'depth.png'"):
        w.add("e_000000", {"json": b'{"frame": 0, "measurement": {}, "targets": {}}', "depth.png": b"x"})


def test_summary_line_reports_fields_not_stored_as_arrays(store: Path) -> None:
    from datakit.store.zarrstore import ZarrExportSummary

    clean = ZarrExportSummary("d.zarr", 2, 14, 2**20, 1.0)
    assert clean.line() == "exported 14 frames in 2 episodes to d.zarr (1.0 MiB, 1.0 s)"
    s = ZarrExportSummary("d.zarr", 2, 14, 2**20, 1.0, ["ep_a: measurement.x: rows of different shapes"])
    assert s.line().endswith("; 1 field(s) not stored as arrays, kept in the json array "
                             "(e.g. ep_a: measurement.x: rows of different shapes)")
    group = zarr.open_group(str(store), mode="r")
    assert all(group[f"episodes/{e}"].attrs["skipped"] == [] for e in ("ep_a", "ep_b"))


# ---- an inconsistent dataset is refused, not half exported ----------------------------------

def _copy(dataset: Path, tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(dataset, tmp_path / "ds")
    return tmp_path / "ds"


def test_a_lost_shard_entry_stops_the_export(dataset: Path, tmp_path: Path) -> None:
    from datakit.errors import IndexMismatchError

    ds = _copy(dataset, tmp_path)
    index = json.loads((ds / "index.json").read_text())
    index["shards"].pop()
    (ds / "index.json").write_text(json.dumps(index))
    with pytest.raises(IndexMismatchError, match=r"disagree, so nothing was exported: index.json: frames_ingested is "
                                                 r"\d+ but the shards list \d+ samples"):
        export_zarr(ds, tmp_path / "x.zarr")
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "x.zarr.partial").exists()


def test_swapped_offsets_stop_the_export(dataset: Path, tmp_path: Path) -> None:
    from datakit.errors import IndexMismatchError

    ds = _copy(dataset, tmp_path)
    side = sorted((ds / "shards").glob("*.offsets.json"))[0]
    doc = json.loads(side.read_text())
    doc["samples"][0]["key"], doc["samples"][1]["key"] = doc["samples"][1]["key"], doc["samples"][0]["key"]
    side.write_text(json.dumps(doc))
    with pytest.raises(IndexMismatchError, match=r"nothing was exported: .*the offsets sidecar puts sample ep_a_000001 "
                                                 r"member rgb_front\.\w+ \(\d+ bytes\) at byte \d+, but the tar header "
                                                 r"there is 'ep_a_000000"):
        export_zarr(ds, tmp_path / "x.zarr")
