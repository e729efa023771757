"""datakit drive: the out folder, baselines, episode ends, failed routes counting, determinism, bad input."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import pytest
from typer.testing import CliRunner

from datakit.synth import Control, EvalScenarioConfig, WorldEvent, eval_scenarios
from pipelines.cli import app
from pipelines.drive.agent import Agent
from pipelines.drive.baselines import AutopilotDriver, Decision, Driver
from pipelines.drive.rollout import EndMonitor, EndRules, RouteJob, drive_routes
from pipelines.drive.run import DriveConfig, run
from pipelines.scoring import read_plan, read_route_logs

PNG = b"\x89PNG\r\n\x1a\n"
# small routes with a little traffic, 60 steps at most: seconds, not minutes
TINY = ["--name", "tiny", "--routes", "2", "--route-length", "100", "--vehicles", "3", "--pedestrians", "3",
        "--max-frames", "60"]
TINY_CFG = dict(name="tiny", routes=2, route_length_m=100.0, vehicles=3, pedestrians=3, max_frames=60)


def _route_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.name in ("route.json", "events.jsonl")}


def test_a_tiny_trained_policy_drives_end_to_end(policy_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    runner = CliRunner()
    res = runner.invoke(app, ["drive", str(policy_run), *TINY, "--target-speed", "2.78", "--record", "--batch", "2",
                              "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "closed loop" in res.output and "drove 6 route(s)" in res.output and "(0 already there)" in res.output
    assert "tiny: RC" in res.output and str(out / "results.json") in res.output.replace("\n", "")
    plan = read_plan(out / "plan.json")
    assert plan.policies == ("autopilot", "straight", "tiny")
    assert [(r.route, r.seed, r.town, r.weather) for r in plan.runs] == [
        ("r00", 0, "SynthTownEval", "WetCloudySunset"), ("r01", 0, "SynthTownEval", "WetCloudySunset")]
    logs = read_route_logs(out)
    assert sorted(g.run for g in logs) == sorted((p, r, 0) for p in plan.policies for r in ("r00", "r01"))
    for g in logs:
        assert (g.path / "topdown.png").read_bytes().startswith(PNG)
        assert g.path.name == f"{g.record.route}_s0" and g.path.parent.name == g.record.policy
        if g.record.policy == "tiny":
            assert g.record.driven_m > 1.0          # it moves at the fixed 2.78 m/s
            video = cv2.VideoCapture(str(g.path / "front.mp4"))
            assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == g.record.extra["frames"]
            import av

            with av.open(str(g.path / "front.mp4")) as container:      # H.264 4:2:0: what browsers play
                stream = container.streams.video[0]
                assert (stream.codec_context.name, stream.codec_context.pix_fmt) == ("h264", "yuv420p")
    results = json.loads((out / "results.json").read_text())
    assert results["penalty_version"].startswith("leaderboard-2.x")
    assert [r["key"]["policy"] for r in results["table"]["rows"]] == ["autopilot", "straight", "tiny"]
    assert all(r["n"] == 2 for r in results["table"]["rows"]) and len(results["runs"]) == 6
    drive_doc = json.loads((out / "drive.json").read_text())
    assert drive_doc["drivers"]["tiny"]["target_speed"] == 2.78 and drive_doc["format"] == "datakit-drive"
    before = _route_files(out)
    again = runner.invoke(app, ["drive", str(policy_run), *TINY, "--target-speed", "2.78", "--out", str(out),
                                "--no-progress"])
    assert again.exit_code == 0 and "drove 0 route(s)" in again.output and "(6 already there)" in again.output
    assert _route_files(out) == before
    changed = runner.invoke(app, ["drive", str(policy_run), *TINY, "--out", str(out), "--no-progress"])
    assert changed.exit_code == 1 and "was driven there with other settings (target_speed)" in changed.output
    # the report's closed-loop section reads the folder, top-down pictures included
    html = tmp_path / "report.html"
    rep = runner.invoke(app, ["report", str(out), "--out", str(html), "--n-boot", "50"])
    assert rep.exit_code == 0, rep.output
    page = html.read_text()
    assert page.count('class="topdown"') == 6
    assert page.count("<video") == 2 and page.count('src="data:video/mp4;base64,') == 2   # the policy's 2 routes


def test_another_policy_in_the_same_folder_reuses_the_baselines(policy_run: Path, tiny_dataset: Path,
                                                                 tmp_path: Path) -> None:
    out = tmp_path / "eval"
    first = run(DriveConfig(run=str(policy_run), out=str(out), target_speed=2.78, **TINY_CFG))
    second = run(DriveConfig(run=str(policy_run), out=str(out), target_speed=2.78, **{**TINY_CFG, "name": "again"}))
    assert first.driven == {"autopilot": 2, "straight": 2, "tiny": 2}
    assert second.driven == {"autopilot": 0, "straight": 0, "again": 2} and second.cached["autopilot"] == 2
    assert read_plan(out / "plan.json").policies == ("autopilot", "straight", "again", "tiny")
    assert [r.key["policy"] for r in second.table.rows] == ["autopilot", "straight", "again", "tiny"]
    with pytest.raises(Exception, match="holds a drive of other routes"):
        run(DriveConfig(run=str(policy_run), out=str(out), target_speed=2.78, **{**TINY_CFG, "seed": 1}))


def test_same_seed_same_results_whatever_the_workers_and_the_batch(policy_run: Path, tmp_path: Path) -> None:
    cfg = dict(run=str(policy_run), target_speed=2.78, **{**TINY_CFG, "routes": 3, "max_frames": 40})
    files = {}
    for name, opts in (("a", dict(workers=1, batch=2)), ("again", dict(workers=1, batch=2)),
                       ("b", dict(workers=2, batch=2, baselines=False)),
                       ("c", dict(workers=1, batch=1, precision="fp64", baselines=False)),
                       ("d", dict(workers=1, batch=3, precision="fp64", baselines=False))):
        run(DriveConfig(out=str(tmp_path / name), **cfg, **opts))
        files[name] = _route_files(tmp_path / name)
    assert files["a"] == files["again"] and len(files["a"]) == 18       # 3 drivers × 3 routes × 2 files
    assert files["b"] == {k: v for k, v in files["a"].items() if k.startswith("tiny/")}   # 2 worker processes
    assert files["c"] == files["d"] and len(files["c"]) == 6            # fp64: any K


def test_a_route_that_crashes_the_agent_is_recorded_and_counts(policy_run: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    real = Agent.ego_state

    def broken(self: Agent, slot: int, measurement: dict) -> object:
        if slot == 1 and measurement["frame"] >= 5:
            raise ValueError("GNSS fix is NaN")
        return real(self, slot, measurement)

    monkeypatch.setattr(Agent, "ego_state", broken)
    summary = run(DriveConfig(run=str(policy_run), out=str(tmp_path / "eval"), target_speed=2.78, batch=2,
                              baselines=False, **TINY_CFG))
    logs = {g.record.route: g.record for g in read_route_logs(tmp_path / "eval")}
    assert logs["r01"].end == "agent_error" and logs["r01"].failure == "ValueError: GNSS fix is NaN"
    assert logs["r01"].duration_s == pytest.approx(0.5) and logs["r00"].end != "agent_error"   # r00 went on
    row = summary.row("tiny")
    assert row.n == 2 and row.ends == {"agent_error": 1, logs["r00"].end: 1}    # the failed route counts


def test_the_autopilot_baseline_completes_the_eval_routes_cleanly(tmp_path: Path) -> None:
    scenarios = eval_scenarios(EvalScenarioConfig(routes=2, seed=3, route_length_m=150.0, vehicles=12,
                                                  pedestrians=12))
    jobs = [RouteJob(sc, f"r{i:02d}", 3, tmp_path / "autopilot" / f"r{i:02d}_s3") for i, sc in enumerate(scenarios)]
    done = drive_routes(AutopilotDriver(), jobs, slots=2)
    assert sorted(r.end for r in done) == ["goal", "goal"]
    for g in read_route_logs(tmp_path):
        assert g.record.end == "goal" and g.events == () and g.record.completed_m == g.record.planned_length_m


class _Brake(Driver):
    name = "brake"

    def act(self, worlds, images):  # type: ignore[no-untyped-def]
        return {s: Decision(Control(0.0, 0.0, 1.0)) for s in worlds}


def test_episode_ends_map_to_the_log_format(tmp_path: Path) -> None:
    sc = eval_scenarios(EvalScenarioConfig(routes=1, seed=0, route_length_m=100.0, vehicles=0, pedestrians=0))[0]
    jobs = [RouteJob(sc, "r00", 0, tmp_path / "brake" / "r00_s0")]
    (result,) = drive_routes(_Brake(), jobs, slots=1, rules=EndRules(blocked_s=3.0))
    (log,) = read_route_logs(tmp_path)
    assert result.end == log.record.end == "blocked" and log.record.duration_s == pytest.approx(3.0)
    assert [e.kind for e in log.events] == ["blocked"]

    def monitor(**rules: object) -> tuple[EndMonitor, object]:
        world = sc.world()
        return EndMonitor(world, EndRules(**rules), max_frames=5), world

    def event(kind: str, actor_type: str | None = None) -> WorldEvent:
        return WorldEvent(0.1, 1, 0.0, 0.0, kind, 7 if actor_type == "vehicle" else None, actor_type)

    for kind, actor, end in (("off_road", None, "off_road"), ("collision", "vehicle", "collision"),
                             ("collision", "static", "collision"), ("route_deviation", None, "route_deviation")):
        m, world = monitor()
        world.event_log.append(event(kind, actor))
        assert m.check()[0] == end
    m, world = monitor()
    world.event_log.append(event("collision", "pedestrian"))     # counted, not terminal (the paper)
    assert m.check() is None
    m, world = monitor(stop_on_terminal=False)
    world.event_log.append(event("off_road"))
    assert m.check() is None
    m, world = monitor()
    world.progress_m = world.goal_s
    assert m.check() == ("goal", None)
    m, world = monitor()
    for _ in range(5):
        world.step(Control(0.0, 0.5, 0.0))
    end, failure = m.check()
    assert end == "timeout" and "5 steps" in failure and m.events[0].kind == "timeout"


def test_bad_input_is_one_line_and_writes_nothing(policy_run: Path, policy_sources: Any, tiny_dataset: Path,
                                                  tmp_path: Path) -> None:
    from tests.pipelines.policy.policies import make_policy_run
    from tests.pipelines.policy.test_load import other_size

    runner = CliRunner()
    cases = [
        (policy_sources.mpn, [], "a train-mpn run holding a trained mpn, not a policy"),
        (other_size(policy_run, tmp_path / "mixed"), [],
         "holds an ensemble for 32×32 px images, but the run trains at --size 64"),
        (policy_run, ["--vehicles", "500"], "EvalScenarioConfig.vehicles=500 cannot be placed"),
        (make_policy_run(tiny_dataset, tmp_path / "nospeed", speed_head=False), [], "no speed head"),
        (policy_run, ["--fps", "15"], "whole number of times per logged frame"),
    ]
    for i, (run_dir, extra, message) in enumerate(cases):
        out = tmp_path / f"out{i}"
        args = ["drive", str(run_dir), *TINY, "--out", str(out), "--no-progress", *extra]
        res = runner.invoke(app, args)
        assert res.exit_code == 1, (message, res.output)
        assert message in res.output and res.output.count("\n") == 1 and res.output.startswith("error: "), res.output
        assert not out.exists()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    res = runner.invoke(app, ["drive", str(policy_run), *TINY, "--out", str(foreign), "--no-progress"])
    assert res.exit_code == 1 and "datakit did not write" in res.output and (foreign / "notes.txt").exists()
    res = runner.invoke(app, ["drive", str(policy_run), *TINY, "--out", str(policy_run / "checkpoints" / "x"),
                              "--no-progress"])
    assert res.exit_code == 1 and "overlaps the run directory" in res.output


class _Unstartable(AutopilotDriver):
    name = "unstartable"

    def reset(self, slot, world):  # type: ignore[no-untyped-def]
        if slot == 0:
            raise RuntimeError("no sensors")
        super().reset(slot, world)


def test_a_driver_that_cannot_start_a_route_records_it(tmp_path: Path) -> None:
    scenarios = eval_scenarios(EvalScenarioConfig(routes=2, seed=0, route_length_m=100.0, vehicles=0, pedestrians=0))
    jobs = [RouteJob(sc, f"r{i:02d}", 0, tmp_path / "u" / f"r{i:02d}_s0") for i, sc in enumerate(scenarios)]
    done = drive_routes(_Unstartable(), jobs, slots=1, rules=EndRules(max_frames=5))
    assert [r.end for r in done] == ["agent_error", "agent_error"]      # slot 0 serves both routes in turn
    logs = read_route_logs(tmp_path)
    assert [g.record.failure for g in logs] == ["RuntimeError: no sensors"] * 2 and logs[0].record.duration_s == 0


def test_drive_refuses_a_nominal_camera_in_one_line(policy_run: Path, tmp_path: Path) -> None:
    from tests.pipelines.policy.policies import nominal_camera_copy

    run = nominal_camera_copy(policy_run, tmp_path / "nominal")
    res = CliRunner().invoke(app, ["drive", str(run), *TINY, "--out", str(tmp_path / "eval"), "--no-progress"])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1, res.output
    assert "mount is nominal" in res.output and "--camera-preset" in res.output and "LinAlgError" not in res.output
    assert not (tmp_path / "eval").exists()


def test_every_preset_front_camera_renders_in_the_town() -> None:
    """A policy trained on preset-ingested CARLA logs gets its camera in the closed loop (no singular
    ground homography, the LinAlgError a camera at z = 0 gave)."""
    from datakit.formats.cameras import PRESETS
    from datakit.synth import EvalScenarioConfig, Renderer, eval_scenarios, weather_named
    from datakit.synth.scenario import town_by_name
    from pipelines.drive.rollout import front_camera_spec
    from pipelines.policy import FrontCamera

    sc = eval_scenarios(EvalScenarioConfig(routes=1, seed=0, route_length_m=100.0, vehicles=0, pedestrians=0))[0]
    world = sc.world()
    for p in PRESETS.values():
        cam = p.cameras["rgb_front"]
        camera = FrontCamera.from_dict(cam.entry(cam.width, cam.height, f"preset {p.name}",
                                                 90.0 if p.name == "collector" else 0.0))
        assert not camera.nominal
        image = Renderer(town_by_name(sc.town), [front_camera_spec(camera)], weather_named(sc.weather),
                         seg_camera=None).render(world)["rgb_front"]
        assert image.shape == (cam.height, cam.width, 3) and image.std() > 0, p.name
