"""Tests of datakit.store.shards: deterministic tar bytes, sidecar offsets, crash safety, readers."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pytest
import webdataset as wds
from hypothesis import given, settings, strategies as st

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


@settings(max_examples=60, deadline=None)
@given(key=st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=60),
       members=st.dictionaries(st.text(alphabet="abcdefghij_.", min_size=1, max_size=20), st.binary(max_size=1100),
                               min_size=1, max_size=4))
def test_encoded_sample_is_what_tarfile_writes(key: str, members: dict[str, bytes]) -> None:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for suffix, data in members.items():
            info = tarfile.TarInfo(f"{key}.{suffix}")
            info.size, info.mode, info.mtime = len(data), 0o644, 0
            tar.addfile(info, io.BytesIO(data))
    sample = encode_sample(key, list(members.items()))
    assert sample.blob == buf.getvalue()[:len(sample.blob)] and len(buf.getvalue()) >= len(sample.blob) + 1024
    for suffix, (offset, size) in sample.members.items():
        assert sample.blob[offset:offset + size] == members[suffix]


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


# ---- damaged sidecars ---------------------------------------------------------------

def _one_shard(tmp_path: Path) -> Path:
    return Path(write_shard(tmp_path / "t.tar", [(f"ep_{i:06d}", [("rgb_front.jpg", b"\xff\xd8" + bytes([i]) * 300),
                                                                  ("json", b'{"i": %d}' % i)]) for i in range(3)]).path)


@pytest.mark.parametrize("where, message", [
    ([1e15, 1e12], "member 'json' must be \\[offset, size\\], two integers >= 0, "
                   "got \\[1000000000000000.0, 1000000000000.0\\]"),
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
    first, second = doc["samples"][0], doc["samples"][1]
    first["members"], second["members"] = second["members"], first["members"]
    side.write_text(json.dumps(doc))
    with ShardFile(shard) as f:
        f.check_headers(f.samples[2])                                       # untouched: fine
        with pytest.raises(ShardCorruptError, match=r"the offsets sidecar puts sample ep_000000 member rgb_front\.jpg "
                                                    r"\(302 bytes\) at byte \d+, but the tar header there is "
                                                    r"'ep_000001\.rgb_front\.jpg' \(302 bytes\)"):
            f.check_headers(f.samples[0])


def test_write_all_continues_partial_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from datakit.store import shards as shards_module
    from datakit.store.shards import write_all

    real = os.writev

    def stingy(fd: int, buffers: list) -> int:     # the kernel may write less than it is given
        return real(fd, [bytes(buffers[0][:7])])
    monkeypatch.setattr(shards_module.os, "writev", stingy)
    parts = [b"a" * 20, b"", memoryview(b"0123456789")[2:9], b"z" * 3]
    path = tmp_path / "w.bin"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    try:
        assert write_all(fd, parts) == 30
    finally:
        os.close(fd)
    assert path.read_bytes() == b"a" * 20 + b"2345678" + b"zzz"


def test_closing_shards_together_gives_what_closing_each_gives(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from datakit.store import shards as shards_module
    from datakit.store.shards import close_shards

    def fill(folder: Path) -> list[ShardWriter]:
        folder.mkdir()
        writers = [ShardWriter(folder / f"{split}-000000.tar", split=split, root=folder) for split in ("train", "val")]
        for w, n in zip(writers, (3, 2)):
            w.add_run([encode_sample(f"k{i}", [("json", b"{}" * (i + 1))]) for i in range(n)], episode="e")
        return writers
    alone = [w.close() for w in fill(tmp_path / "alone")]
    synced: list[int] = []
    real = shards_module.os.fsync
    monkeypatch.setattr(shards_module.os, "fsync", lambda fd: (synced.append(fd), real(fd))[1])
    together = close_shards(fill(tmp_path / "together"))
    assert [i.to_dict() for i in together] == [i.to_dict() for i in alone]
    assert len(synced) == 3                  # both tars, and their directory once
    for info in together:
        data = (tmp_path / "together" / info.path).read_bytes()
        assert data == (tmp_path / "alone" / info.path).read_bytes() and hashlib.sha256(data).hexdigest() == info.sha256
        assert (tmp_path / "together" / info.offsets).read_bytes() == (tmp_path / "alone" / info.offsets).read_bytes()
    assert not list((tmp_path / "together").glob("*" + PARTIAL_SUFFIX))

    def failing(fd: int) -> None:
        raise OSError(5, "Input/output error")
    monkeypatch.setattr(shards_module.os, "fsync", failing)
    with pytest.raises(OSError, match="Input/output error"):
        close_shards(fill(tmp_path / "failing"))
    assert not list((tmp_path / "failing").glob("*.tar"))     # nothing renamed that is not durable


@pytest.mark.parametrize("fsync", [True, False])
def test_durable_shards_start_their_writeback_as_they_are_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  fsync: bool) -> None:
    from datakit.store import shards as shards_module

    advised: list[tuple[int, int]] = []
    monkeypatch.setattr(shards_module, "_START_WRITEBACK", lambda fd, start, n, advice: advised.append((start, n)))
    w = ShardWriter(tmp_path / "train-000000.tar", fsync=fsync)
    first = [encode_sample("a", [("json", b"{}")]), encode_sample("b", [("json", b"[]" * 300)])]
    w.add_run(first, episode="e")
    w.add(encode_sample("c", [("json", b"1")]), episode="e")
    info = w.close()
    sizes = [len(s.blob) for s in first]
    assert advised == ([(0, sum(sizes)), (sum(sizes), info.bytes - 1024 - sum(sizes))] if fsync else [])


def test_hashing_in_a_thread_gives_the_same_shard(tmp_path: Path) -> None:
    infos = []
    for threaded in (False, True):
        w = ShardWriter(tmp_path / f"{threaded}-000000.tar", hash_in_thread=threaded, root=tmp_path)
        for i in range(4):
            w.add_run([encode_sample(f"k{i}_{j}", [("json", bytes([i, j]) * 3000)]) for j in range(3)], episode=f"e{i}")
        infos.append(w.close())
    assert infos[0].sha256 == infos[1].sha256 == hashlib.sha256((tmp_path / infos[1].path).read_bytes()).hexdigest()
    aborted = ShardWriter(tmp_path / "x-000000.tar", hash_in_thread=True)
    aborted.add(encode_sample("k", [("json", b"{}")]))
    aborted.abort()
    assert not aborted._sha._thread.is_alive() and not list(tmp_path.glob("x-*"))
