"""Hostile input for the readers' fuzz tests: arbitrary JSON values, and one check that a
reader, the shared validator and the per-episode ingest step turn whatever they are given into
problem records, never an exception."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hypothesis import strategies as st

from datakit.formats.base import Reader
from datakit.ingest.episode import EpisodeResult, process_episode
from datakit.ingest.targets import TargetsConfig
from datakit.ingest.validation import ValidationConfig, validate_episode
from datakit.limits import Limits

__all__ = ["json_values", "text_values", "SMALL_LIMITS", "only_problems", "set_path"]

# Small limits so a fuzz example that is "too large" costs microseconds, not megabytes.
SMALL_LIMITS = Limits(max_member_bytes=1 << 20, max_json_bytes=1 << 16, max_json_depth=16,
                      max_image_pixels=1 << 16, max_numeric_leaves=64)

_numbers = st.one_of(st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([1e308, -1e308, 2**63, -2**63, 10**30, 0, -1, 1e-320, 99999999, 10**8]))
text_values = st.one_of(st.text(max_size=8), st.sampled_from(["", "٣", "１２", "²", "NaN", "red", "True", "py/object",
                                                               "RoadOption.LEFT", "\udcff"]))
json_values = st.recursive(st.one_of(st.none(), st.booleans(), _numbers, text_values),
                           lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(text_values, inner, max_size=4)),
                           max_leaves=12)


def only_problems(reader: Reader, root: Path, limits: Limits = SMALL_LIMITS) -> list[EpisodeResult]:
    """Read, validate and process every episode of ``root``: nothing may raise; every frame is accounted for."""
    validation = ValidationConfig(keep_bytes=True, limits=limits)
    results = []
    for episode in reader.list_episodes(root):
        ep = reader.read_episode(root, episode)
        verdict = validate_episode(ep, validation)
        assert verdict.frames_seen == len(ep.frames)
        res = process_episode(reader, root, episode, validation, TargetsConfig())
        quarantined = sum(q["frames"] if q["frame"] is None else 1 for q in res.quarantine)
        assert res.frames_seen == len(res.samples) + quarantined, (episode, res.frames_seen, len(res.samples))
        results.append(res)
    return results


def set_path(record: dict[str, Any], path: tuple[str, ...], value: Any) -> dict[str, Any]:
    """``record`` with the field at ``path`` (created when absent) replaced by ``value``."""
    out = dict(record)
    node = out
    for k in path[:-1]:
        node[k] = dict(node[k]) if isinstance(node.get(k), dict) else {}
        node = node[k]
    node[path[-1]] = value
    return out
