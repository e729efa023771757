"""Benchmark: datakit's compiled JSON-Schema checker vs fastjsonschema on the ingest path; prints one JSON object.

The records are the measurement files of a synthetic town episode (``datakit synth``, what ingest checks for
every frame), parsed once. Per record, timed over every record, best of ``--repeats``:

- ``datakit_valid_us``: ``check_measurement`` on valid records (its generated predicate: the fast path);
- ``fastjsonschema_valid_us``: ``fastjsonschema.compile(schema)`` on the same records — the schema only;
- ``fastjsonschema_plus_finite_us``: the same plus datakit's finite/±1e20 number check, which the schema
  cannot say (JSON has no NaN, Python's parser accepts it): the work ingest must do, like for like;
- ``*_invalid_us``: records with three faults each (a NaN speed, a steer of 3, a string command): datakit
  explains all three, fastjsonschema raises at the first;
- ``messages``: what each says about one such record.

``ratio_valid`` = fastjsonschema + finite / datakit (< 1: fastjsonschema is faster). The decision rule: switch
to fastjsonschema only when it is within 10 % (ratio ≤ 1.1) *and* its messages are as clear (every problem of
a record, each with the value found).
Usage: ``.venv/bin/pip install -e '.[bench]'`` (fastjsonschema), then
``.venv/bin/python bench/schemacheck.py [--frames N] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(_ROOT))

from datakit.ingest.schemacheck import check_measurement  # noqa: E402
from datakit.limits import MAX_ABS_NUMBER  # noqa: E402
from datakit.schema import load_json_schema  # noqa: E402


def _records(frames: int) -> list[dict[str, Any]]:
    from datakit.synth import SynthConfig, synthesize

    with tempfile.TemporaryDirectory() as tmp:
        synthesize(SynthConfig(out=Path(tmp) / "raw", episodes=1, frames=frames, size=32, seed=0, workers=1))
        return [json.loads(p.read_text()) for p in sorted(Path(tmp).glob("raw/*/measurements/*.json"))]


def _faulty(record: dict[str, Any]) -> dict[str, Any]:
    bad = copy.deepcopy(record)
    bad["speed"] = float("nan")
    bad["control"]["steer"] = 3.0
    bad["command"] = "left"
    return bad


def _finite(v: Any) -> bool:
    """datakit's number rule for every value, also where the schema is open (the checker's own rule)."""
    if isinstance(v, float):
        return v == v and -MAX_ABS_NUMBER <= v <= MAX_ABS_NUMBER
    if isinstance(v, dict):
        return all(_finite(x) for x in v.values())
    if isinstance(v, list):
        return all(_finite(x) for x in v)
    return True


def _time(fn: Callable[[Any], Any], records: list[Any], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for r in records:
            fn(r)
        best = min(best, time.perf_counter() - t0)
    return best / len(records) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    import fastjsonschema

    records = _records(args.frames)
    bad = [_faulty(r) for r in records]
    check_measurement(records[0])                                 # compile datakit's checker first
    validate = fastjsonschema.compile(copy.deepcopy(load_json_schema("measurement")))   # it rewrites $refs in place

    def fjs(r: Any) -> bool:
        try:
            validate(r)
            return True
        except fastjsonschema.JsonSchemaException:
            return False

    def fjs_finite(r: Any) -> bool:
        return fjs(r) and _finite(r)

    assert all(check_measurement(r) == [] for r in records) and all(fjs_finite(r) for r in records)
    assert all(check_measurement(r) for r in bad) and not any(fjs_finite(r) for r in bad)
    out: dict[str, Any] = {"records": len(records), "repeats": args.repeats,
                           "fastjsonschema": fastjsonschema.VERSION,
                           "datakit_valid_us": _time(check_measurement, records, args.repeats),
                           "fastjsonschema_valid_us": _time(fjs, records, args.repeats),
                           "fastjsonschema_plus_finite_us": _time(fjs_finite, records, args.repeats),
                           "datakit_invalid_us": _time(check_measurement, bad, args.repeats),
                           "fastjsonschema_invalid_us": _time(fjs, bad, args.repeats)}
    out["ratio_valid"] = out["fastjsonschema_plus_finite_us"] / out["datakit_valid_us"]
    try:
        validate(bad[0])
        first = ""
    except fastjsonschema.JsonSchemaValueException as e:
        first = e.message
    out["messages"] = {"datakit": check_measurement(bad[0]), "fastjsonschema": [first]}
    as_clear = len(out["messages"]["fastjsonschema"]) >= len(out["messages"]["datakit"])
    out["switch"] = out["ratio_valid"] <= 1.1 and as_clear
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}, indent=1))


if __name__ == "__main__":
    main()
