"""Readers and validators of route.json / events.jsonl / plan.json: one-line errors naming file, line, problem."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from datakit.errors import DatakitError, RouteLogError
from pipelines.scoring import (
    Event,
    RouteRecord,
    find_route_dirs,
    read_events,
    read_plan,
    read_route_dir,
    read_route_logs,
    read_route_record,
    write_events,
    write_route_record,
)
from pipelines.scoring.routelog import parse_event
from tests.pipelines.scoring.logs import event, route, write_route_dir


def test_round_trip_through_plain_json(tmp_path: Path) -> None:
    d = write_route_dir(tmp_path, "r", route(failure=None, notes="extra kept"),
                        [event(1.0, "collision", 2.0, 3.0, 4, "vehicle", message="hit"),
                         event(2.0, "outside_route_lanes", value=12.5)])
    log = read_route_dir(d)
    assert log.record.extra == {"notes": "extra kept"} and log.run == ("autopilot", "r0", 0)
    assert log.events[0] == Event(1.0, 10, 2.0, 3.0, "collision", 4, "vehicle", None, "hit")
    assert log.events[0].key == "collision_vehicle" and log.events[1].key == "outside_route_lanes"
    out = tmp_path / "copy"
    out.mkdir()
    write_route_record(out / "route.json", log.record)
    write_events(out / "events.jsonl", log.events)
    again = read_route_dir(out)
    assert again.record == log.record and again.events == log.events
    # the written files are what docs/evaluation.md shows: plain JSON, null actor fields present
    line = json.loads((out / "events.jsonl").read_text().splitlines()[1])
    assert line == {"t": 2.0, "frame": 20, "x": 0.0, "y": 0.0, "kind": "outside_route_lanes", "actor_id": None,
                    "actor_type": None, "value": 12.5}
    assert json.loads((out / "route.json").read_text())["schema_version"] == "1.0"


def test_integer_route_ids_read_as_strings(tmp_path: Path) -> None:
    assert read_route_dir(write_route_dir(tmp_path, "r", route(route=7))).record.route == "7"


@pytest.mark.parametrize("line, message", [
    ('{"t": 1, "frame": 1, "x": 0, "y": 0, "kind": "colision", "actor_id": null, "actor_type": null}',
     "line 1: kind 'colision' is not one of collision, red_light"),
    ('{"t": 1, "frame": 1, "x": 0, "y": 0, "kind": "collision", "actor_id": 3, "actor_type": null}',
     "line 1: a collision must be typed: actor_type vehicle, pedestrian or static, got null"),
    ('{"t": -1, "frame": 1.5, "x": NaN, "y": 0, "kind": "off_road", "actor_id": "a", "actor_type": "car"}',
     "5 problem(s): line 1: t must be a finite number of s >= 0, got -1; line 1: frame must be an integer >= 0, "
     "got 1.5; line 1: x must be a finite number of m, got nan; line 1: actor_id must be an integer or null, "
     "got 'a'; line 1: actor_type 'car' is not one of vehicle, pedestrian, static or null"),
    ('{"t": 1, "frame": 1, "x": 0, "y": 0, "kind": "outside_route_lanes", "actor_id": null, "actor_type": null}',
     "line 1: outside_route_lanes needs value, a percentage in [0, 100], got None"),
    ('{"t": 1, "frame": 1, "x": 0, "y": 0}', "line 1: kind is missing; line 1: actor_id is missing"),
    ("[1, 2]", "line 1: expected a JSON object, got list"),
    ('{"t": 1,', "line 1: not valid JSON"),
])
def test_malformed_events_give_one_line_errors(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "events.jsonl"
    path.write_text(line + "\n")
    with pytest.raises(RouteLogError) as info:
        read_events(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text
    assert isinstance(info.value, DatakitError) and isinstance(info.value, ValueError)


def test_many_problems_are_listed_up_to_five(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_text("\n".join("{" for _ in range(8)) + "\n")
    with pytest.raises(RouteLogError, match=r"8 problem\(s\): line 1: .* line 5: .*; … and 3 more$"):
        read_events(path)


@pytest.mark.parametrize("overrides, message", [
    ({"end": "crashed"}, "end 'crashed' is not one of goal, collision, off_road"),
    ({"completed_m": 600.0}, "completed_m 600.0 exceeds planned_length_m 500.0"),
    ({"planned_length_m": 0}, "planned_length_m must be a finite number > 0, got 0"),
    ({"seed": "1", "town": ""}, "seed must be an integer, got '1'; town must be a non-empty string, got ''"),
    ({"schema_version": "2.0"}, "schema_version '2.0', this datakit reads '1.0'"),
    ({"route": None}, "route must be a non-empty string or an integer, got None"),
])
def test_malformed_route_records(tmp_path: Path, overrides: dict, message: str) -> None:
    path = tmp_path / "route.json"
    path.write_text(json.dumps(route(**overrides)))
    with pytest.raises(RouteLogError, match="^" + str(path).replace(".", r"\.") + ": .*problem") as info:
        read_route_record(path)
    assert message in str(info.value)


def test_missing_fields_and_files(tmp_path: Path) -> None:
    path = tmp_path / "route.json"
    rec = route()
    del rec["driven_m"], rec["policy"]
    path.write_text(json.dumps(rec))
    with pytest.raises(RouteLogError, match="driven_m is missing; policy is missing"):
        read_route_record(path)
    d = write_route_dir(tmp_path, "r", route())
    (d / "events.jsonl").unlink()
    with pytest.raises(RouteLogError, match="events.jsonl: missing; every route writes its event log"):
        read_route_dir(d)
    with pytest.raises(RouteLogError, match="not a route directory"):
        read_route_dir(tmp_path / "nowhere")


def test_record_and_events_must_agree(tmp_path: Path) -> None:
    d = write_route_dir(tmp_path, "r", route(end="collision", duration_s=10.0), [event(20.0, "lane_invasion")])
    with pytest.raises(RouteLogError, match="end is 'collision' but events.jsonl has no collision event; "
                                            "1 event\\(s\\) after duration_s 10.0 s \\(first at t=20.0 s\\)"):
        read_route_dir(d)


def test_find_and_read_every_route_dir(tmp_path: Path) -> None:
    write_route_dir(tmp_path / "b", "r1", route(route="r1"))
    write_route_dir(tmp_path / "a", "r0", route(route="r0"))
    write_route_dir(tmp_path / ".hidden", "r2", route(route="r2"))
    write_route_dir(tmp_path / "shards", "r3", route(route="r3"))
    assert find_route_dirs(tmp_path) == [tmp_path / "a" / "r0", tmp_path / "b" / "r1"]
    assert [g.record.route for g in read_route_logs(tmp_path)] == ["r0", "r1"]
    write_route_dir(tmp_path / "c", "again", route(route="r1"))
    with pytest.raises(RouteLogError,
                       match="both hold policy 'autopilot' route 'r1' seed 0: a run may be counted once"):
        read_route_logs(tmp_path)


def test_plan_validation(tmp_path: Path) -> None:
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"policies": [], "routes": [{"route": "r0"}, {"route": "r1", "seed": 0},
                                                          {"route": "r1", "seed": 0}]}))
    with pytest.raises(RouteLogError, match="policies must be a non-empty list of strings, got \\[\\]; "
                                            "routes\\[0\\] must hold route and an integer seed"
                                            ".*same \\(route, seed\\) more than once"):
        read_plan(path)
    path.write_text(json.dumps({"policies": ["autopilot"], "routes": [{"route": 3, "seed": 1,
                                                                       "planned_length_m": 640.0}]}))
    plan = read_plan(path)
    assert plan.runs[0].route == "3" and plan.runs[0].planned_length_m == 640.0


@given(st.dictionaries(st.sampled_from(["t", "frame", "x", "y", "kind", "actor_id", "actor_type", "value"]),
                       st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(), st.text(max_size=3),
                                 st.sampled_from(["collision", "vehicle", "off_road"]))))
def test_parse_event_never_crashes(obj: dict) -> None:
    e, problems = parse_event(obj)
    assert (e is None) == bool(problems)
    if e is not None:
        assert isinstance(e, Event) and e.t >= 0 and e.kind in ("collision", "off_road")
        assert e.kind != "collision" or e.actor_type is not None


def test_route_record_to_dict_keeps_extra_fields() -> None:
    rec = RouteRecord("r", 1, "T", "W", 10.0, 5.0, 6.0, 3.0, "timeout", "p", failure="slow", extra={"z": 1})
    assert rec.to_dict()["failure"] == "slow" and rec.to_dict()["z"] == 1
