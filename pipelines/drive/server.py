"""``datakit serve-policy RUN --port P``: the CARLA agent of a trained policy behind a loopback socket, for
CARLA stacks whose Python cannot import datakit (leaderboard 1.0 on Python 3.7; ``docs/carla.md``).

The server runs the very :class:`~pipelines.drive.carla_agent.DatakitAgent` that ``--agent
pipelines/drive/carla_agent.py`` runs in-process (the drive's ``Agent``, the ingest EKF, the PID); the
leaderboard side is ``pipelines/drive/thin_agent.py``, a file that needs only the standard library and
numpy. The protocol (version :data:`PROTOCOL`), one connection at a time, on 127.0.0.1 only:

    message  = 4-byte big-endian length N, N bytes of UTF-8 JSON (the header), then the header's
               ``payload`` bytes (0 when absent)
    request  → response (``{"ok": true, ...}``, or ``{"ok": false, "error": "<one line>"}``)
    {"op": "hello", "protocol": 1, "config": {target_speed, max_speed, jpeg_quality, fps}}
             → {"sensors": [the leaderboard sensor list], "policy": {what is driven}}
    {"op": "plan", "gps": [[lat, lon], ...], "commands": [RoadOption int, ...]}   (the leaderboard's route)
    {"op": "step", "timestamp": s, "imu": [7 floats], "gnss": [3 floats], "speed": m/s,
     "image": [H, W, C], "payload": H·W·C}  + the camera's uint8 pixels (BGRA as CARLA gives them)
             → {"steer", "throttle", "brake", "command", "waypoints": [[x, y], ...]}
    {"op": "close"}                                                              (the connection ends)

Every length is bounded before it is read (header :data:`MAX_HEADER_BYTES`, image side
:data:`MAX_IMAGE_SIDE` px), so no client can make the server allocate without bound; a bad request gets
an error response and the server keeps serving.
"""

from __future__ import annotations

import json
import math
import socket
import struct
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from datakit.errors import ConfigError, DatakitError, refuse_unknown_options
from pipelines.drive.carla_agent import CarlaAgentConfig, DatakitAgent

__all__ = ["PROTOCOL", "ServeConfig", "serve", "MAX_HEADER_BYTES", "MAX_IMAGE_SIDE", "LOOPBACK"]

PROTOCOL = 1
LOOPBACK = "127.0.0.1"
MAX_HEADER_BYTES = 1 << 20          # a plan of a few thousand points fits many times over
MAX_IMAGE_SIDE = 4096               # px
_LENGTH = struct.Struct(">I")
_CLIENT_OPTIONS = ("target_speed", "max_speed", "jpeg_quality", "fps")   # what the thin agent may set


@dataclass
class ServeConfig:
    """``datakit serve-policy``: the policy, the port, how many connections to serve."""

    run: str = ""                  # the train-apn run directory
    port: int = 5555               # TCP port on 127.0.0.1 (0: any free one, told through ``ready``)
    checkpoint: str = "best"       # best | latest
    dataset: str = ""              # the training dataset, only for a run that records no inputs and moved
    connections: int = 0           # serve this many connections, then return; 0 → until interrupted

    def __post_init__(self) -> None:
        if not self.run:
            raise ConfigError("serve-policy: give the train-apn run directory")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(f"--port: expected an integer from 0 to 65535, got {self.port!r}")
        if self.checkpoint not in ("best", "latest"):
            raise ConfigError(f"--checkpoint: expected best or latest, got {self.checkpoint!r}")
        if isinstance(self.connections, bool) or not isinstance(self.connections, int) or self.connections < 0:
            raise ConfigError(f"--connections: expected an integer ≥ 0, got {self.connections!r}")


class _Refused(Exception):
    """A request the server answers with an error (the connection stays usable unless ``fatal``)."""

    def __init__(self, message: str, fatal: bool = False) -> None:
        super().__init__(message)
        self.fatal = fatal


def _read_exact(conn: socket.socket, n: int) -> bytes:
    chunks, left = [], n
    while left:
        chunk = conn.recv(min(left, 1 << 20))
        if not chunk:
            raise ConnectionError("the client closed the connection")
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read_message(conn: socket.socket) -> tuple[dict[str, Any], bytes]:
    (n,) = _LENGTH.unpack(_read_exact(conn, _LENGTH.size))
    if n > MAX_HEADER_BYTES:
        raise _Refused(f"header of {n} bytes, more than {MAX_HEADER_BYTES}", fatal=True)
    try:
        header = json.loads(_read_exact(conn, n).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise _Refused(f"the header is not JSON ({type(e).__name__})", fatal=True) from None
    if not isinstance(header, dict):
        raise _Refused("the header must be a JSON object", fatal=True)
    size = header.get("payload", 0)
    if isinstance(size, bool) or not isinstance(size, int) or not 0 <= size <= 4 * MAX_IMAGE_SIDE ** 2:
        raise _Refused(f"payload must be a byte count up to {4 * MAX_IMAGE_SIDE ** 2}, got {size!r:.40}", fatal=True)
    return header, _read_exact(conn, size)


def _send(conn: socket.socket, doc: Mapping[str, Any]) -> None:
    data = json.dumps(doc).encode("utf-8")
    conn.sendall(_LENGTH.pack(len(data)) + data)


def _floats(header: Mapping[str, Any], key: str, n: int) -> list[float]:
    v = header.get(key)
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                          for x in v):
        raise _Refused(f"{key} must be a list of {n} numbers")
    return [float(x) for x in v]


def _image(header: Mapping[str, Any], payload: bytes) -> np.ndarray:
    shape = header.get("image")
    if (not isinstance(shape, list) or len(shape) != 3 or not all(type(s) is int for s in shape)
            or not (1 <= shape[0] <= MAX_IMAGE_SIDE and 1 <= shape[1] <= MAX_IMAGE_SIDE and shape[2] in (3, 4))):
        raise _Refused(f"image must be [H, W, 3|4] with sides up to {MAX_IMAGE_SIDE} px, got {shape!r:.60}")
    if len(payload) != shape[0] * shape[1] * shape[2]:
        raise _Refused(f"image {shape} needs {shape[0] * shape[1] * shape[2]} payload bytes, got {len(payload)}")
    return np.frombuffer(payload, np.uint8).reshape(shape)


class _Session:
    """One client: its agent (built at ``hello``), its plan, its ticks."""

    def __init__(self, cfg: ServeConfig) -> None:
        self.cfg = cfg
        self.agent: DatakitAgent | None = None
        self.frame = -1

    def hello(self, header: Mapping[str, Any], _: bytes) -> dict[str, Any]:
        if header.get("protocol") != PROTOCOL:
            raise _Refused(f"protocol {header.get('protocol')!r:.20}, this server speaks {PROTOCOL}: use the "
                           f"thin_agent.py of this datakit", fatal=True)
        options = header.get("config") or {}
        if not isinstance(options, dict):
            raise _Refused("config must be a JSON object")
        unknown = sorted(set(options) - set(_CLIENT_OPTIONS))
        if unknown:
            raise _Refused(f"config: unknown option(s) {', '.join(unknown)} (known: {', '.join(_CLIENT_OPTIONS)})")
        refuse_unknown_options(CarlaAgentConfig, options, "config")
        agent = DatakitAgent.standalone(CarlaAgentConfig(run=self.cfg.run, checkpoint=self.cfg.checkpoint,
                                                         dataset=self.cfg.dataset, **options))
        if self.agent is not None:
            self.agent.destroy()
        self.agent, self.frame = agent, -1
        return {"sensors": agent.sensors(), "policy": agent.policy.describe()}

    def plan(self, header: Mapping[str, Any], _: bytes) -> dict[str, Any]:
        agent = self._agent()
        gps, commands = header.get("gps"), header.get("commands")
        if not isinstance(gps, list) or not isinstance(commands, list) or len(gps) != len(commands) or not gps:
            raise _Refused("plan needs gps [[lat, lon], ...] and as many commands")
        points = []
        for p, c in zip(gps, commands):
            if (not isinstance(p, list) or len(p) < 2 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                                                  for v in p[:2]) or type(c) is not int):
                raise _Refused("plan: every gps point is [lat, lon] (finite numbers), every command an integer")
            points.append(({"lat": float(p[0]), "lon": float(p[1]), "z": 0.0}, c))
        agent.set_plan(points)
        return {"points": len(points)}

    def step(self, header: Mapping[str, Any], payload: bytes) -> dict[str, Any]:
        agent = self._agent()
        imu, gnss = _floats(header, "imu", 7), _floats(header, "gnss", 3)
        speed, timestamp = header.get("speed"), header.get("timestamp")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   for v in (speed, timestamp)):
            raise _Refused("speed and timestamp must be finite numbers")
        image = _image(header, payload)
        self.frame += 1
        data = {"rgb_front": (self.frame, image), "imu": (self.frame, np.array(imu, np.float64)),
                "gnss": (self.frame, np.array(gnss, np.float64)), "speed": (self.frame, {"speed": float(speed)})}
        control = agent.run_step(data, float(timestamp))
        out = agent.last_output
        return {"steer": float(control.steer), "throttle": float(control.throttle), "brake": float(control.brake),
                "command": int(agent.last_command), "waypoints": np.asarray(out.waypoints, np.float64).tolist()}

    def _agent(self) -> DatakitAgent:
        if self.agent is None:
            raise _Refused("say hello first (the policy is loaded then)")
        return self.agent

    def close(self) -> None:
        if self.agent is not None:
            self.agent.destroy()
            self.agent = None


def _serve_connection(conn: socket.socket, cfg: ServeConfig) -> None:
    session = _Session(cfg)
    ops: dict[str, Callable[[Mapping[str, Any], bytes], dict[str, Any]]] = {
        "hello": session.hello, "plan": session.plan, "step": session.step}
    try:
        while True:
            try:
                header: Mapping[str, Any] = {}
                header, payload = _read_message(conn)
                op = header.get("op")
                if op == "close":
                    return
                if op not in ops:
                    raise _Refused(f"unknown op {op!r:.30} (hello, plan, step, close)")
                _send(conn, {"ok": True, **ops[op](header, payload)})
            except _Refused as e:
                _send(conn, {"ok": False, "error": str(e)})
                if e.fatal:
                    return
            except DatakitError as e:                     # the policy's own refusals (a nominal camera, …)
                _send(conn, {"ok": False, "error": str(e).splitlines()[0]})
            except (TypeError, ValueError, ArithmeticError) as e:   # a value of the wrong kind (fps "abc", …)
                what = (str(e).strip().splitlines() or [""])[0][:200]
                _send(conn, {"ok": False, "error": f"{header.get('op')}: {type(e).__name__}: {what}"})
    except (ConnectionError, OSError):
        return
    finally:
        session.close()
        conn.close()


def serve(cfg: ServeConfig, ready: Callable[[int], None] | None = None) -> int:
    """Serve the policy on ``127.0.0.1:cfg.port``, one connection at a time.

    The run is loaded once first, so a run that cannot drive is refused before anything listens.

    Args:
        cfg: the options.
        ready: called with the bound port once the server listens (the port is chosen when ``cfg.port`` is 0).

    Returns:
        The number of connections served (``cfg.connections``, or as many as came before an interrupt).

    Raises:
        CheckpointError, ConfigError, InputNotFoundError: the run does not hold a policy that can drive (as
            ``--agent pipelines/drive/carla_agent.py`` would refuse it).
        OutputNotWritableError: the port cannot be bound.
    """
    from datakit.errors import OutputNotWritableError

    DatakitAgent.standalone(CarlaAgentConfig(run=cfg.run, checkpoint=cfg.checkpoint, dataset=cfg.dataset)).destroy()
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind((LOOPBACK, cfg.port))
    except OSError as e:
        listener.close()
        raise OutputNotWritableError(f"--port {cfg.port}: cannot listen on {LOOPBACK} ({e.strerror or e}); choose "
                                     f"another port") from e
    served = 0
    with listener:
        listener.listen(1)
        if ready is not None:
            ready(listener.getsockname()[1])
        try:
            while not cfg.connections or served < cfg.connections:
                conn, _ = listener.accept()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                _serve_connection(conn, cfg)
                served += 1
        except KeyboardInterrupt:
            pass
    return served
