"""``datakit serve-policy`` and the thin leaderboard agent: Python 3.7 syntax, stdlib + numpy only, and the
same controls through the socket as the in-process CARLA agent; bounded, one-line refusals."""

from __future__ import annotations

import ast
import json
import shutil
import socket
import struct
import threading
from pathlib import Path

import numpy as np
import pytest

from datakit.schema import F
from datakit.synth import Control, EvalScenarioConfig, Renderer, eval_scenarios, weather_named
from datakit.synth.scenario import town_by_name
from pipelines.drive import server, thin_agent
from pipelines.drive.carla_agent import DatakitAgent
from pipelines.drive.rollout import front_camera_spec
from tests.pipelines.drive.test_carla_agent import _gps, _input_data
from tests.pipelines.policy.policies import nominal_camera_copy

THIN = Path(thin_agent.__file__)


def test_the_thin_agent_parses_as_python_37_and_imports_only_stdlib_and_numpy() -> None:
    tree = ast.parse(THIN.read_text(), feature_version=(3, 7))
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported <= {"json", "socket", "struct", "numpy", "enum", "carla", "leaderboard"}, imported
    assert thin_agent.PROTOCOL == server.PROTOCOL and thin_agent.SERVER_OPTIONS == server._CLIENT_OPTIONS
    with pytest.raises(SyntaxError):          # the check does bite: a walrus is 3.8 syntax
        ast.parse("if (n := 1):\n    pass\n", feature_version=(3, 7))


def _start(run: Path, connections: int = 1) -> tuple[int, threading.Thread]:
    ready: list[int] = []
    got = threading.Event()
    t = threading.Thread(target=server.serve, daemon=True,
                         args=(server.ServeConfig(run=str(run), port=0, connections=connections),),
                         kwargs={"ready": lambda p: (ready.append(p), got.set())})
    t.start()
    assert got.wait(120), "the server did not start"
    return ready[0], t


def test_the_thin_agent_drives_through_the_server_as_the_in_process_agent(policy_run: Path, tmp_path: Path) -> None:
    copied = tmp_path / "copied-run"            # a run copied without its dataset still drives
    shutil.copytree(policy_run, copied)
    port, thread = _start(copied)
    config = tmp_path / "agent.json"
    config.write_text(json.dumps({"port": port, "target_speed": 2.78, "fps": 10.0}))
    thin = thin_agent.DatakitThinAgent()
    thin.setup(str(config))
    (tmp_path / "local.json").write_text(json.dumps({"run": str(policy_run), "target_speed": 2.78, "fps": 10.0}))
    local = DatakitAgent()
    local.setup(str(tmp_path / "local.json"))
    assert thin.sensors() == local.sensors()
    sc = eval_scenarios(EvalScenarioConfig(routes=1, seed=1, route_length_m=150.0, vehicles=2, pedestrians=2))[0]
    world = sc.world()
    s = np.arange(0.0, world.route.length, 2.0)
    plan_xy = np.array([world.route.point_at(v) for v in s])
    plan = list(zip(_gps(plan_xy), [world.route.command_at(v) for v in s]))
    thin.set_global_plan(plan, [])
    local.set_global_plan(plan, [])
    renderer = Renderer(town_by_name(sc.town), [front_camera_spec(local.policy.camera)], weather_named(sc.weather),
                        seg_camera=None)
    for frame in range(12):
        record, image = world.observation.to_measurement(), renderer.render(world)["rgb_front"]
        data = _input_data(record, image, frame)
        got = thin.run_step(data, record[F.TIMESTAMP])
        want = local.run_step(data, record[F.TIMESTAMP])
        assert (got.steer, got.throttle, got.brake) == (want.steer, want.throttle, want.brake)   # bit for bit
        assert thin.last_command == local.last_command
        assert np.array_equal(np.asarray(thin.last_waypoints), local.last_output.waypoints)
        world.step(Control(got.steer, got.throttle, got.brake))
    thin.destroy()
    thread.join(30)
    assert not thread.is_alive()                 # served its one connection and returned


def _raw(port: int, header: dict, payload: bytes = b"", length: int | None = None) -> dict:
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        data = json.dumps(header).encode()
        s.sendall(struct.pack(">I", len(data) if length is None else length) + data + payload)
        n = struct.unpack(">I", s.recv(4))[0]
        body = b""
        while len(body) < n:
            body += s.recv(n - len(body))
        return json.loads(body)


def test_bad_requests_get_one_line_errors_and_the_server_goes_on(policy_run: Path) -> None:
    port, thread = _start(policy_run, connections=5)
    assert "hello: TypeError" in _raw(port, {"op": "hello", "protocol": 1, "config": {"fps": "abc"}})["error"]
    assert "say hello first" in _raw(port, {"op": "step"})["error"]
    assert "protocol 9" in _raw(port, {"op": "hello", "protocol": 9})["error"]
    assert "more than 1048576" in _raw(port, {"op": "hello"}, length=1 << 30)["error"]      # never allocated
    r = _raw(port, {"op": "hello", "protocol": 1, "config": {"run": "/etc"}})
    assert r["ok"] is False and "unknown option(s) run" in r["error"] and "\n" not in r["error"]
    thread.join(30)
    assert not thread.is_alive()


def test_the_thin_agent_refuses_a_remote_host(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="loopback only"):
        thin_agent.PolicyClient("10.0.0.7", 5555)
    assert thin_agent.road_option("RoadOption.LEFT") == 1 and thin_agent.get_entry_point() == "DatakitThinAgent"


def test_serve_policy_refuses_a_nominal_camera_before_listening(policy_run: Path, tmp_path: Path) -> None:
    from datakit.errors import ConfigError

    run = nominal_camera_copy(policy_run, tmp_path / "nominal")
    with pytest.raises(ConfigError, match="mount is nominal .* re-ingest the raw logs with --camera-preset"):
        server.serve(server.ServeConfig(run=str(run), port=0, connections=1))
