"""The closed-loop route log: ``route.json`` + ``events.jsonl`` per driven route, ``plan.json`` per evaluation.

Layout (``docs/evaluation.md``)::

    EVAL/
      plan.json                      optional: the planned policies × (route, seed); a missing run counts
      <anything>/<route dir>/
        route.json                   one record: route, seed, town, weather, lengths, duration, end, policy
        events.jsonl                 one JSON object per event (may be empty), in any order
        topdown.png                  optional: the top-down picture of the route (shown by the report)

Readers validate every field, collect every problem and raise one :class:`~datakit.errors.RouteLogError`
line naming the file and line (``route_07_s1/events.jsonl:3: kind 'colision' is not one of …``). Every file is
read within the bounds of untrusted input (``datakit.limits``: size, nesting, 64-bit integers; a FIFO or a
device at a name is refused, not waited on) and written through ``datakit.outputs.write_atomic``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from datakit.errors import InputNotFoundError, RouteLogError
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, read_bytes_limited
from datakit.outputs import write_atomic
from datakit.safejson import JSONDecodeProblem, parse_json, read_json
from pipelines.common.finddirs import find_dirs_with

__all__ = [
    "ROUTE_FILE", "EVENTS_FILE", "PLAN_FILE", "TOPDOWN_FILE", "ROUTE_SCHEMA_VERSION",
    "EVENT_KINDS", "ACTOR_TYPES", "END_REASONS", "END_NOT_RUN", "BASELINE_POLICIES",
    "Event", "RouteRecord", "RouteLog", "PlannedRun", "Plan",
    "parse_event", "read_events", "write_events", "parse_route_record", "read_route_record", "write_route_record",
    "read_route_dir", "find_route_dirs", "read_route_logs", "read_plan",
]

ROUTE_FILE = "route.json"
EVENTS_FILE = "events.jsonl"
PLAN_FILE = "plan.json"
TOPDOWN_FILE = "topdown.png"
ROUTE_SCHEMA_VERSION = "1.0"

# Event kinds (docs/evaluation.md § events.jsonl). Collisions carry actor_type; the percentage kinds carry value.
EVENT_KINDS: tuple[str, ...] = (
    "collision", "red_light", "stop_sign", "off_road", "lane_invasion", "outside_route_lanes", "route_deviation",
    "timeout", "scenario_timeout", "blocked", "yield_emergency_vehicle", "min_speed")
PERCENT_KINDS: tuple[str, ...] = ("outside_route_lanes", "min_speed")
ACTOR_TYPES: tuple[str, ...] = ("vehicle", "pedestrian", "static")
# How a route ended. "goal": reached; the others say why it stopped early.
END_REASONS: tuple[str, ...] = ("goal", "collision", "off_road", "route_deviation", "timeout", "blocked",
                                "agent_error")
END_NOT_RUN = "not_run"     # only from plan.json: a planned run with no route log; it counts with RC 0
# Reference policies every results table shows (the expert that produced the data, a constant policy).
BASELINE_POLICIES: tuple[str, ...] = ("autopilot", "straight")

_EVENT_REQUIRED = ("t", "frame", "x", "y", "kind", "actor_id", "actor_type")
_ROUTE_REQUIRED = ("route", "seed", "town", "weather", "planned_length_m", "completed_m", "driven_m", "duration_s",
                   "end", "policy")
_COMPLETED_SLACK_M = 1.0      # completed_m may exceed planned_length_m by this much (rounding of arc lengths)
_EVENT_TIME_SLACK_S = 0.5     # an event may be stamped this long after duration_s (last tick)
_MAX_LISTED = 5               # problems listed in one error line


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _join(where: str, problems: list[str]) -> str:
    more = f"; … and {len(problems) - _MAX_LISTED} more" if len(problems) > _MAX_LISTED else ""
    return f"{where}: {len(problems)} problem(s): " + "; ".join(problems[:_MAX_LISTED]) + more


# ---- events.jsonl ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """One event of a route: when and where (ego position), what, and the other actor when there is one."""

    t: float                        # s, simulation time since the route started
    frame: int                      # simulation frame
    x: float                        # m, ego position, world frame
    y: float                        # m
    kind: str                       # one of EVENT_KINDS
    actor_id: int | None = None     # the other actor (collisions); 0 or null for static objects
    actor_type: str | None = None   # vehicle | pedestrian | static (required for collisions)
    value: float | None = None      # %, for the percentage kinds (outside_route_lanes, min_speed)
    message: str | None = None      # free text from the producer

    @property
    def key(self) -> str:
        """The infraction key the metrics count it under: ``collision_<actor_type>`` or the kind."""
        return f"collision_{self.actor_type}" if self.kind == "collision" else self.kind

    def to_dict(self) -> dict[str, Any]:
        """The JSON line form (``value``/``message`` only when set)."""
        d = asdict(self)
        return {k: v for k, v in d.items() if k in _EVENT_REQUIRED or v is not None}


def parse_event(obj: Any) -> tuple[Event | None, list[str]]:
    """Validate one decoded ``events.jsonl`` object.

    Returns:
        ``(event, [])`` when valid, else ``(None, problems)`` with every problem found.
    """
    if not isinstance(obj, dict):
        return None, [f"expected a JSON object, got {type(obj).__name__}"]
    problems = [f"{k} is missing" for k in _EVENT_REQUIRED if k not in obj]
    if problems:
        return None, problems
    t, frame, kind, aid, atype = obj["t"], obj["frame"], obj["kind"], obj["actor_id"], obj["actor_type"]
    if not _is_number(t) or t < 0:
        problems.append(f"t must be a finite number of s >= 0, got {t!r}")
    if not _is_int(frame) or frame < 0:
        problems.append(f"frame must be an integer >= 0, got {frame!r}")
    for name in ("x", "y"):
        if not _is_number(obj[name]):
            problems.append(f"{name} must be a finite number of m, got {obj[name]!r}")
    if kind not in EVENT_KINDS:
        problems.append(f"kind {kind!r} is not one of {', '.join(EVENT_KINDS)}")
    if aid is not None and not _is_int(aid):
        problems.append(f"actor_id must be an integer or null, got {aid!r}")
    if atype is not None and atype not in ACTOR_TYPES:
        problems.append(f"actor_type {atype!r} is not one of {', '.join(ACTOR_TYPES)} or null")
    if kind == "collision" and atype is None:
        problems.append("a collision must be typed: actor_type vehicle, pedestrian or static, got null")
    value = obj.get("value")
    if kind in PERCENT_KINDS and (not _is_number(value) or not 0 <= value <= 100):
        problems.append(f"{kind} needs value, a percentage in [0, 100], got {value!r}")
    elif value is not None and kind not in PERCENT_KINDS and not _is_number(value):
        problems.append(f"value must be a finite number or absent, got {value!r}")
    message = obj.get("message")
    if message is not None and not isinstance(message, str):
        problems.append(f"message must be a string or absent, got {type(message).__name__}")
    if problems:
        return None, problems
    return Event(t=float(t), frame=int(frame), x=float(obj["x"]), y=float(obj["y"]), kind=kind, actor_id=aid,
                 actor_type=atype, value=None if value is None else float(value), message=message), []


def read_events(path: Path | str) -> list[Event]:
    """Read and validate an ``events.jsonl`` (blank lines ignored; file order kept).

    Raises:
        RouteLogError: the file is missing or any line is malformed (one line listing every problem,
            each prefixed by its line number).
    """
    path = Path(path)
    try:
        data = read_bytes_limited(path, DEFAULT_LIMITS.max_member_bytes, str(path))
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise RouteLogError(f"{path}: missing; every route writes its event log, empty when nothing happened") from None
    except (OSError, UnicodeDecodeError, LimitExceeded) as e:
        raise RouteLogError(f"{path}: unreadable ({e})") from e
    events, problems = [], []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = parse_json(line, f"line {n}")          # bounded; NaN parses, the validator names it
        except JSONDecodeProblem as e:
            problems.append(str(e))
            continue
        event, bad = parse_event(obj)
        problems += [f"line {n}: {p}" for p in bad]
        if event is not None:
            events.append(event)
    if problems:
        raise RouteLogError(_join(str(path), problems))
    return events


def write_events(path: Path | str, events: Iterable[Event]) -> None:
    """Write an ``events.jsonl`` (one compact JSON object per line), atomically."""
    text = "".join(json.dumps(e.to_dict(), separators=(",", ":"), allow_nan=False) + "\n" for e in events)
    write_atomic(Path(path), text.encode("utf-8"))


# ---- route.json -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RouteRecord:
    """One driven route (``route.json``): which route, seed and policy, how far, how long, how it ended."""

    route: str                      # route id (an integer in the file is read as its decimal string)
    seed: int                       # seed of the run (traffic, pedestrians, noise)
    town: str
    weather: str
    planned_length_m: float         # m, length of the planned route
    completed_m: float              # m, route length passed (progress along the route, not the odometer)
    driven_m: float                 # m, odometer: distance the ego drove
    duration_s: float               # s, simulated time
    end: str                        # one of END_REASONS
    policy: str                     # run id of the policy, or "autopilot" / "straight"
    failure: str | None = None      # free text: why the route ended early (agent traceback line, …)
    extra: dict[str, Any] = field(default_factory=dict)   # any other field of the file, kept as is

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``extra`` merged back in, ``failure`` only when set)."""
        d = {"schema_version": ROUTE_SCHEMA_VERSION, **{k: getattr(self, k) for k in _ROUTE_REQUIRED}}
        if self.failure is not None:
            d["failure"] = self.failure
        return {**d, **{k: v for k, v in self.extra.items() if k not in d}}


def parse_route_record(obj: Any) -> tuple[RouteRecord | None, list[str]]:
    """Validate one decoded ``route.json``.

    Returns:
        ``(record, [])`` when valid, else ``(None, problems)`` with every problem found.
    """
    if not isinstance(obj, dict):
        return None, [f"expected a JSON object, got {type(obj).__name__}"]
    problems = [f"{k} is missing" for k in _ROUTE_REQUIRED if k not in obj]
    if problems:
        return None, problems
    version = obj.get("schema_version", ROUTE_SCHEMA_VERSION)
    if version != ROUTE_SCHEMA_VERSION:
        problems.append(f"schema_version {version!r}, this datakit reads {ROUTE_SCHEMA_VERSION!r}")
    route = obj["route"]
    if not (isinstance(route, str) and route) and not _is_int(route):
        problems.append(f"route must be a non-empty string or an integer, got {route!r}")
    if not _is_int(obj["seed"]):
        problems.append(f"seed must be an integer, got {obj['seed']!r}")
    for name in ("town", "weather", "policy"):
        if not isinstance(obj[name], str) or not obj[name]:
            problems.append(f"{name} must be a non-empty string, got {obj[name]!r}")
    for name in ("planned_length_m", "completed_m", "driven_m", "duration_s"):
        v = obj[name]
        if not _is_number(v) or v < 0 or (name == "planned_length_m" and v == 0):
            problems.append(f"{name} must be a finite number {'> 0' if name == 'planned_length_m' else '>= 0'}, "
                            f"got {v!r}")
    if not problems and obj["completed_m"] > obj["planned_length_m"] + _COMPLETED_SLACK_M:
        problems.append(f"completed_m {obj['completed_m']} exceeds planned_length_m {obj['planned_length_m']}")
    if obj["end"] not in END_REASONS:
        problems.append(f"end {obj['end']!r} is not one of {', '.join(END_REASONS)}")
    failure = obj.get("failure")
    if failure is not None and not isinstance(failure, str):
        problems.append(f"failure must be a string or absent, got {type(failure).__name__}")
    if problems:
        return None, problems
    known = set(_ROUTE_REQUIRED) | {"failure", "schema_version"}
    return RouteRecord(route=str(route), seed=obj["seed"], town=obj["town"], weather=obj["weather"],
                       planned_length_m=float(obj["planned_length_m"]), completed_m=float(obj["completed_m"]),
                       driven_m=float(obj["driven_m"]), duration_s=float(obj["duration_s"]), end=obj["end"],
                       policy=obj["policy"], failure=failure,
                       extra={k: v for k, v in sorted(obj.items()) if k not in known}), []


def _load_json(path: Path) -> Any:
    try:                      # bounded; NaN parses, the validators name the field that holds it
        return read_json(path, "a route log", error=RouteLogError, allow_nan=True)
    except InputNotFoundError:
        raise RouteLogError(f"{path}: missing") from None


def read_route_record(path: Path | str) -> RouteRecord:
    """Read and validate a ``route.json``.

    Raises:
        RouteLogError: missing, not JSON, or any field invalid (one line listing every problem).
    """
    path = Path(path)
    record, problems = parse_route_record(_load_json(path))
    if problems:
        raise RouteLogError(_join(str(path), problems))
    assert record is not None
    return record


def write_route_record(path: Path | str, record: RouteRecord) -> None:
    """Write a ``route.json``, atomically."""
    write_atomic(Path(path), (json.dumps(record.to_dict(), indent=1, allow_nan=False) + "\n").encode("utf-8"))


# ---- one route directory ------------------------------------------------------------------------


@dataclass(frozen=True)
class RouteLog:
    """A validated route directory: its record, its events (file order) and where it was read from."""

    path: Path
    record: RouteRecord
    events: tuple[Event, ...]

    @property
    def run(self) -> tuple[str, str, int]:
        """``(policy, route, seed)``: what identifies the run."""
        return self.record.policy, self.record.route, self.record.seed


def _consistency(record: RouteRecord, events: list[Event]) -> list[str]:
    """Problems between a record and its events: an end reason the log does not show, events after the end."""
    problems = []
    kinds = {e.kind for e in events}
    for end in ("collision", "off_road"):
        if record.end == end and end not in kinds:
            problems.append(f"end is {end!r} but {EVENTS_FILE} has no {end} event")
    late = [e for e in events if e.t > record.duration_s + _EVENT_TIME_SLACK_S]
    if late:
        problems.append(f"{len(late)} event(s) after duration_s {record.duration_s} s (first at t={late[0].t} s)")
    return problems


def read_route_dir(path: Path | str) -> RouteLog:
    """Read and validate one route directory (``route.json`` + ``events.jsonl``).

    Args:
        path: the route directory.

    Returns:
        The validated :class:`RouteLog`.

    Raises:
        RouteLogError: a file is missing or malformed, or the two disagree (e.g. ``end`` is
            ``collision`` and no collision event is logged); one line naming the file.
    """
    path = Path(path)
    if not path.is_dir():
        raise RouteLogError(f"{path}: not a route directory (expected a folder with {ROUTE_FILE} and {EVENTS_FILE})")
    record = read_route_record(path / ROUTE_FILE)
    events = read_events(path / EVENTS_FILE)
    problems = _consistency(record, events)
    if problems:
        raise RouteLogError(_join(str(path), problems))
    return RouteLog(path=path, record=record, events=tuple(events))


def find_route_dirs(root: Path | str, max_depth: int = 6) -> list[Path]:
    """Every directory at or under ``root`` holding a ``route.json``, sorted (hidden folders, ``shards/`` and
    ``checkpoints/`` are not searched; nor is anything below a route directory)."""
    return find_dirs_with(root, ROUTE_FILE, max_depth)


def read_route_logs(root: Path | str) -> list[RouteLog]:
    """Read every route directory under ``root`` (:func:`find_route_dirs`), sorted by (policy, route, seed).

    Raises:
        RouteLogError: any directory is malformed (the first one, with all its problems; none is skipped),
            or two directories hold the same (policy, route, seed).
    """
    logs = [read_route_dir(p) for p in find_route_dirs(root)]
    seen: dict[tuple[str, str, int], Path] = {}
    for log in logs:
        if log.run in seen:
            policy, route, seed = log.run
            raise RouteLogError(f"{log.path} and {seen[log.run]} both hold policy {policy!r} route {route!r} "
                                f"seed {seed}: a run may be counted once")
        seen[log.run] = log.path
    return sorted(logs, key=lambda g: g.run)


# ---- plan.json ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedRun:
    """One planned (route, seed): what a missing run is counted as (RC 0, nothing driven)."""

    route: str
    seed: int
    town: str = "?"
    weather: str = "?"
    planned_length_m: float = math.nan   # m, when the plan knows it


@dataclass(frozen=True)
class Plan:
    """``plan.json``: every policy is to drive every planned run; nothing outside it may be counted."""

    policies: tuple[str, ...]
    runs: tuple[PlannedRun, ...]

    def expected(self) -> list[tuple[str, PlannedRun]]:
        """(policy, run) for every planned combination, sorted."""
        return sorted(((p, r) for p in self.policies for r in self.runs), key=lambda x: (x[0], x[1].route, x[1].seed))


def read_plan(path: Path | str) -> Plan:
    """Read and validate a ``plan.json``: ``{"policies": [...], "routes": [{"route", "seed", ...}, ...]}``.

    Raises:
        RouteLogError: missing, not JSON, or malformed (every problem listed).
    """
    path = Path(path)
    obj = _load_json(path)
    problems: list[str] = []
    if not isinstance(obj, dict):
        raise RouteLogError(f"{path}: expected a JSON object with policies and routes")
    policies = obj.get("policies")
    if not isinstance(policies, list) or not policies or not all(isinstance(p, str) and p for p in policies):
        problems.append(f"policies must be a non-empty list of strings, got {policies!r}")
    routes = obj.get("routes")
    runs: list[PlannedRun] = []
    if not isinstance(routes, list) or not routes:
        problems.append("routes must be a non-empty list of {route, seed, ...} objects")
        routes = []
    for i, r in enumerate(routes):
        if not isinstance(r, Mapping) or "route" not in r or not _is_int(r.get("seed")):
            problems.append(f"routes[{i}] must hold route and an integer seed, got {r!r}")
            continue
        length = r.get("planned_length_m", math.nan)
        runs.append(PlannedRun(route=str(r["route"]), seed=r["seed"], town=str(r.get("town", "?")),
                               weather=str(r.get("weather", "?")),
                               planned_length_m=float(length) if _is_number(length) else math.nan))
    keys = [(r.route, r.seed) for r in runs]
    if len(set(keys)) != len(keys):
        problems.append("routes lists the same (route, seed) more than once")
    if isinstance(policies, list) and len(set(map(str, policies))) != len(policies):
        problems.append("policies lists the same policy more than once")
    if problems:
        raise RouteLogError(_join(str(path), problems))
    return Plan(policies=tuple(policies), runs=tuple(runs))
