"""Tests of datakit.load.loader: contents vs independent readers, order, distribution, resume, errors, side data."""

from __future__ import annotations

import json
import shutil
import tarfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from datakit.errors import ConfigError, LoaderError, MissingKeyError, ShardCorruptError
from datakit.ingest import IngestConfig, ingest
from datakit.load.config import LoaderConfig
from datakit.load.loader import Loader
from datakit.load.preprocess import Preprocess
from datakit.load.side import ArraySideData
from datakit.schema import CAMERAS, SEG_MEMBER, T
from tests.datakit.factories import write_native_episode

EPISODE_FRAMES = (24, 31, 40, 22, 33)      # 150 frames; shards of 17 samples, so episodes span shards


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """A tiny ingested dataset (all episodes in train); its raw logs sit beside it in ``raw/``."""
    base = tmp_path_factory.mktemp("loader")
    for i, n in enumerate(EPISODE_FRAMES):
        write_native_episode(base / "raw", f"ep{i:02d}", frames=n, size=32, seed=i)
    ingest(IngestConfig(raw=base / "raw", out=base / "ds", shard_samples=17, val_fraction=0.0, fsync=False))
    return base / "ds"


def _cfg(ds: Path, **kw) -> LoaderConfig:
    kw.setdefault("batch_size", 8)
    kw.setdefault("chunk_windows", 4)
    kw.setdefault("shuffle_buffer", 64)
    return LoaderConfig(dataset=str(ds), **kw)


def _indices(batches) -> list[int]:
    return [i for b in batches for i in b["index"].tolist()]


def _same(a: list[dict], b: list[dict]) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if x.keys() != y.keys():
            return False
        for k in x:
            if isinstance(x[k], torch.Tensor):
                if not torch.equal(x[k], y[k]):
                    return False
            elif x[k] != y[k]:
                return False
    return True


def _tar_json(ds: Path) -> dict[str, dict]:
    """Every sample JSON of the dataset, read with plain tarfile (independent of the loader)."""
    out = {}
    for shard in sorted((ds / "shards").glob("*.tar")):
        with tarfile.open(shard) as tar:
            for m in tar:
                if m.name.endswith(".json"):
                    out[m.name.partition(".")[0]] = json.loads(tar.extractfile(m).read())
    return out


def test_contents_match_raw_files_and_tar(dataset):
    cfg = _cfg(dataset, cameras=(CAMERAS[0], CAMERAS[2]), seg=True, history=3, future=1, shuffle=False,
               measurements=("speed", "imu.accelerometer"), targets=(T.WAYPOINTS, T.LIGHT, T.EGO_STATE))
    batches = list(Loader(cfg))
    docs = _tar_json(dataset)
    raw = dataset.parent / "raw"
    assert _indices(batches) == list(range(sum(n - 3 for n in EPISODE_FRAMES)))
    for b in batches[::3]:
        for i, key in enumerate(b["key"]):
            episode, frame = key.rsplit("_", 1)
            frames = [int(frame) - 2 + t for t in range(4)]           # history 3 (current is index 2), future 1
            assert b["frame"][i].tolist() == frames
            for t, f in enumerate(frames):
                for cam in (CAMERAS[0], CAMERAS[2]):
                    img = cv2.cvtColor(cv2.imread(str(raw / episode / cam / f"{f:06d}.jpg")), cv2.COLOR_BGR2RGB)
                    assert np.array_equal(b[cam][i, t].numpy(), img.transpose(2, 0, 1))
                seg = cv2.imread(str(raw / episode / SEG_MEMBER / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert np.array_equal(b[SEG_MEMBER][i, t].numpy(), seg)
                doc = docs[f"{episode}_{f:06d}"]
                assert b["measurement.speed"][i, t, 0].item() == pytest.approx(doc["measurement"]["speed"], rel=1e-6)
                assert b["measurement.imu.accelerometer"][i, t].tolist() == pytest.approx(
                    doc["measurement"]["imu"]["accelerometer"], rel=1e-6, abs=1e-6)
                assert np.allclose(b["targets.waypoints"][i, t].numpy(), doc["targets"]["waypoints"], atol=1e-5)
                assert b["targets.light"][i, t].item() == doc["targets"].get("light", -100)
                assert b["targets.ego_state"][i, t].tolist() == pytest.approx(doc["targets"]["ego_state"], abs=1e-5)


def test_frame_skip_spaces_window_frames(dataset):
    cfg = _cfg(dataset, history=3, future=1, frame_skip=2, shuffle=False, targets=(T.SPEED,))
    loader = Loader(cfg)
    batches = list(loader)
    frames = np.concatenate([b["frame"].numpy() for b in batches])
    assert loader.windows == len(frames) == sum(max(0, n - 7 + 1) for n in EPISODE_FRAMES)   # span (4 − 1)·2 + 1
    assert (np.diff(frames, axis=1) == 2).all()
    keys = [k for b in batches for k in b["key"]]                  # the current frame is index history − 1
    assert [int(k.rsplit("_", 1)[1]) for k in keys] == frames[:, 2].tolist()


def test_pad_history_makes_every_frame_current_once(dataset):
    loader = Loader(_cfg(dataset, history=3, frame_skip=2, pad_history=True, shuffle=False))
    batches = list(loader)
    frames = np.concatenate([b["frame"].numpy() for b in batches])
    keys = [k for b in batches for k in b["key"]]
    assert loader.windows == len(keys) == len(set(keys)) == sum(EPISODE_FRAMES)
    # the first episode's first frames: history before frame 0 is frame 0 (frames 2 apart otherwise)
    assert frames[:6].tolist() == [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 1, 3], [0, 2, 4], [1, 3, 5]]


def test_shards_and_keys_select_windows_by_their_current_frame(dataset):
    cfg = dict(history=3, frame_skip=2, pad_history=True, shuffle=False, targets=(T.SPEED,))
    every = list(Loader(_cfg(dataset, **cfg)))
    frames_of = {k: f for b in every for k, f in zip(b["key"], b["frame"].tolist())}
    index = json.loads((dataset / "index.json").read_text())
    shard = index["shards"][1]                                  # an episode continues into it from shard 0
    sidecar = json.loads((dataset / shard["offsets"]).read_text())
    wanted = [s["key"] for s in sidecar["samples"]]
    for name in (shard["path"], Path(shard["path"]).name, Path(shard["path"]).stem):
        picked = list(Loader(_cfg(dataset, shards=(name,), **cfg)))
        keys = [k for b in picked for k in b["key"]]
        assert keys == wanted                                   # every sample of the shard, in shard order
    # history frames come from the previous shard: the same frames as in the whole split's windows
    assert all(f == frames_of[k] for b in picked for k, f in zip(b["key"], b["frame"].tolist()))
    assert frames_of[wanted[0]][0] < frames_of[wanted[0]][-1]   # its first window really reaches back
    some = [wanted[3], every[0]["key"][0]]
    picked = list(Loader(_cfg(dataset, keys=tuple(some), **cfg)))
    assert sorted(k for b in picked for k in b["key"]) == sorted(some)
    both = Loader(_cfg(dataset, shards=(shard["path"],), keys=(every[0]["key"][0],), **cfg))
    assert both.windows == len(wanted) + 1
    with pytest.raises(LoaderError, match=r"shards: train-000099 not among the \d+ shards of split 'train'"):
        Loader(_cfg(dataset, shards=("train-000099",), **cfg))
    with pytest.raises(LoaderError, match=r"keys: 'nope_000001' not among the frames of split 'train'"):
        Loader(_cfg(dataset, keys=("nope_000001",), **cfg))


def test_pin_memory_pins_images_too_or_is_a_no_op_without_cuda(dataset, monkeypatch):
    pinned = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self: pinned.append(self.shape) or self.clone())
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)       # as on a CUDA machine
    batch = next(iter(Loader(_cfg(dataset, pin_memory=True, targets=(T.SPEED,)))))
    assert tuple(batch[CAMERAS[0]].shape) in pinned and tuple(batch["targets.speed"].shape) in pinned
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    pinned.clear()
    next(iter(Loader(_cfg(dataset, pin_memory=True))))
    assert pinned == []


def test_only_requested_members_are_read(dataset, monkeypatch):
    from datakit.store.shards import ShardFile

    reads = []
    real = ShardFile.read
    monkeypatch.setattr(ShardFile, "read",
                        lambda self, o, n, what="data": reads.append((self.name, o, n)) or real(self, o, n, what))
    loader = Loader(_cfg(dataset, cameras=(CAMERAS[1],)))
    reads.clear()                                             # init probes one frame for the batch shapes
    list(loader)
    plan = loader._plan
    wanted = {(plan.where(row), o, n) for row, (o, n) in enumerate(plan.members.offset(CAMERAS[1]).tolist())}
    assert set(reads) == wanted and len(reads) == len(wanted) == 150


def test_one_read_per_frame_spans_its_members(dataset, monkeypatch):
    from datakit.store.shards import ShardFile

    cfg = _cfg(dataset, cameras=CAMERAS, seg=True, measurements=("speed",), shuffle=False)
    reads = []
    real = ShardFile.read
    monkeypatch.setattr(ShardFile, "read",
                        lambda self, o, n, what="data": reads.append(what) or real(self, o, n, what))
    loader = Loader(cfg)
    reads.clear()
    batches = list(loader)
    assert len(reads) == 150 and all(w.endswith(f"members {', '.join(CAMERAS)}, seg_front, json") for w in reads)
    raw = dataset.parent / "raw"
    b = batches[-1]
    episode, frame = b["key"][-1].rsplit("_", 1)
    img = cv2.cvtColor(cv2.imread(str(raw / episode / CAMERAS[3] / f"{frame}.jpg")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(b[CAMERAS[3]][-1, 0].numpy(), img.transpose(2, 0, 1))


def test_epoch_order_seed_and_workers(dataset):
    cfg = _cfg(dataset)
    a = Loader(cfg)
    first, second = list(a), list(a)                          # a full pass moves on to the next epoch
    assert sorted(_indices(first)) == list(range(150)) == sorted(_indices(second))
    assert _indices(first) != _indices(second)
    again = Loader(cfg)
    assert _same(list(again), first)
    two = Loader(_cfg(dataset, workers=2))
    assert _same(list(two), first)                            # the workers change nothing but speed
    assert _indices(list(Loader(_cfg(dataset, seed=1)))) != _indices(first)
    assert len(a) == len(first) == 19


@pytest.mark.parametrize("workers", [0, 2])
def test_reused_buffers_never_change_a_batch_still_referenced(dataset, workers):
    cfg = _cfg(dataset, cameras=(CAMERAS[0],), seg=True, workers=workers)
    held = list(Loader(cfg))                                  # every batch kept: no buffer is reused
    loader = Loader(cfg)
    kept_view = None
    streamed = []
    for n, b in enumerate(loader):                            # batches dropped as we go: buffers recycle
        if n == 1:
            kept_view = b[CAMERAS[0]][:, 0]                   # a view outlives its batch
            kept_copy = kept_view.clone()
        streamed.append({k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in b.items()})
    assert _same(streamed, held)
    assert torch.equal(kept_view, kept_copy)
    assert _same([{k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in b.items()} for b in loader],
                 list(Loader(_cfg(dataset, cameras=(CAMERAS[0],), seg=True, epoch=1))))


def test_resume_mid_epoch_equals_uninterrupted(dataset):
    cfg = _cfg(dataset, history=2, workers=2)
    full = Loader(cfg)
    reference = list(full) + list(full)                       # epochs 0 and 1
    run = Loader(cfg)
    it = iter(run)
    for _ in range(7):
        next(it)
    state = run.state_dict()
    del it
    resumed = Loader(_cfg(dataset, history=2, workers=1))
    resumed.load_state_dict(json.loads(json.dumps(state)))
    assert _same(list(resumed), reference[7:len(full)])
    assert _same(list(resumed), reference[len(full):])
    with pytest.raises(LoaderError, match="order: saved"):
        Loader(_cfg(dataset, history=2, seed=5)).load_state_dict(state)


def test_infinite_mode_runs_across_epochs_and_resumes(dataset):
    cfg = _cfg(dataset, infinite=True, batch_size=16, workers=2)
    loader = Loader(cfg)
    n = len(loader)
    it = iter(loader)
    stream = [next(it) for _ in range(2 * n + 3)]
    del it
    assert sorted(_indices(stream[n:2 * n])) == list(range(150))
    restart = Loader(cfg)
    it = iter(restart)
    for _ in range(n - 2):
        next(it)
    state = restart.state_dict()
    del it
    again = Loader(_cfg(dataset, infinite=True, batch_size=16, workers=1))
    again.load_state_dict(state)
    it = iter(again)
    assert _same([next(it) for _ in range(n + 5)], stream[n - 2:2 * n + 3])
    assert again.state_dict()["epoch"] == 2


def test_ranks_and_workers_equal_batches_even_when_units_are_few(dataset):
    # 4 ranks × 2 workers but only 3 batches per rank: no hang, equal counts, every window present.
    seen = []
    for rank in range(4):
        loader = Loader(_cfg(dataset, batch_size=16, rank=rank, world_size=4, workers=2))
        batches = list(loader)
        assert len(batches) == len(loader) == 3
        seen.extend(_indices(batches))
    assert set(seen) == set(range(150)) and len(seen) == 4 * 38


def _rank_main(rank: int, world: int, init: str, ds: str, out: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        loader = Loader(LoaderConfig(dataset=ds, batch_size=8, chunk_windows=4, shuffle_buffer=64, workers=2))
        batches = list(loader)
        Path(out, f"rank{rank}.json").write_text(json.dumps(
            {"len": len(loader), "batches": len(batches), "index": _indices(batches),
             "keys": [k for b in batches for k in b["key"]]}))
        dist.barrier()
    finally:
        dist.destroy_process_group()


def test_two_gloo_ranks_with_two_workers_are_disjoint_and_cover(dataset, tmp_path):
    import torch.multiprocessing as mp

    init = f"file://{tmp_path / 'rendezvous'}"
    mp.spawn(_rank_main, args=(2, init, str(dataset), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2))
    assert r0["batches"] == r0["len"] == r1["batches"] == r1["len"] == 10
    assert not set(r0["index"]) & set(r1["index"])
    assert sorted(r0["index"] + r1["index"]) == list(range(150))
    assert len(set(r0["keys"] + r1["keys"])) == 150


def test_truncated_shard_names_shard_and_sample(dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    shard = ds / "shards" / "train-000003.tar"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(ShardCorruptError, match=r"shards/train-000003\.tar: sample ep\d\d_\d{6} member rgb_front "
                                                r"at \[\d+, \d+\) lies outside the \d+-byte shard \(truncated\?\); "
                                                r"run `datakit verify`"):
        list(Loader(_cfg(ds, workers=2)))
    skipping = Loader(_cfg(ds, skip_corrupt=True, shuffle=False))
    with pytest.warns(UserWarning, match=r"skipped \d+ unreadable sample\(s\)"):
        batches = list(skipping)
    lost = skipping.skipped[0]
    assert 0 < len(lost) < 17
    assert all("train-000003.tar" in reason for _, reason in lost)
    assert len(_indices(batches)) + len(lost) == 150 and len(batches) == len(skipping)


def test_side_data_by_key(dataset):
    keys = [f"ep{i:02d}_{f:06d}" for i, n in enumerate(EPISODE_FRAMES) for f in range(n)]
    vectors = np.arange(len(keys) * 3, dtype=np.float32).reshape(-1, 3)
    side = ArraySideData(keys, vectors, name="mpn cache")
    batch = next(iter(Loader(_cfg(dataset, history=2), side={"mpn": side})))
    frame_keys = [[f"{k.rsplit('_', 1)[0]}_{f:06d}" for f in fr]
                  for k, fr in zip(batch["key"], batch["frame"].tolist())]
    expected = np.stack([vectors[[keys.index(k) for k in row]] for row in frame_keys])
    assert batch["mpn"].shape == (8, 2, 3) and np.array_equal(batch["mpn"].numpy(), expected)
    partial = ArraySideData(keys[1:], vectors[1:], name="mpn cache")
    with pytest.raises(MissingKeyError, match=r"side data 'mpn': mpn cache: no vector for sample key 'ep00_000000'"):
        list(Loader(_cfg(dataset, shuffle=False), side={"mpn": partial}))

    class GetOnly:                        # a store without bind(): looked up by key, batch by batch
        def get(self, ks):
            return side.get(ks)
    by_key = next(iter(Loader(_cfg(dataset, history=2), side={"mpn": GetOnly()})))
    assert np.array_equal(by_key["mpn"].numpy(), batch["mpn"].numpy())


def test_remote_url_matches_local(dataset, tmp_path):
    import fsspec

    fs = fsspec.filesystem("memory")
    for p in dataset.rglob("*"):
        if p.is_file():
            fs.pipe(f"/ds/{p.relative_to(dataset).as_posix()}", p.read_bytes())
    remote = Loader(_cfg("memory:///ds", cache_dir=str(tmp_path / "cache"), cameras=(CAMERAS[3],)))
    local = Loader(_cfg(dataset, cameras=(CAMERAS[3],)))
    assert _same(list(remote), list(local))


def test_preprocessing_and_fingerprint(dataset):
    pre = Preprocess(color="gray", crop=(4, 0, 24, 32), resize=(12, 16), rotate=90, mean=0.5, std=0.25)
    loader = Loader(_cfg(dataset, preprocess=pre, shuffle=False))
    b = next(iter(loader))
    assert b[CAMERAS[0]].shape == (8, 1, 1, 16, 12) and b[CAMERAS[0]].dtype == torch.float32
    raw = cv2.imread(str(dataset.parent / "raw" / "ep00" / CAMERAS[0] / "000000.jpg"), cv2.IMREAD_GRAYSCALE)
    ref = np.rot90(cv2.resize(raw[4:28], (16, 12), interpolation=cv2.INTER_AREA))
    assert np.allclose(b[CAMERAS[0]][0, 0, 0].numpy(), (ref / 255.0 - 0.5) / 0.25, atol=1e-5)
    assert loader.fingerprint == pre.fingerprint() == _cfg(dataset, preprocess=pre, batch_size=3).fingerprint()


def test_config_errors_and_warning(dataset):
    with pytest.raises(ConfigError, match="cameras: rgb_top unknown"):
        LoaderConfig(dataset="x", cameras=("rgb_top",))
    with pytest.raises(ConfigError, match="targets: wheels unknown"):
        LoaderConfig(dataset="x", targets=("wheels",))
    with pytest.raises(ConfigError, match="history: expected an integer in 1..64, got 0"):
        LoaderConfig(dataset="x", history=0)
    with pytest.raises(ConfigError, match="nothing to load"):
        LoaderConfig(dataset="x", cameras=())
    with pytest.raises(ConfigError, match="rank/world_size: give both"):
        LoaderConfig(dataset="x", rank=1)
    with pytest.warns(UserWarning, match="shuffle_buffer=32 holds fewer than 8 episode chunks"):
        LoaderConfig(dataset="x", shuffle_buffer=32, chunk_windows=16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        LoaderConfig(dataset="x", shuffle_buffer=32, chunk_windows=16, shuffle=False)
    with pytest.raises(ConfigError, match=r"measurements: 'control' is not a numeric field.*control\.brake"):
        Loader(_cfg(dataset, measurements=("control",)))
    with pytest.raises(LoaderError, match="no window of 41 frames"):
        Loader(_cfg(dataset, history=41))
    cfg = _cfg(dataset, preprocess=Preprocess(resize=(8, 8)))
    assert LoaderConfig.from_dict(cfg.to_dict()) == cfg


def test_offsets_beyond_the_shard_are_skipped_with_skip_corrupt_not_a_memory_error(dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    side = ds / "shards" / "train-000002.offsets.json"
    doc = json.loads(side.read_text())
    for member in doc["samples"][3]["members"]:
        doc["samples"][3]["members"][member] = [10**15, 10**12]            # what a damaged sidecar says
    side.write_text(json.dumps(doc))
    with pytest.raises(ShardCorruptError, match=r"at \[1000000000000000, 1001000000000000\) lies outside the "
                                                r"\d+-byte shard"):
        list(Loader(_cfg(ds, shuffle=False)))
    skipping = Loader(_cfg(ds, skip_corrupt=True, shuffle=False))
    with pytest.warns(UserWarning, match=r"skipped \d+ unreadable sample\(s\)"):
        batches = list(skipping)
    assert 0 < len(skipping.skipped[0]) and len(_indices(batches)) + len(skipping.skipped[0]) == 150
