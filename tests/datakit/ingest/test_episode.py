"""Tests of datakit.ingest.episode: the sample JSON built around each measurement's one encoding, the content
digest and the spill files workers hand samples over with."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.formats.native import NativeReader
from datakit.ingest.episode import _SAMPLE_JSON, DIGEST_PREFIX, _sample_json, _unspill, content_digest, record_json
from datakit.schema import DATASET_SCHEMA_VERSION, S
from datakit.store.shards import encode_sample
from tests.datakit.factories import make_measurement, write_native_episode

_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=False,
                  allow_infinity=False), st.text(max_size=5), st.sampled_from(["NaN", "Infinity", "é\u2028\"\\"]))
_records = st.dictionaries(st.text(max_size=6), st.recursive(_leaf, lambda inner: st.lists(inner, max_size=3)
                                                             | st.dictionaries(st.text(max_size=3), inner, max_size=3),
                                                             max_leaves=10), max_size=6)


def _document(key: str, episode: str, frame: int, m: object, tgt: object) -> bytes:
    """The sample JSON as ingest encoded it before each measurement was encoded once: the whole document in one call."""
    return _SAMPLE_JSON.encode({S.SCHEMA_VERSION: DATASET_SCHEMA_VERSION, S.KEY: key, S.EPISODE: episode,
                                S.FRAME: frame, S.MEASUREMENT: m, S.TARGETS: tgt}).encode()


@settings(max_examples=200, deadline=None)
@given(_records, _records, st.text(max_size=8), st.integers(0, 99_999_999))
def test_the_spliced_sample_json_is_byte_identical_to_encoding_the_document(m, tgt, episode, frame):
    key = f"{episode}_{frame:06d}"
    assert _sample_json(key, episode, frame, record_json(m), tgt) == _document(key, episode, frame, m, tgt)


def test_a_non_finite_number_still_refuses_the_sample():
    m = make_measurement(3, np.random.default_rng(0))
    for bad in (math.nan, math.inf):
        record = record_json({**m, "speed": bad})
        with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
            _sample_json("e_000003", "e", 3, record, {})
        with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
            _document("e_000003", "e", 3, {**m, "speed": bad}, {})


def test_the_digest_ignores_whitespace_but_not_key_order(tmp_path: Path):
    folder = write_native_episode(tmp_path, "ep", frames=3, size=16)
    reader = NativeReader()
    first = content_digest(reader.read_episode(tmp_path, "ep"))
    assert first.startswith(DIGEST_PREFIX) and len(first) == len(DIGEST_PREFIX) + 64
    m = folder / "measurements" / "000001.json"
    record = json.loads(m.read_text())
    m.write_text(json.dumps(record, indent=3))
    assert content_digest(reader.read_episode(tmp_path, "ep")) == first
    m.write_text(json.dumps(dict(reversed(list(record.items())))))
    assert content_digest(reader.read_episode(tmp_path, "ep")) != first


def test_a_spill_file_maps_back_to_the_same_samples(tmp_path: Path):
    import os

    from datakit.ingest.episode import EpisodeResult
    from datakit.store.shards import write_all

    samples = [encode_sample(f"e_{i:06d}", [("rgb_front.jpg", bytes([i]) * (700 * i + 1)), ("json", b"{}")])
               for i in range(5)]
    path = tmp_path / ".spill-1-e.partial"
    index, offset = [], 0
    for s in samples:
        index.append((s.key, offset, len(s.blob), s.members))
        offset += len(s.blob)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    write_all(fd, [s.blob for s in samples])
    os.close(fd)
    res = EpisodeResult(episode="e", source="", meta={}, frames_seen=5, samples=[], rows=[], quarantine=[], stats={},
                        spill=(str(path), index))
    back = _unspill(res).samples
    assert not path.exists() and res.spill is None
    assert [(s.key, bytes(s.blob), s.members) for s in back] == [(s.key, s.blob, s.members) for s in samples]
