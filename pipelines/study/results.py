"""The study's headline table: every cell (combination × merge) over routes × training seeds, baselines first,
the paper's CARLA Town02 numbers beside ours (labelled as a reference, not a comparable figure).

Closed loop: the route logs of ``STUDY/drive/`` scored by :mod:`pipelines.scoring.metrics` (every planned
run counts), grouped by cell — a cell's runs are its routes × its training seeds, so the bootstrap
interval shows the spread over seeds too; open loop: each cell's ``eval-val.json`` per seed and their
mean; ablation: the MPN+DPN+BRN conv runs' Table V, per seed. Nothing is selected: a failed or missing
run is listed with its status. ``STUDY/results.json`` and ``STUDY/results.md`` are pure functions of those
files (rerun ``results`` after editing nothing gives the same bytes).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from datakit.safejson import write_json_atomic
from pipelines.scoring import BASELINE_POLICIES, PAPER_RESULTS, PLAN_FILE, aggregate, metrics_of_logs, read_plan
from pipelines.scoring import read_route_logs

__all__ = ["RESULTS_FORMAT", "RESULTS_FILE", "cell_of", "write_results"]

RESULTS_FORMAT = "datakit-study-results"
RESULTS_FILE = "results.json"
_OPEN_LOOP = ("w5_l1", "w10_l1", "w10_epe", "speed_mae")


def cell_of(run: dict[str, Any]) -> str:
    """A grid run's cell: ``"brn"`` or ``"<combo> · <merge>"`` (its seeds are the cell's repeats)."""
    return "brn" if run["combo"] == "brn" else f"{run['combo']} · {run['merge']}"


def _paper(cell: str) -> dict[str, Any] | None:
    combo, _, merge = cell.partition(" · ")
    for r in PAPER_RESULTS:
        if r.combo == combo and (r.merge == merge or (combo == "brn" and r.merge == "none")):
            return {"rc_pct": r.rc_pct, "in_per_km": r.in_per_km, "where": r.where}
    return None


def _open_loop(runs: list[dict[str, Any]], root: Path) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for r in runs:
        cell = out.setdefault(cell_of(r), {"seeds": {}, "mean": {}})
        path = root / r["dir"] / "eval-val.json"
        metrics = json.loads(path.read_text())["metrics"]["all"] if path.exists() else None
        cell["seeds"][str(r["seed"])] = None if metrics is None else {m: metrics.get(m) for m in _OPEN_LOOP}
    for cell in out.values():
        values = [v for v in cell["seeds"].values() if v is not None]
        for m in _OPEN_LOOP:
            xs = [v[m] for v in values if v.get(m) is not None]
            cell["mean"][m] = sum(xs) / len(xs) if xs else None
    return out


def _ablation(runs: list[dict[str, Any]], root: Path) -> dict[str, Any]:
    out = {}
    for r in runs:
        path = root / r["dir"] / "ablation-val.json"
        if path.exists():
            doc = json.loads(path.read_text())
            out[r["name"]] = {"values": doc["values"], "counts": doc["counts"], "ranking": doc["ranking"]}
    return out


def _closed_loop(drive: Path, policy_cell: dict[str, str]) -> dict[str, Any] | None:
    if not (drive / PLAN_FILE).exists():
        return None
    runs = metrics_of_logs(read_route_logs(drive), read_plan(drive / PLAN_FILE))
    by_cell = [dataclasses.replace(m, policy=policy_cell.get(m.policy, m.policy)) for m in runs]
    table = aggregate(by_cell, ("policy",))
    rows = []
    for row in table.to_dict()["rows"]:
        cell = row["key"]["policy"]
        rows.append({"cell": cell, "baseline": cell in BASELINE_POLICIES, "paper": _paper(cell), **row})
    return {"penalty_version": table.penalty_version, "bootstrap": table.to_dict()["bootstrap"], "rows": rows}


def _fmt(v: Any, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _markdown(doc: dict[str, Any]) -> str:
    lines = ["# Study results", ""]
    cl = doc["closed_loop"]
    if cl:
        lines += [f"Closed loop (penalty table {cl['penalty_version']}; mean [95% bootstrap] over routes × seeds):",
                  "", "| cell | runs | RC % | IN/km | DS % | paper RC % | paper IN/km |", "|---|---|---|---|---|---|---|"]
        for r in cl["rows"]:
            rc, ds, ipk, paper = r["rc_pct"], r["ds_pct"], r["in_per_km"], r["paper"] or {}
            ci = f" [{_fmt(rc['ci95'][0], 1)}, {_fmt(rc['ci95'][1], 1)}]" if rc.get("ci95") else ""
            lines.append(f"| {r['cell']} | {r['n']} | {_fmt(rc['mean'], 1)}{ci} | {_fmt(ipk.get('pooled'))} | "
                         f"{_fmt(ds['mean'], 1)} | {_fmt(paper.get('rc_pct'))} | {_fmt(paper.get('in_per_km'))} |")
        lines += ["", "Paper: CARLA Town02, averages over 15 runs per model (the authors' code: best 5) — a reference, not a comparable "
                      "figure.", ""]
    lines += ["Open loop (validation split, mean over seeds; m, m/s):", "",
              "| cell | seeds | " + " | ".join(_OPEN_LOOP) + " |", "|---|---|" + "---|" * len(_OPEN_LOOP)]
    for cell, v in doc["open_loop"].items():
        lines.append(f"| {cell} | {len(v['seeds'])} | " + " | ".join(_fmt(v["mean"][m], 3) for m in _OPEN_LOOP) + " |")
    lines += ["", "Runs: " + ", ".join(f"{r['name']} {r['status']}" for r in doc["runs"])]
    return "\n".join(lines) + "\n"


def write_results(study: Path, policies: Path, drive: Path | None) -> str:
    """Compute and write ``STUDY/results.json`` and ``results.md``; returns a one-line note.

    Raises:
        RouteLogError: a route log under ``drive`` is malformed (no run is skipped).
    """
    grid = json.loads((policies / "grid.json").read_text())
    runs = grid["runs"]
    policy_cell = {r["name"]: cell_of(r) for r in runs}
    doc = {"format": RESULTS_FORMAT, "version": 1,
           "runs": [{k: r.get(k) for k in ("name", "combo", "merge", "seed", "status", "dir")} for r in runs],
           "closed_loop": _closed_loop(drive, policy_cell) if drive is not None else None,
           "open_loop": _open_loop(runs, policies), "ablation": _ablation(runs, policies),
           "paper": [r.to_dict() for r in PAPER_RESULTS]}
    write_json_atomic(study / RESULTS_FILE, doc)
    (study / "results.md").write_text(_markdown(doc))
    cells = len({cell_of(r) for r in runs})
    return f"{cells} cells × {len({r['seed'] for r in runs})} seeds → {study / RESULTS_FILE}"
