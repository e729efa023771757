"""``--engine ray`` in a real local Ray cluster (the session's one, loopback only: tests/raysession.py)."""

from __future__ import annotations

import pytest

from tests.raysession import LOOPBACK

pytestmark = pytest.mark.xdist_group("ray")


def _ok(part: dict) -> dict:
    assert "exception" not in part, part.get("exception")
    return part


def test_ray_engine_equals_a_one_shot_ingest(ray_session: dict) -> None:
    assert _ok(ray_session["ingest"])["identical"]


def test_the_merge_beside_the_parts_waits_for_a_slow_first_part(ray_session: dict) -> None:
    first_slow = _ok(ray_session["ingest"])["first_slow"]
    assert first_slow["identical"] and first_slow["marker"]


def test_a_crashed_worker_is_retried_and_the_bytes_are_the_same(ray_session: dict) -> None:
    crash = _ok(ray_session["ingest"])["crash"]
    assert crash["marker"] and crash["identical"] and crash["committed"] == 3


def test_a_straggler_gets_one_speculative_duplicate_and_the_first_commit_wins(ray_session: dict) -> None:
    s = _ok(ray_session["ingest"])["straggler"]
    assert s["identical"] and s["speculative"] == 1 and s["attempts"]["2"] == 2
    assert s["seconds"] < 30                               # it did not wait for the 30 s straggler


def test_a_datakit_error_in_a_part_is_final_and_named(ray_session: dict) -> None:
    error = _ok(ray_session["ingest"])["final"]["error"]
    assert error is not None and error.startswith("InputNotFoundError: ") and "gone: raw-log folder does not exist" \
        in error


def test_every_socket_of_the_cluster_listens_on_loopback(ray_session: dict) -> None:
    listening = ray_session["listening"]
    assert listening and all(addr.rsplit(":", 1)[0] in LOOPBACK for addr in listening), listening
