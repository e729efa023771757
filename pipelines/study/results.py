"""The study's headline table: every cell (combination × merge) over routes × training seeds, baselines first,
the paper's CARLA Town02 numbers beside ours (labelled as a reference, not a comparable figure).

Closed loop: the route logs of every evaluation seed's folder ``STUDY/drive/s<seed>/`` scored by
:mod:`pipelines.scoring.metrics` (every planned run counts), grouped by cell — a cell's runs are its routes ×
evaluation seeds × training seeds, so the bootstrap interval shows the spread over seeds too — at the
protocol's fixed speed (the authors' 10 km/h, baselines the same), and ``STUDY/drive-speed/`` the same
policies at their speed head's speed (a second column); the on-policy rounds (DAgger): what each collected
(the policy's share of the frames, takeovers per km) and how its driver drove; open loop: each cell's
``eval-val.json`` per seed and their mean; ablation: the MPN+DPN+BRN conv runs' Table V, per seed. Nothing is
selected: a failed or missing run is listed with its status, and "best" is the cell with the highest closed-loop
RC, never an open-loop figure. ``STUDY/results.json`` and ``STUDY/results.md`` are pure functions of those files
(rerun ``results`` after editing nothing gives the same bytes).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path
from typing import Any

from datakit.errors import RunFileError
from datakit.outputs import write_atomic
from datakit.runfiles import Obj, read_record
from datakit.safejson import write_json_atomic
from datakit.synth.route import PLACE_AFTER_M, PLACE_BEFORE_M
from pipelines.common.finddirs import find_dirs_with
from pipelines.scoring import (
    BASELINE_POLICIES,
    PAPER_RESULTS,
    PLAN_FILE,
    aggregate,
    metrics_of_logs,
    read_plan,
    read_route_logs,
)

__all__ = ["RESULTS_FORMAT", "RESULTS_FILE", "cell_of", "write_results"]

RESULTS_FORMAT = "datakit-study-results"
RESULTS_FILE = "results.json"
_OPEN_LOOP = ("w5_l1", "w10_l1", "w10_epe", "speed_mae")
#: What the table reads of a run's ``eval-val.json`` and ``ablation-val.json``.
EVAL_RECORD = Obj({"metrics": Obj({"all": Obj()})})
ABLATION_RECORD = Obj({"values": Obj(), "counts": Obj(), "ranking": Obj()})


def cell_of(run: dict[str, Any]) -> str:
    """A grid run's cell: ``"brn"`` or ``"<combo> · <merge>"`` (its seeds are the cell's repeats)."""
    return "brn" if run["combo"] == "brn" else f"{run['combo']} · {run['merge']}"


def _paper(cell: str) -> dict[str, Any] | None:
    combo, _, merge = cell.partition(" · ")
    for r in PAPER_RESULTS:
        if r.combo == combo and (r.merge == merge or (combo == "brn" and r.merge == "none")):
            return {"rc_pct": r.rc_pct, "in_per_km": r.in_per_km, "where": r.where}
    return None


def _open_loop(runs: list[dict[str, Any]], dirs: list[Path]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for r, d in zip(runs, dirs):
        cell = out.setdefault(cell_of(r), {"seeds": {}, "mean": {}})
        path = d / "eval-val.json"
        metrics = read_record(path, "open-loop metrics", EVAL_RECORD, RunFileError)["metrics"]["all"] \
            if path.exists() else None
        cell["seeds"][str(r["seed"])] = None if metrics is None else {m: metrics.get(m) for m in _OPEN_LOOP}
    for cell in out.values():
        values = [v for v in cell["seeds"].values() if v is not None]
        for m in _OPEN_LOOP:
            xs = [v[m] for v in values if isinstance(v.get(m), (int, float)) and not isinstance(v.get(m), bool)]
            cell["mean"][m] = sum(xs) / len(xs) if xs else None
    return out


def _ablation(runs: list[dict[str, Any]], dirs: list[Path]) -> dict[str, Any]:
    out = {}
    for r, d in zip(runs, dirs):
        path = d / "ablation-val.json"
        if path.exists():
            doc = read_record(path, "the ablation table", ABLATION_RECORD, RunFileError)
            out[r["name"]] = {"values": doc["values"], "counts": doc["counts"], "ranking": doc["ranking"]}
    return out


def _plans(drive: Path) -> list[Path]:
    """The drive folders under ``drive`` (one per evaluation seed, or ``drive`` itself), in name order."""
    return find_dirs_with(drive, PLAN_FILE, max_depth=2) if drive.is_dir() else []


def _closed_loop(drive: Path | None, policy_cell: dict[str, str]) -> dict[str, Any] | None:
    folders = _plans(drive) if drive is not None else []
    if not folders:
        return None
    runs = [m for d in folders for m in metrics_of_logs(read_route_logs(d), read_plan(d / PLAN_FILE))]
    by_cell = [dataclasses.replace(m, policy=policy_cell.get(m.policy, m.policy)) for m in runs]
    table = aggregate(by_cell, ("policy",))
    places: dict[str, dict[str, Counter[str]]] = {}           # cell → end → place → runs (goal not counted)
    for m in by_cell:
        if m.end != "goal":
            places.setdefault(m.policy, {}).setdefault(m.end, Counter())[m.place or "not logged"] += 1
    rows = []
    for row in table.to_dict()["rows"]:
        cell = row["key"]["policy"]
        where = {end: dict(sorted(c.items())) for end, c in sorted(places.get(cell, {}).items())}
        rows.append({"cell": cell, "baseline": cell in BASELINE_POLICIES, "paper": _paper(cell), **row,
                     "ends_by_place": where})
    return {"penalty_version": table.penalty_version, "bootstrap": table.to_dict()["bootstrap"], "rows": rows,
            "folders": [str(d) for d in folders]}


def _red_per_km(row: dict[str, Any] | None) -> float | None:
    """Red lights run per km of a results row (what a speed head that stops at red lights lowers)."""
    if row is None:
        return None
    km = (row.get("in_per_km") or {}).get("km")
    return (row.get("counts") or {}).get("red_light", 0) / km if km else None


def _perception(mpn: Path | None, dpn: Path | None) -> dict[str, Any]:
    """The frozen networks against what doing nothing scores, at the checkpoint the later stages freeze (``best``,
    as caches and policies take it; the last validation where a run has no best): the MPN's predicted next frame
    against copying the last one (MS-SSIM), the DPN's lead and light accuracies against the majority class."""
    from datakit.errors import RunFileError
    from datakit.runfiles import read_record
    from pipelines.common.rundir import SUMMARY, read_metrics

    out: dict[str, Any] = {}
    for name, run, keys in (("mpn", mpn, ("pred_msssim", "copy_msssim")),
                            ("dpn", dpn, ("lead_acc", "lead_majority", "light_acc", "light_majority", "miou"))):
        path = None if run is None else run / "summary.json"
        if path is None or not path.exists():
            continue
        summary = read_record(path, "the run's summary", SUMMARY, RunFileError)
        val, step = (summary["final"] or {}).get("val") or {}, (summary["final"] or {}).get("step")
        best = (summary.get("best") or {}).get("step")
        if best is not None and best != step and (run / "metrics.jsonl").exists():
            rows = [r for r in read_metrics(run / "metrics.jsonl") if r.get("split") == "val" and r.get("step") == best]
            if rows:
                val, step = rows[-1], best
        out[name] = {"step": step, **{k: val.get(k) for k in keys}}
    return out


def _checks(per: dict[str, Any]) -> list[dict[str, Any]]:
    """The perception table's rows (results.md and the report print these): each network's metric beside what doing
    nothing scores, and whether it beats it."""
    mpn, dpn = per.get("mpn") or {}, per.get("dpn") or {}
    rows = [("MPN", mpn, "next-frame MS-SSIM", "pred_msssim", "copy the last frame", "copy_msssim")] if mpn else []
    rows += [("DPN", dpn, f"{h} accuracy", f"{h}_acc", "majority class", f"{h}_majority")
             for h in ("lead", "light") if dpn.get(f"{h}_acc") is not None]
    return [{"network": n, "step": d.get("step"), "metric": m, "ours": d.get(k), "baseline": b,
             "baseline_value": d.get(bk), "beats": None if d.get(k) is None or d.get(bk) is None else d[k] > d[bk]}
            for n, d, m, k, b, bk in rows]


def _best(closed: dict[str, Any] | None, cells: set[str]) -> str | None:
    """The cell with the highest mean closed-loop RC (ties: the first in table order); None without a drive."""
    rows = [r for r in (closed or {}).get("rows", []) if r["cell"] in cells and r["rc_pct"]["mean"] is not None]
    return max(rows, key=lambda r: r["rc_pct"]["mean"])["cell"] if rows else None


def _rounds(rounds: list[dict[str, Any]], closed: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Each on-policy round: what it collected and the closed loop of the policy that collected it."""
    by_name = {r["cell"]: r for r in (closed or {}).get("rows", [])}
    out = []
    for r in rounds:
        frames, km = r.get("frames") or 0, r.get("driven_km") or 0.0
        row = by_name.get(r["driver_name"])
        out.append({**r, "policy_share": r.get("policy_frames", 0) / frames if frames else None,
                    "takeovers_per_km": r.get("takeovers", 0) / km if km else None,
                    "driver_rc_pct": None if row is None else row["rc_pct"]["mean"],
                    "driver_runs": None if row is None else row["n"],
                    "driver_in_per_km": None if row is None else row["in_per_km"].get("pooled")})
    return out


def _speed_runs(speed: dict[str, Any]) -> str:
    """`` (N runs per cell)`` of the speed-head column, or ``""`` when it has none."""
    counts = sorted({r["n"] for r in speed.values() if not r.get("baseline")})
    return f" ({'/'.join(map(str, counts))} runs per cell)" if counts else ""


def _fmt(v: Any, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _markdown(doc: dict[str, Any]) -> str:
    lines = ["# Study results", ""]
    cl = doc["closed_loop"]
    speed = {r["cell"]: r for r in (doc.get("closed_loop_speed_head") or {}).get("rows", [])}
    if cl:
        kmh = doc["target_speed_mps"] * 3.6
        lines += [f"Closed loop at the protocol's fixed {kmh:.0f} km/h, policies and baselines (penalty table "
                  f"{cl['penalty_version']}; mean [95% bootstrap] over routes × evaluation seeds × training seeds); "
                  f"the last columns drive the same policies at their speed head's speed"
                  f"{_speed_runs(speed)}:", "",
                  "| cell | runs | RC % | IN/km | DS % | paper RC % | paper IN/km | RC % speed head "
                  "| red lights/km speed head |", "|---|---|---|---|---|---|---|---|---|"]
        for r in cl["rows"]:
            if r["cell"] not in doc["cells"] and not r["baseline"]:
                continue
            rc, ds, ipk, paper = r["rc_pct"], r["ds_pct"], r["in_per_km"], r["paper"] or {}
            ci = f" [{_fmt(rc['ci95'][0], 1)}, {_fmt(rc['ci95'][1], 1)}]" if rc.get("ci95") else ""
            sh = speed.get(r["cell"])
            lines.append(f"| {r['cell']} | {r['n']} | {_fmt(rc['mean'], 1)}{ci} | {_fmt(ipk.get('pooled'))} | "
                         f"{_fmt(ds['mean'], 1)} | {_fmt(paper.get('rc_pct'))} | {_fmt(paper.get('in_per_km'))} | "
                         f"{_fmt(sh['rc_pct']['mean'], 1) if sh else '–'} | {_fmt(_red_per_km(sh))} |")
        lines += ["", "Where the runs that did not reach the goal ended (the route's place where the car stopped: a "
                  f"junction's manoeuvre from {PLACE_BEFORE_M:g} m before its square to {PLACE_AFTER_M:g} m past "
                  "it, a bend — a corner without a junction — likewise, else the road):", "",
                  "| cell | end | runs by place |", "|---|---|---|"]
        for r in cl["rows"]:
            if r["cell"] not in doc["cells"] and not r["baseline"]:
                continue
            for end, where in r.get("ends_by_place", {}).items():
                lines.append(f"| {r['cell']} | {end} | " + ", ".join(f"{p} {n}" for p, n in
                                                                    sorted(where.items(), key=lambda x: -x[1])) + " |")
        lines += ["", f"Best cell by closed-loop RC: {doc['best'] or '–'}.",
                  "Paper: CARLA Town02, averages over 15 runs per model (the authors' code summarised the best 5) "
                  "— a reference, not a comparable figure.", ""]
    if doc.get("dagger"):
        lines += ["On-policy rounds (DAgger: the driver is the previous round's BRN-only policy; the autopilot labels "
                  "every frame and takes over when the car leaves its lane):", "",
                  "| round | driver | episodes | policy share of frames | takeovers / km | driver RC % | driver runs |",
                  "|---|---|---|---|---|---|---|"]
        for r in doc["dagger"]:
            share = "–" if r["policy_share"] is None else f"{100 * r['policy_share']:.0f} %"
            lines.append(f"| {r['round']} | {r['driver_name']} | {r.get('episodes', '–')} | {share} | "
                         f"{_fmt(r['takeovers_per_km'], 1)} | {_fmt(r['driver_rc_pct'], 1)} | "
                         f"{r.get('driver_runs') or '–'} |")
        lines.append("")
    if doc.get("perception_checks"):
        lines += ["Perception (validation at the checkpoint the policies freeze, beside doing nothing):", "",
                  "| network | step | metric | ours | baseline |", "|---|---|---|---|---|"]
        for c in doc["perception_checks"]:
            lines.append(f"| {c['network']} | {'–' if c['step'] is None else c['step']} | {c['metric']} | "
                         f"{_fmt(c['ours'], 3)} | {c['baseline']} {_fmt(c['baseline_value'], 3)} |")
        lines.append("")
    lines += ["Open loop (validation split, mean over seeds; m, m/s):", "",
              "| cell | seeds | " + " | ".join(_OPEN_LOOP) + " |", "|---|---|" + "---|" * len(_OPEN_LOOP)]
    for cell, v in doc["open_loop"].items():
        lines.append(f"| {cell} | {len(v['seeds'])} | " + " | ".join(_fmt(v["mean"][m], 3) for m in _OPEN_LOOP) + " |")
    lines += ["", "Runs: " + ", ".join(f"{r['name']} {r['status']}" for r in doc["runs"])]
    return "\n".join(lines) + "\n"


def write_results(study: Path, policies: Path, drive: Path | None, speed_drive: Path | None = None,
                  rounds: list[dict[str, Any]] | None = None, target_speed: float = 10.0 / 3.6,
                  mpn: Path | None = None, dpn: Path | None = None) -> str:
    """Compute and write ``STUDY/results.json`` and ``results.md``; returns a one-line note.

    Args:
        study: the study folder.
        policies: the evaluated grid (the last round's).
        drive: the fixed-speed drives (one folder per evaluation seed inside), or None.
        speed_drive: the speed-head drives, or None.
        rounds: the on-policy rounds as the study recorded them.
        target_speed: m/s, the fixed speed of ``drive``.
        mpn, dpn: the frozen networks' runs (their validation beside doing nothing), or None.

    Raises:
        RouteLogError: a route log under ``drive`` is malformed (no run is skipped).
        RunFileError: a damaged ``grid.json``, ``eval-val.json`` or ``ablation-val.json``.
    """
    from pipelines.train.grid import read_grid

    grid, dirs = read_grid(policies)
    runs = grid["runs"]
    policy_cell = {r["name"]: cell_of(r) for r in runs}
    cells = {cell_of(r) for r in runs}
    closed = _closed_loop(drive, policy_cell)
    perception = _perception(mpn, dpn)
    doc = {"format": RESULTS_FORMAT, "version": 2, "target_speed_mps": target_speed,
           "runs": [{k: r.get(k) for k in ("name", "combo", "merge", "seed", "status", "dir")} for r in runs],
           "cells": sorted(cells), "closed_loop": closed,
           "closed_loop_speed_head": _closed_loop(speed_drive, policy_cell),
           "best": _best(closed, cells), "dagger": _rounds(rounds or [], closed), "perception": perception,
           "perception_checks": _checks(perception), "open_loop": _open_loop(runs, dirs),
           "ablation": _ablation(runs, dirs),
           "paper": [r.to_dict() for r in PAPER_RESULTS]}
    write_json_atomic(study / RESULTS_FILE, doc)
    write_atomic(study / "results.md", _markdown(doc).encode())
    return f"{len(cells)} cells × {len({r['seed'] for r in runs})} seeds → {study / RESULTS_FILE}"
