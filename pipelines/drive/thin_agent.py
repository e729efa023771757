"""A thin CARLA leaderboard agent that drives a datakit policy served by ``datakit serve-policy``.

For CARLA stacks whose Python cannot import datakit (TransFuser/LBC: CARLA 0.9.10, leaderboard 1.0, Python
3.7; leaderboard 2.x on CARLA 0.9.14/0.9.15): this one file needs only the standard library and numpy, and
parses as Python 3.7. Copy it anywhere; start the server beside CARLA (``docs/carla.md``)::

    datakit serve-policy runs/POLICY --port 5555                       # datakit's Python (>= 3.11)
    python leaderboard/leaderboard_evaluator.py --agent thin_agent.py --agent-config agent.json ...

``agent.json``: ``{"port": 5555, "target_speed": 2.78}`` — ``port`` (and ``host``, loopback only) for the
connection; ``target_speed``, ``max_speed``, ``jpeg_quality``, ``fps`` are sent to the server (the fields of
datakit's own agent config). The agent forwards the leaderboard's plan and, every tick, its sensors (camera
BGRA, IMU, GNSS, speedometer) and returns the server's ``VehicleControl``: the same numbers datakit's
in-process agent (``pipelines/drive/carla_agent.py``) computes. Protocol: ``pipelines/drive/server.py``.
"""

import json
import socket
import struct

import numpy as np

try:                                              # the CARLA Python API, when installed
    import carla

    VehicleControl = carla.VehicleControl
except ImportError:
    carla = None

    class VehicleControl(object):
        """Stand-in for ``carla.VehicleControl`` (the fields the leaderboard reads)."""

        def __init__(self, throttle=0.0, steer=0.0, brake=0.0, hand_brake=False, reverse=False,
                     manual_gear_shift=False, gear=0):
            self.throttle, self.steer, self.brake = throttle, steer, brake
            self.hand_brake, self.reverse = hand_brake, reverse
            self.manual_gear_shift, self.gear = manual_gear_shift, gear

try:                                              # the leaderboard's agent base class, when installed
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track
except ImportError:
    from enum import Enum

    class Track(Enum):
        SENSORS = "SENSORS"
        MAP = "MAP"

    class AutonomousAgent(object):
        """Stand-in for the leaderboard's base class: stores the plan as given (no downsampling)."""

        def __init__(self, *args, **kwargs):
            self.track = Track.SENSORS
            self._global_plan = None
            self._global_plan_world_coord = None

        def set_global_plan(self, global_plan_gps, global_plan_world_coord):
            self._global_plan = list(global_plan_gps)
            self._global_plan_world_coord = list(global_plan_world_coord)

PROTOCOL = 1                                      # pipelines/drive/server.py PROTOCOL
LOOPBACK = ("127.0.0.1", "localhost", "::1")
SERVER_OPTIONS = ("target_speed", "max_speed", "jpeg_quality", "fps")
_LENGTH = struct.Struct(">I")
_MAX_HEADER = 1 << 20


def get_entry_point():
    """The agent class the leaderboard instantiates."""
    return "DatakitThinAgent"


class ServerError(RuntimeError):
    """The server refused a request; the message is its one line."""


def road_option(option):
    """A RoadOption (the leaderboard's enum, its name, or an int) as its int value."""
    names = {"VOID": -1, "LEFT": 1, "RIGHT": 2, "STRAIGHT": 3, "LANEFOLLOW": 4, "CHANGELANELEFT": 5,
             "CHANGELANERIGHT": 6}
    value = getattr(option, "value", option)
    if isinstance(value, str):
        value = names[value.rsplit(".", 1)[-1].upper()]
    return int(value)


class PolicyClient(object):
    """One connection to ``datakit serve-policy``: ``request(header, payload) -> response``."""

    def __init__(self, host="127.0.0.1", port=5555, timeout=60.0):
        if host not in LOOPBACK:
            raise ValueError("datakit serve-policy listens on the loopback only; host must be one of %s, got %r"
                             % (", ".join(LOOPBACK), host))
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _read(self, n):
        chunks, left = [], n
        while left:
            chunk = self.sock.recv(min(left, 1 << 20))
            if not chunk:
                raise ConnectionError("datakit serve-policy closed the connection")
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)

    def request(self, header, payload=b""):
        header = dict(header, payload=len(payload))
        data = json.dumps(header).encode("utf-8")
        self.sock.sendall(_LENGTH.pack(len(data)) + data + payload)
        n = _LENGTH.unpack(self._read(_LENGTH.size))[0]
        if n > _MAX_HEADER:
            raise ServerError("response of %d bytes: not a datakit server" % n)
        doc = json.loads(self._read(n).decode("utf-8"))
        if not doc.get("ok"):
            raise ServerError(doc.get("error", "the server refused the request"))
        return doc

    def close(self):
        try:
            data = json.dumps({"op": "close", "payload": 0}).encode("utf-8")
            self.sock.sendall(_LENGTH.pack(len(data)) + data)
        except OSError:
            pass
        self.sock.close()


class DatakitThinAgent(AutonomousAgent):
    """The leaderboard agent (SENSORS track) whose policy runs in ``datakit serve-policy``."""

    def setup(self, path_to_conf_file):
        """Connect to the server named by the agent config and ask it for the policy's sensors."""
        self.track = Track.SENSORS
        with open(path_to_conf_file) as f:
            conf = json.load(f)
        unknown = sorted(set(conf) - set(SERVER_OPTIONS) - {"host", "port"})
        if unknown:
            raise ValueError("%s: unknown option(s) %s (known: host, port, %s)"
                             % (path_to_conf_file, ", ".join(unknown), ", ".join(SERVER_OPTIONS)))
        self.client = PolicyClient(conf.get("host", "127.0.0.1"), conf.get("port", 5555))
        hello = self.client.request({"op": "hello", "protocol": PROTOCOL,
                                     "config": dict((k, conf[k]) for k in SERVER_OPTIONS if k in conf)})
        self._sensors = hello["sensors"]
        self.policy = hello["policy"]
        self._planned = False
        self.last_command = None
        self.last_waypoints = None

    def sensors(self):
        """The sensors the server's policy needs (the training data's camera, IMU, GNSS, speedometer)."""
        return [dict(s) for s in self._sensors]

    def _send_plan(self):
        plan = self._global_plan or []
        if not plan:
            raise ValueError("DatakitThinAgent: no route (set_global_plan was not called)")
        self.client.request({"op": "plan", "gps": [[float(p[0]["lat"]), float(p[0]["lon"])] for p in plan],
                             "commands": [road_option(p[1]) for p in plan]})
        self._planned = True

    def run_step(self, input_data, timestamp):
        """One tick: the sensors to the server, its control back."""
        if not self._planned:
            self._send_plan()
        ids = dict((s["type"], s["id"]) for s in self._sensors)
        image = np.ascontiguousarray(input_data[ids["sensor.camera.rgb"]][1], dtype=np.uint8)
        speed = input_data[ids["sensor.speedometer"]][1]
        speed = speed.get("speed", 0.0) if isinstance(speed, dict) else speed
        header = {"op": "step", "timestamp": float(timestamp), "image": list(image.shape),
                  "imu": [float(v) for v in np.asarray(input_data[ids["sensor.other.imu"]][1], np.float64)],
                  "gnss": [float(v) for v in np.asarray(input_data[ids["sensor.other.gnss"]][1], np.float64)],
                  "speed": float(speed or 0.0)}
        out = self.client.request(header, image.tobytes())
        self.last_command, self.last_waypoints = out["command"], out["waypoints"]
        return VehicleControl(throttle=out["throttle"], steer=out["steer"], brake=out["brake"])

    def destroy(self):
        """Close the connection (the server keeps serving the next one)."""
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
            self.client = None
