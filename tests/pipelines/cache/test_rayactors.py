"""``cache-embeddings --engine ray`` in the session's one Ray cluster (loopback only: tests/raysession.py)."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.xdist_group("ray")


def _cache(ray_session: dict) -> dict:
    part = ray_session["cache_scenarios"]
    assert "exception" not in part, part.get("exception")
    return part


def test_two_actors_write_the_cache_a_local_run_writes(ray_session: dict) -> None:
    c = _cache(ray_session)
    assert c["ray"]["same"] and c["ray"]["manifest"] and c["ray"]["computed"] == c["shards"]
    assert c["ray"]["processes"] == 2


def test_a_killed_actor_loses_only_its_shard(ray_session: dict) -> None:
    k = _cache(ray_session)["killed"]
    assert k["marker"] and k["manifest"] and k["same"] and k["computed"] == _cache(ray_session)["shards"]
