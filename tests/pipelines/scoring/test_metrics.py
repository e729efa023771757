"""Golden tests of the closed-loop metrics on hand-built logs: every value below is computed by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from rich.console import Console

from datakit.errors import ConfigError, RouteLogError
from pipelines.scoring import (
    LEADERBOARD_2X,
    PenaltyTable,
    aggregate,
    metrics_of_logs,
    print_table,
    read_plan,
    read_route_logs,
    route_metrics,
)
from pipelines.scoring.routelog import parse_event, parse_route_record
from tests.pipelines.scoring.logs import event, route, write_evaluation, write_route_dir


def _record(**kw):
    rec, problems = parse_route_record(route(**kw))
    assert not problems, problems
    return rec


def _events(*objs):
    out = []
    for o in objs:
        e, problems = parse_event(o)
        assert not problems, problems
        out.append(e)
    return out


def test_route_metrics_golden() -> None:
    rec = _record(planned_length_m=500.0, completed_m=400.0, driven_m=450.0, duration_s=70.0, end="collision")
    events = _events(
        event(10.0, "collision", 100.0, 0.0, 7, "vehicle"),
        event(10.05, "collision", 100.2, 0.0, 7, "vehicle"),     # same actor within 5 s: one crash
        event(16.0, "collision", 130.0, 0.0, 7, "vehicle"),      # 6 s later, 30 m on: a second crash
        event(20.0, "lane_invasion", 150.0, 1.5),
        event(25.0, "red_light", 170.0, 0.0),
        event(30.0, "lane_invasion", 200.0, 1.5),
        event(40.0, "off_road", 250.0, 6.0),
        event(50.0, "collision", 300.0, 5.0, 12, "pedestrian"),
        event(60.0, "collision", 350.0, 0.0, 0, "static"),
        event(60.1, "collision", 350.5, 0.0, 0, "static"),       # 0.5 m from the last: the same contact
    )
    m = route_metrics(rec, events)
    assert m.rc_pct == pytest.approx(80.0)                          # 400 / 500
    assert m.driven_km == pytest.approx(0.45)
    assert m.counts == {"collision_pedestrian": 1, "collision_static": 1, "collision_vehicle": 2,
                        "lane_invasion": 2, "off_road": 1, "red_light": 1}
    assert m.collisions_merged == 2
    assert m.in_count == 6                                          # 2 vehicle + 1 pedestrian + 2 lane + 1 off-road
    assert m.in_per_km == pytest.approx(6 / 0.45)                   # 13.33 per km
    assert m.penalty == pytest.approx(0.6 * 0.6 * 0.5 * 0.65 * 0.7)  # 0.0819
    assert m.ds_pct == pytest.approx(80.0 * 0.0819)                 # 6.552
    assert m.penalty_version == LEADERBOARD_2X.version
    # order in the file does not matter, and neither does deduplicating first
    assert route_metrics(rec, list(reversed(events))) == m


def test_penalty_table_matches_the_leaderboard() -> None:
    f = LEADERBOARD_2X.factors
    assert (f["collision_pedestrian"], f["collision_vehicle"], f["collision_static"], f["red_light"],
            f["stop_sign"], f["scenario_timeout"], f["yield_emergency_vehicle"]) == (0.5, 0.6, 0.65, 0.7, 0.8, 0.7, 0.7)
    assert LEADERBOARD_2X.version.startswith("leaderboard-2.x@")
    # percentage rules: outside route lanes costs its share of the route, min speed is unused in 2.x
    assert LEADERBOARD_2X.factor("outside_route_lanes", 12.5) == pytest.approx(0.875)
    assert LEADERBOARD_2X.factor("min_speed", 40.0) == 1.0
    for free in ("lane_invasion", "off_road", "route_deviation", "timeout", "blocked"):
        assert LEADERBOARD_2X.factor(free) == 1.0
    decreasing = PenaltyTable("t", {}, {"min_speed": (0.7, "decreases")})
    assert decreasing.factor("min_speed", 40.0) == pytest.approx(1 - 0.3 * 0.6)   # 0.82
    with pytest.raises(ValueError, match="factor of x must be in"):
        PenaltyTable("t", {"x": 1.5})


def test_every_penalised_kind_costs_its_factor() -> None:
    rec = _record(completed_m=250.0)                                # RC 50 %
    events = _events(event(1.0, "stop_sign", 10.0), event(2.0, "scenario_timeout", 20.0),
                     event(3.0, "outside_route_lanes", 30.0, value=20.0), event(4.0, "min_speed", 40.0, value=50.0),
                     event(5.0, "timeout", 50.0))
    m = route_metrics(rec, events)
    assert m.penalty == pytest.approx(0.8 * 0.7 * 0.8)              # 0.448
    assert m.ds_pct == pytest.approx(50.0 * 0.448)
    assert m.in_count == 0 and m.in_per_km == 0.0


def test_nothing_driven_gives_no_in_per_km_with_the_reason() -> None:
    rec = _record(completed_m=0.0, driven_m=0.0, duration_s=1.0, end="collision")
    m = route_metrics(rec, _events(event(0.5, "collision", 0.0, 0.0, 3, "vehicle")))
    assert m.in_per_km is None and m.in_count == 1
    assert "nothing driven (driven_m = 0)" in m.in_per_km_note
    assert m.rc_pct == 0.0 and m.ds_pct == 0.0 and m.penalty == pytest.approx(0.6)


def test_completion_is_clipped_to_the_route() -> None:
    assert route_metrics(_record(completed_m=500.4), []).rc_pct == 100.0


def _run(policy, seed, completed, driven, in_events=0, end="goal"):
    rec = _record(policy=policy, seed=seed, completed_m=completed, driven_m=driven, end=end, duration_s=100.0)
    return route_metrics(rec, _events(*[event(float(i), "lane_invasion", 10.0 * i) for i in range(in_events)]))


def test_aggregate_counts_failed_runs() -> None:
    runs = [_run("p", 0, 500.0, 500.0, in_events=2), _run("p", 1, 50.0, 0.0, in_events=1, end="agent_error")]
    table = aggregate(runs, n_boot=4000, seed=1)
    row = table.rows[0]
    assert row.n == 2 and row.ends == {"agent_error": 1, "goal": 1}
    assert row.rc_pct.mean == pytest.approx(55.0)                   # (100 + 10) / 2
    assert row.rc_pct.std == pytest.approx(math.sqrt(2 * 45.0 ** 2))  # sample std, n − 1 = 1
    # bootstrap of two runs: resample means are 10, 55, 100 with p = 1/4, 1/2, 1/4 → 95% interval [10, 100]
    assert row.rc_pct.ci95 == (pytest.approx(10.0), pytest.approx(100.0))
    # IN/km pooled: (2 + 1) infractions / 0.5 km = 6; the per-run mean only has the run that drove
    assert row.in_per_km.pooled == pytest.approx(6.0)
    assert row.in_per_km.mean == pytest.approx(4.0) and row.in_per_km.n_undefined == 1
    assert row.in_per_km.count == 3 and row.in_per_km.km == pytest.approx(0.5)
    assert table.baselines_missing == ("autopilot", "straight")


def test_aggregate_is_deterministic_and_groups_do_not_share_randomness() -> None:
    a = [_run("a", s, 100.0 * (s + 1), 500.0) for s in range(4)]
    b = [_run("b", s, 400.0 - 50 * s, 500.0) for s in range(4)]
    both = aggregate(a + b, seed=3)
    assert aggregate(a + b, seed=3) == both
    assert aggregate(a, seed=3).rows[0] == both.rows[0]             # b's presence does not move a's interval
    assert aggregate(a + b, seed=4).rows[0].rc_pct.ci95 != both.rows[0].rc_pct.ci95
    one = aggregate([a[0]]).rows[0]
    assert one.rc_pct.std is None and one.rc_pct.ci95 is None and one.rc_pct.mean == pytest.approx(20.0)


def test_aggregate_orders_baselines_first_and_checks_its_options() -> None:
    runs = [_run("zeta", 0, 1.0, 1.0), _run("straight", 0, 1.0, 1.0), _run("autopilot", 0, 1.0, 1.0),
            _run("alpha", 0, 1.0, 1.0)]
    table = aggregate(runs)
    assert [r.key["policy"] for r in table.rows] == ["autopilot", "straight", "alpha", "zeta"]
    assert [r.baseline for r in table.rows] == [True, True, False, False] and table.baselines_missing == ()
    assert [r.key for r in aggregate(runs, group_by=("policy", "seed")).rows][0] == {"policy": "autopilot", "seed": 0}
    with pytest.raises(ConfigError, match="fields must be some of policy"):
        aggregate(runs, group_by=("colour",))
    other = PenaltyTable("leaderboard-1.0@x", {"red_light": 0.9})
    with pytest.raises(RouteLogError, match="penalty table 'leaderboard-1.0@x'"):
        aggregate([route_metrics(_record(), [], other)])


def test_evaluation_folder_end_to_end(tmp_path: Path) -> None:
    root = write_evaluation(tmp_path / "eval")
    logs = read_route_logs(root)
    assert len(logs) == 12
    table = aggregate(metrics_of_logs(logs), n_boot=500)
    by_policy = {r.key["policy"]: r for r in table.rows}
    assert list(by_policy) == ["autopilot", "straight", "brn-conv<b>"]
    assert by_policy["autopilot"].rc_pct.mean == 100.0 and by_policy["autopilot"].ds_pct.mean == 100.0
    # straight: completed 60 or 70 m of 500 and 400 m routes: (12 + 15 + 14 + 17.5) / 4
    assert by_policy["straight"].rc_pct.mean == pytest.approx((12 + 15 + 14 + 17.5) / 4)
    pol = by_policy["brn-conv<b>"]
    assert pol.counts == {"collision_vehicle": 1, "lane_invasion": 4, "red_light": 4} and pol.collisions_merged == 1
    # RC: three goals and 200 of 400 m; penalty 0.7 per red light, 0.7·0.6 with the collision
    assert pol.rc_pct.mean == pytest.approx((100 + 100 + 100 + 50) / 4)
    assert pol.ds_pct.mean == pytest.approx((70 + 70 + 70 + 50 * 0.42) / 4)
    assert pol.in_per_km.pooled == pytest.approx(5 / ((503 + 403 + 503 + 203) / 1000))
    json.dumps(table.to_dict(), allow_nan=False)                    # the JSON form is plain JSON


def test_plan_counts_missing_runs_and_refuses_unplanned_ones(tmp_path: Path) -> None:
    root = tmp_path / "eval"
    write_route_dir(root, "a", route(route="r0", seed=0, completed_m=500.0))
    write_route_dir(root, "b", route(route="r0", seed=1, completed_m=100.0, driven_m=100.0, end="timeout"))
    plan = {"policies": ["autopilot"], "routes": [{"route": "r0", "seed": 0}, {"route": "r0", "seed": 1},
                                                  {"route": "r0", "seed": 2, "town": "SynthTown02"}]}
    (root / "plan.json").write_text(json.dumps(plan))
    runs = metrics_of_logs(read_route_logs(root), read_plan(root / "plan.json"))
    assert [(m.seed, m.end) for m in runs] == [(0, "goal"), (1, "timeout"), (2, "not_run")]
    row = aggregate(runs).rows[0]
    assert row.n == 3 and row.rc_pct.mean == pytest.approx((100 + 20 + 0) / 3)
    plan["routes"] = plan["routes"][:1]
    (root / "plan.json").write_text(json.dumps(plan))
    with pytest.raises(RouteLogError, match="1 route log\\(s\\) not in plan.json, e.g. policy 'autopilot' route 'r0' "
                                            "seed 1"):
        metrics_of_logs(read_route_logs(root), read_plan(root / "plan.json"))


def test_print_table_shows_version_and_missing_baselines() -> None:
    console = Console(record=True, width=220)
    print_table(aggregate([_run("autopilot", 0, 500.0, 500.0), _run("mine", 0, 250.0, 250.0, in_events=1)]), console)
    text = console.export_text()
    assert "autopilot (baseline)" in text and "mine" in text
    assert f"penalty table {LEADERBOARD_2X.version}" in text
    assert "baselines missing: straight" in text
    assert "4.00" in text                                            # mine: 1 infraction over 0.25 km
