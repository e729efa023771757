"""Hand-written route logs for the evaluation and report tests (plain json, independent of routelog's writers)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def route(**overrides: Any) -> dict[str, Any]:
    """A valid route.json record: 500 m planned, reached, 120 s; fields overridable."""
    base = {"route": "r0", "seed": 0, "town": "SynthTown02", "weather": "WetSunset", "planned_length_m": 500.0,
            "completed_m": 500.0, "driven_m": 505.0, "duration_s": 120.0, "end": "goal", "policy": "autopilot"}
    return {**base, **overrides}


def event(t: float, kind: str, x: float = 0.0, y: float = 0.0, actor_id: int | None = None,
          actor_type: str | None = None, frame: int | None = None, **extra: Any) -> dict[str, Any]:
    """One events.jsonl object (frame = 10 Hz tick of t unless given)."""
    return {"t": t, "frame": int(round(t * 10)) if frame is None else frame, "x": x, "y": y, "kind": kind,
            "actor_id": actor_id, "actor_type": actor_type, **extra}


def write_route_dir(root: Path, name: str, record: dict[str, Any], events: list[dict[str, Any]] | None = None,
                    raw_events: str | None = None) -> Path:
    """Write ``root/name/{route.json, events.jsonl}``; ``raw_events`` replaces the events file text."""
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "route.json").write_text(json.dumps(record))
    text = raw_events if raw_events is not None else "".join(json.dumps(e) + "\n" for e in events or [])
    (d / "events.jsonl").write_text(text)
    return d


def write_evaluation(root: Path) -> Path:
    """A small evaluation folder: autopilot, straight and one policy on 2 routes × 2 seeds, with failures."""
    for seed in (0, 1):
        for r, length in (("r0", 500.0), ("r1", 400.0)):
            write_route_dir(root / "autopilot", f"{r}_s{seed}", route(route=r, seed=seed, planned_length_m=length,
                                                                       completed_m=length, driven_m=length + 5))
            write_route_dir(root / "straight", f"{r}_s{seed}", route(
                route=r, seed=seed, policy="straight", planned_length_m=length, completed_m=60.0 + 10 * seed,
                driven_m=62.0, duration_s=9.0, end="off_road"), [event(8.5, "off_road", 60.0, 4.0)])
            events = [event(30.0, "lane_invasion", 100.0, 1.0), event(31.0, "red_light", 120.0, 0.0)]
            end, completed = "goal", length
            if seed == 1 and r == "r1":
                events.append(event(50.0, "collision", 200.0, 0.0, actor_id=41, actor_type="vehicle"))
                events.append(event(50.1, "collision", 200.3, 0.0, actor_id=41, actor_type="vehicle"))
                end, completed = "collision", 200.0
            write_route_dir(root / "runs" / "brn-conv", f"{r}_s{seed}", route(
                route=r, seed=seed, policy="brn-conv<b>", planned_length_m=length, completed_m=completed,
                driven_m=completed + 3, duration_s=60.0, end=end), events)
    return root
