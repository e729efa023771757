"""Tests of datakit.store.shards: deterministic tar bytes, sidecar offsets, crash safety, readers."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pytest
import webdataset as wds
from hypothesis import given, settings
from hypothesis import strategies as st

from datakit.errors import ShardCorruptError
from datakit.store.shards import (
    PARTIAL_SUFFIX,
    ShardCache,
    ShardFile,
    ShardWriter,
    encode_sample,
    load_offsets,
    offsets_path,
    read_shard,
    tar_header,
    write_shard,
)


def _samples(n: int = 5) -> list[tuple[str, list[tuple[str, bytes]]]]:
    return [(f"ep_{i:06d}", [("rgb_front.jpg", bytes([i]) * (100 + 37 * i)),
                             ("seg_front.png", b"\x89PNG" + bytes(i)),
                             ("json", json.dumps({"i": i}).encode())]) for i in range(n)]


@settings(max_examples=40, deadline=None)
@given(name=st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_.-", min_size=1, max_size=100),
       size=st.integers(0, 8**11 - 1))
def test_tar_header_equals_tarfile(name: str, size: int) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime = size, 0o644, 0
    assert tar_header(name, size) == info.tobuf(tarfile.USTAR_FORMAT)


def test_tar_header_rejects_long_name_and_size() -> None:
    with pytest.raises(ValueError, match="longer than 100 bytes"):
        tar_header("x" * 101, 1)
    with pytest.raises(ValueError, match="does not fit a ustar header"):
        tar_header("x", 8**11)


def test_encode_sample_rejects_dotted_key_and_repeated_member() -> None:
    with pytest.raises(ValueError, match="must not contain '.'"):
        encode_sample("a.b", [("json", b"{}")])
    with pytest.raises(ValueError, match="given twice"):
        encode_sample("a", [("json", b"{}"), ("json", b"{}")])


def test_round_trip_tarfile_webdataset_and_offsets(tmp_path: Path) -> None:
    path = tmp_path / "train-000000.tar"
    samples = _samples()
    info = write_shard(path, samples, split="train")
    data = path.read_bytes()
    assert info.samples == 5 and info.bytes == len(data) == path.stat().st_size
    assert info.sha256 == hashlib.sha256(data).hexdigest()

    # plain tarfile: names in order, exact bytes, deterministic headers, data offsets = sidecar
    offsets = load_offsets(path)
    with tarfile.open(path) as tar:
        members = tar.getmembers()
        assert [m.name for m in members] == [f"{k}.{s}" for k, ms in samples for s, _ in ms]
        for m in members:
            assert (m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) == (0, 0, 0, "", "", 0o644)
        by_name = {m.name: m for m in members}
        for (key, ms), entry in zip(samples, offsets):
            assert entry["key"] == key
            for suffix, payload in ms:
                m = by_name[f"{key}.{suffix}"]
                assert tar.extractfile(m).read() == payload
                assert entry["members"][suffix] == [m.offset_data, len(payload)]

    # plain webdataset
    got = [s for s in wds.WebDataset(str(path), shardshuffle=False)]
    assert [s["__key__"] for s in got] == [k for k, _ in samples]
    for s, (_, ms) in zip(got, samples):
        for suffix, payload in ms:
            assert s[suffix] == payload

    # our readers: sequential (tarfile walk) and by offsets (pread)
    assert [(k, m) for k, m in read_shard(path)] == [(k, dict(ms)) for k, ms in samples]
    with ShardFile(path) as r:
        assert len(r) == 5 and r.keys == [k for k, _ in samples]
        assert r.read_member("ep_000003", "json") == b'{"i": 3}'
        assert r[2] == dict(samples[2][1]) == r.read_sample("ep_000002")
        assert r.position("ep_000004") == 4
        o, n = offsets[1]["members"]["rgb_front.jpg"]
        assert r.read(o, n) == samples[1][1][0][1]
        assert list(r) == [(k, dict(ms)) for k, ms in samples]
        with pytest.raises(KeyError):
            r.read_sample("ep_000009")


def test_shard_cache_keeps_at_most_max_open(tmp_path: Path) -> None:
    paths = [tmp_path / f"c{i}.tar" for i in range(3)]
    for i, p in enumerate(paths):
        write_shard(p, _samples(i + 1))
    opened: list[str] = []
    cache = ShardCache(lambda name: opened.append(name) or ShardFile(Path(name)), max_open=2)
    first = cache.get(str(paths[0]))
    assert cache.get(str(paths[0])) is first and len(cache._files) == 1
    cache.get(str(paths[1]))
    cache.get(str(paths[0]))                   # most recently used: paths[1] is now the oldest
    cache.get(str(paths[2]))
    assert list(cache._files) == [str(paths[0]), str(paths[2])] and first._fd >= 0
    cache.get(str(paths[1]))
    assert opened == [str(paths[0]), str(paths[1]), str(paths[2]), str(paths[1])]
    assert cache.get(str(paths[1])).read_sample("ep_000001") == dict(_samples(2)[1][1])
    import pickle

    assert pickle.loads(pickle.dumps(ShardCache(max_open=3)))._files == {}
    cache.close()
    assert not cache._files and first._fd == -1


def test_shards_are_byte_identical(tmp_path: Path) -> None:
    a = write_shard(tmp_path / "a.tar", _samples())
    b = write_shard(tmp_path / "b.tar", _samples())
    assert (tmp_path / "a.tar").read_bytes() == (tmp_path / "b.tar").read_bytes()
    assert a.sha256 == b.sha256
    assert offsets_path(tmp_path / "a.tar").name == "a.offsets.json"


def test_writer_uses_temporary_name_until_closed(tmp_path: Path) -> None:
    path = tmp_path / "train-000001.tar"
    w = ShardWriter(path, split="train", root=tmp_path)
    w.add(encode_sample("k", [("json", b"{}")]), episode="e")
    assert not path.exists() and not offsets_path(path).exists()
    assert (tmp_path / ("train-000001.tar" + PARTIAL_SUFFIX)).exists()
    info = w.close()
    assert path.exists() and offsets_path(path).exists()
    assert not list(tmp_path.glob("*" + PARTIAL_SUFFIX))
    assert info.path == "train-000001.tar" and info.episodes == ["e"]
    assert info.offsets == "train-000001.offsets.json"


def test_failure_inside_writer_leaves_nothing_under_final_name(tmp_path: Path) -> None:
    path = tmp_path / "x.tar"
    with pytest.raises(RuntimeError):
        with ShardWriter(path) as w:
            w.add(encode_sample("k", [("json", b"{}")]))
            raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("where", ["mid_data", "member_boundary", "end_blocks"])
def test_truncated_shard_is_reported(tmp_path: Path, where: str) -> None:
    path = tmp_path / "t.tar"
    write_shard(path, _samples())
    data = path.read_bytes()
    boundary = load_offsets(path)[3]["members"]["rgb_front.jpg"][0] - 512   # a header starts here
    cut = {"mid_data": len(data) // 2 + 100, "member_boundary": boundary, "end_blocks": len(data) - 1024}[where]
    path.write_bytes(data[:cut])
    with pytest.raises(ShardCorruptError, match="t.tar: unreadable tar"):
        list(read_shard(path))
    if where == "end_blocks":
        return
    with ShardFile(path) as r:
        with pytest.raises(ShardCorruptError,
                           match=r"t\.tar: sample ep_000004 member rgb_front\.jpg at \[\d+, \d+\) lies outside the "
                                 r"\d+-byte shard \(truncated\?\)"):
            r.read_member("ep_000004", "rgb_front.jpg")
        with pytest.raises(ShardCorruptError, match=r"t\.tar: sample ep_000004 at .*truncated"):
            r.read_sample("ep_000004")


def test_missing_or_bad_sidecar_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "s.tar"
    write_shard(path, _samples(1))
    offsets_path(path).write_text("{nope")
    with pytest.raises(ShardCorruptError, match="s.offsets.json: malformed offsets sidecar"):
        load_offsets(path)
    offsets_path(path).unlink()
    with pytest.raises(ShardCorruptError, match="offsets sidecar missing for shard s.tar"):
        ShardFile(path).read_sample("ep_000000")
    with pytest.raises(ShardCorruptError, match=r"gone\.tar: cannot open shard \(No such file"):
        ShardFile(tmp_path / "gone.tar")


def test_webdataset_reads_in_memory_stream(tmp_path: Path) -> None:
    # independent check that the bytes are a valid tar stream (no seeking needed)
    path = tmp_path / "m.tar"
    write_shard(path, _samples(2))
    with tarfile.open(fileobj=io.BytesIO(path.read_bytes()), mode="r|") as tar:
        assert [m.name for m in tar][-1] == "ep_000001.json"


# ---- damaged sidecars (issue 13 §3, §5) ---------------------------------------------------------------

def _one_shard(tmp_path: Path) -> Path:
    return Path(write_shard(tmp_path / "t.tar", [(f"ep_{i:06d}", [("rgb_front.jpg", b"\xff\xd8" + bytes([i]) * 300),
                                                                  ("json", b'{"i": %d}' % i)]) for i in range(3)]).path)


@pytest.mark.parametrize("where, message", [
    ([1e15, 1e12], "member 'json' must be \\[offset, size\\], two integers >= 0, got \\[1000000000000000.0, 1000000000000.0\\]"),
    ([-1, 5], "member 'json' must be \\[offset, size\\], two integers >= 0, got \\[-1, 5\\]"),
    ("oops", "member 'json' must be \\[offset, size\\], two integers >= 0, got 'oops'"),
])
def test_a_malformed_sidecar_entry_is_refused_when_loaded(tmp_path: Path, where: object, message: str) -> None:
    shard = _one_shard(tmp_path)
    side = offsets_path(shard)
    doc = json.loads(side.read_text())
    doc["samples"][1]["members"]["json"] = where
    side.write_text(json.dumps(doc))
    with pytest.raises(ShardCorruptError, match=r"t\.offsets\.json: malformed offsets sidecar \(sample 1: " + message):
        load_offsets(shard)


def test_reads_are_checked_against_the_shard_size_before_reading(tmp_path: Path) -> None:
    shard = _one_shard(tmp_path)
    with ShardFile(shard) as f:
        with pytest.raises(ShardCorruptError, match=r"data at \[1000000000000000, 1001000000000000\) lies outside "
                                                    r"the \d+-byte shard \(truncated\?\)"):
            f.read(10**15, 10**12)
        with pytest.raises(ShardCorruptError, match="lies outside"):
            f.read(-5, 10)


def test_swapped_offsets_are_caught_by_the_tar_headers(tmp_path: Path) -> None:
    shard = _one_shard(tmp_path)
    side = offsets_path(shard)
    doc = json.loads(side.read_text())
    doc["samples"][0]["members"], doc["samples"][1]["members"] = doc["samples"][1]["members"], doc["samples"][0]["members"]
    side.write_text(json.dumps(doc))
    with ShardFile(shard) as f:
        f.check_headers(f.samples[2])                                       # untouched: fine
        with pytest.raises(ShardCorruptError, match=r"the offsets sidecar puts sample ep_000000 member rgb_front\.jpg "
                                                    r"\(302 bytes\) at byte \d+, but the tar header there is "
                                                    r"'ep_000001\.rgb_front\.jpg' \(302 bytes\)"):
            f.check_headers(f.samples[0])
