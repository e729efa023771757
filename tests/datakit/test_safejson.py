"""Bounded JSON from untrusted bytes: size, nesting, 64-bit integers, gzip inflation (issue 13 §3, §4)."""

from __future__ import annotations

import gzip
import json
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datakit.limits import Limits, LimitExceeded, read_bytes_limited
from datakit.safejson import JSONDecodeProblem, finite_json, inflate, parse_json, read_json_file, tree_problem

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
