"""Bounded JSON from untrusted bytes (size, nesting, 64-bit integers, gzip inflation), and the one atomic
writer/reader pair: links replaced, never written through; FIFOs refused; damage named."""

from __future__ import annotations

import gzip
import json
import os
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import CacheCorruptError, ConfigError, InputNotFoundError
from datakit.limits import LimitExceeded, Limits, read_bytes_limited
from datakit.safejson import (
    JSONDecodeProblem,
    finite_json,
    inflate,
    parse_json,
    read_json,
    read_json_file,
    tree_problem,
    write_json_atomic,
)

SMALL = Limits(max_json_bytes=4096, max_json_depth=8)
WIDE = Limits(max_json_bytes=2**20, max_json_depth=8)


@pytest.mark.parametrize("text, message", [
    ("[" * 100_000 + "]" * 100_000, "nests deeper than max_json_depth (8 levels)"),     # the C parser's own limit
    ("[" * 20 + "]" * 20, "nests deeper than max_json_depth (8 levels)"),                # under it, over ours
    ('{"frame": ' + str(2**63) + "}", "holds an integer beyond 64 bits"),
    ('{"x": ' + "9" * 4000 + "}", "holds an integer beyond 64 bits"),
    ('{"x": ' + "9" * 5000 + "}", "holds an integer of more than 4300 digits, beyond 64 bits"),
    ("{" + '"a": 1, ' * 1000 + '"b": 2}', "7.8 KiB, larger than max_json_bytes (4 KiB); not read"),
    ('{"a": ', "not valid JSON (Expecting value at line 1 column 7)"),
    (b"\xff\xfe{}", "not UTF-8 text"),
])
def test_each_hostile_document_is_a_problem_naming_source_and_limit(text: str | bytes, message: str) -> None:
    with pytest.raises(JSONDecodeProblem, match="^m.json: " + message.replace("(", r"\(").replace(")", r"\)")):
        limits = SMALL if "max_json_bytes" in message else WIDE
        parse_json(text.encode() if isinstance(text, str) else text, "m.json", limits)


def test_in_limit_documents_parse_with_nan_and_64_bit_integers() -> None:
    value = parse_json(b'{"a": [1, NaN], "b": -9223372036854775807, "c": {"d": [[[1]]]}}', "m", SMALL)
    assert value["b"] == -(2**63 - 1) and value["c"]["d"] == [[[1]]]
    assert not finite_json(value) and finite_json({"a": [1.0, {"b": 2}]})
    assert tree_problem([[[[1]]]], 3) == "nests deeper than max_json_depth (3 levels)"


def test_inflate_stops_at_the_limit_without_inflating_the_rest() -> None:
    bomb = gzip.compress(b"\0" * (64 << 20), 9)               # 64 MiB of zeros in ~64 KiB
    assert len(bomb) < 100_000
    with pytest.raises(JSONDecodeProblem, match=r"^g: inflates to more than max_json_bytes \(1 MiB\); not read"):
        inflate(bomb, 1 << 20, "g")
    two = gzip.compress(b"[1,", mtime=0) + gzip.compress(b"2]", mtime=0) + b"\0" * 7      # members + zero padding
    assert inflate(two, 100, "g") == b"[1,2]"


@pytest.mark.parametrize("data, message", [
    (b"\x1f\x8b\x08\x00" + bytes(range(200)), "gzip data is corrupt"),
    (gzip.compress(b'{"a": 1}', mtime=0)[:-6], "gzip data is truncated"),
    (gzip.compress(b'{"a": 1}', mtime=0) + b"junk", "4 bytes of garbage after the gzip data"),
], ids=["corrupt", "truncated", "trailing"])
def test_corrupt_truncated_or_trailed_gzip_is_a_problem(data: bytes, message: str) -> None:
    with pytest.raises(JSONDecodeProblem, match=f"^g: {message}"):
        inflate(data, 1 << 20, "g")


def test_files_are_refused_by_size_before_reading(tmp_path: Path) -> None:
    big = tmp_path / "big.json"
    big.write_bytes(b" " * 5000 + b"{}")
    with pytest.raises(JSONDecodeProblem, match=r"^big.json: 4.9 KiB, larger than max_json_bytes \(4 KiB\); not read"):
        read_json_file(big, "big.json", SMALL)
    with pytest.raises(LimitExceeded, match=r"^b: 4.9 KiB, larger than max_member_bytes \(1 KiB\); not read"):
        read_bytes_limited(big, 1024, "b")
    (tmp_path / "z.json").write_bytes(gzip.compress(b'{"a": [1, 2]}'))
    assert read_json_file(tmp_path / "z.json", "z", SMALL) == {"a": [1, 2]}


def test_reads_ask_for_the_file_size_not_the_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    small = tmp_path / "s.bin"
    small.write_bytes(b"x" * 3000)
    assert read_bytes_limited(small, 2**40, "s") == b"x" * 3000     # a read of the limit would need 1 TiB
    assert read_bytes_limited(small, 3000, "s") == b"x" * 3000      # exactly at the limit
    import datakit.limits as limits

    real_fstat = limits.os.fstat

    class Stale:                                   # the file grew after fstat looked at it
        def __init__(self, fd: int) -> None:
            st = real_fstat(fd)
            self.st_size, self.st_mode = st.st_size - 1000, st.st_mode
    monkeypatch.setattr(limits.os, "fstat", Stale)
    assert read_bytes_limited(small, 1 << 20, "s") == b"x" * 3000
    with pytest.raises(LimitExceeded, match=r"^s: larger than max_member_bytes \(2.4 KiB\); not read"):
        read_bytes_limited(small, 2500, "s")


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_give_a_value_or_a_problem_never_another_error(data: bytes) -> None:
    for blob in (data, gzip.compress(data), b"\x1f\x8b" + data, zlib.compress(data)):
        try:
            parse_json(blob, "f", SMALL)
        except JSONDecodeProblem:
            pass
        try:
            inflate(blob, 4096, "f")
        except JSONDecodeProblem:
            pass


@settings(max_examples=100, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
                    max_leaves=30))
def test_any_json_value_round_trips_or_is_refused_for_its_shape(value: object) -> None:
    text = json.dumps(value)
    try:
        assert json.dumps(parse_json(text, "f", Limits(max_json_depth=6))) == text
    except JSONDecodeProblem as e:
        assert "nests deeper" in str(e) or "beyond 64 bits" in str(e) or "more than 4300 digits" in str(e)


_tricky = st.text(alphabet='[]{}"\\,:0123456789.eE-\n\u00e9', max_size=8)    # what the text check must see through
_nested = st.recursive(st.one_of(st.integers(-2**70, 2**70), st.floats(allow_nan=False), st.text(max_size=4), _tricky,
                                 st.integers(10**17, 10**20), st.floats(1e-3, 1e-2)),
                       lambda inner: st.one_of(st.lists(inner, max_size=3),
                                               st.dictionaries(st.text(max_size=3) | _tricky, inner, max_size=3)),
                       max_leaves=40)


@settings(max_examples=300, deadline=None)
@given(_nested, st.integers(1, 12), st.booleans())
def test_the_text_shortcut_never_hides_a_tree_problem(value, depth, ascii_only) -> None:
    from datakit.safejson import _plainly_within

    text = json.dumps(value, ensure_ascii=ascii_only)
    if _plainly_within(text, depth):
        assert tree_problem(value, depth) is None
    problem = tree_problem(value, depth)
    try:
        assert parse_json(text, "f", Limits(max_json_depth=depth)) == value and problem is None
    except JSONDecodeProblem as e:
        assert problem is not None and str(e) == f"f: {problem}"


# ---- the one writer/reader pair ---------------------------------------------------------------------

def test_write_then_read_round_trips_and_nan_is_null_or_refused(tmp_path: Path) -> None:
    doc = {"a": [1, 2.5, "é"], "b": {"c": None}}
    data = write_json_atomic(tmp_path / "x.json", doc)
    assert (tmp_path / "x.json").read_bytes() == data and json.loads(data) == doc == read_json(tmp_path / "x.json", "x")
    compact = json.dumps(doc, separators=(",", ":")).encode() + b"\n"
    assert write_json_atomic(tmp_path / "c.json", doc, indent=None) == compact
    write_json_atomic(tmp_path / "n.json", {"mean": float("nan")})
    assert read_json(tmp_path / "n.json", "n") == {"mean": None}                  # a mean over nothing
    with pytest.raises(ValueError, match=r"r\.json: not written, a value is NaN or infinite"):
        write_json_atomic(tmp_path / "r.json", {"a": float("inf")}, nan="refuse")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "n.json", "x.json"]   # no temporary left


def test_the_writer_replaces_a_link_and_never_writes_through_it(tmp_path: Path) -> None:
    user = tmp_path / "users-file.txt"
    user.write_text("precious")
    (tmp_path / "out.json").symlink_to(user)
    write_json_atomic(tmp_path / "out.json", {"a": 1})
    assert user.read_text() == "precious" and not (tmp_path / "out.json").is_symlink()
    tmp = tmp_path / f"out.json.{os.getpid()}.partial"              # a link planted at the temporary name too
    tmp.symlink_to(user)
    write_json_atomic(tmp_path / "out.json", {"a": 2})
    assert user.read_text() == "precious" and read_json(tmp_path / "out.json", "out") == {"a": 2}


@pytest.mark.parametrize("content, message", [
    ('{"a": NaN}', r"holds NaN, which datakit never writes"),
    ('{"a": 1', r"not valid JSON .*\(the run's config\); truncated or edited\?"),
    ("[" * 100 + "]" * 100, r"nests deeper than max_json_depth"),
])
def test_read_json_names_the_file_and_what_it_is(tmp_path: Path, content: str, message: str) -> None:
    (tmp_path / "config.json").write_text(content)
    with pytest.raises(ConfigError, match=message):
        read_json(tmp_path / "config.json", "the run's config")


def test_read_json_refuses_a_fifo_instead_of_hanging_and_names_a_missing_file(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "metrics.json")
    with pytest.raises(ConfigError, match=r"metrics\.json: cannot read the summary \(not a regular file"):
        read_json(tmp_path / "metrics.json", "the summary")
    with pytest.raises(InputNotFoundError, match=r"gone\.json: missing \(the summary\)"):
        read_json(tmp_path / "gone.json", "the summary")
    with pytest.raises(CacheCorruptError, match="cannot read the summary"):
        read_json(tmp_path / "metrics.json", "the summary", error=CacheCorruptError)

