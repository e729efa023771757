"""The grid section: the study's headline table — RC, IN/km and driving score with 95% intervals per
combination × merge over routes × seeds, baselines first, the paper's numbers beside (a reference) — the
on-policy rounds (policy share, takeovers per km, the driver's closed loop), perception against doing nothing,
and the open-loop table per cell. Input: ``results.json`` of ``datakit study`` (``pipelines.study.results``),
read checked (``datakit.runfiles``: every value the tables print has the type it is printed as)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from datakit.errors import RunFileError
from datakit.runfiles import Bool, Enum, Int, List, Map, Num, Obj, Opt, Str, read_record
from pipelines.report.config import ReportConfig
from pipelines.report.html import Raw, esc, note, table
from pipelines.report.section import Fragment, Section, find_dirs_with

__all__ = ["SECTION"]

RESULTS_FORMAT = "datakit-study-results"
_VALUE = Opt(Num())
_SUMMARY = Obj(optional={"mean": _VALUE, "pooled": _VALUE, "ci95": Opt(List(_VALUE, 2))})
#: What the section prints of ``results.json``.
RESULTS = Obj({"format": Enum((RESULTS_FORMAT,)),
               "closed_loop": Opt(Obj({"penalty_version": Str(),
                                       "rows": List(Obj({"cell": Str(), "baseline": Bool(), "n": Int(0),
                                                         "routes": Int(0), "seeds": Int(0), "rc_pct": _SUMMARY,
                                                         "in_per_km": _SUMMARY, "ds_pct": _SUMMARY},
                                                        {"paper": Opt(Obj(optional={"rc_pct": _VALUE,
                                                                                    "in_per_km": _VALUE}))}))})),
               "open_loop": Map(Obj({"seeds": Obj(), "mean": Map(_VALUE)}))},
              {"runs": List(Obj({"name": Str(), "combo": Str(), "merge": Opt(Str()), "seed": Int(0),
                                 "status": Str()})),
               "dagger": List(Obj({"round": Int(0), "driver_name": Str()},
                                  {"episodes": Int(0), "policy_share": _VALUE, "takeovers_per_km": _VALUE,
                                   "driver_rc_pct": _VALUE, "driver_runs": Opt(Int(0)),
                                   "driver_in_per_km": _VALUE})),
               "perception_checks": List(Obj({"network": Str(), "step": Opt(Int(0)), "metric": Str(), "ours": _VALUE,
                                              "baseline": Str(), "baseline_value": _VALUE, "beats": Opt(Bool())}))})


def _detect(root: Path) -> Path | None:
    for d in find_dirs_with(root, "results.json", max_depth=2):
        doc = read_record(d / "results.json", "the study's results", error=RunFileError)
        if isinstance(doc, dict) and doc.get("format") == RESULTS_FORMAT:
            return d / "results.json"
    return None


def _f(v: Any, digits: int = 1) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _ci(s: dict[str, Any], digits: int = 1) -> str:
    ci = s.get("ci95")
    return _f(s.get("mean"), digits) + (f" [{_f(ci[0], digits)}, {_f(ci[1], digits)}]" if ci and len(ci) == 2 else "")


def _render(path: Path, cfg: ReportConfig) -> Fragment:
    doc = read_record(path, "the study's results", RESULTS, RunFileError)
    parts = []
    cl = doc.get("closed_loop")
    if cl:
        rows = []
        for r in cl["rows"]:
            paper = r.get("paper") or {}
            name = esc(r["cell"]) + (Raw(" <em>(baseline)</em>") if r["baseline"] else "")
            ipk = r["in_per_km"]
            rows.append((Raw(name), r["n"], f"{r['routes']} × {r['seeds']}", _ci(r["rc_pct"]),
                         _f(ipk.get("pooled"), 2) + (f" [{_f(ipk['ci95'][0], 2)}, {_f(ipk['ci95'][1], 2)}]"
                                                     if ipk.get("ci95") and len(ipk["ci95"]) == 2 else ""),
                         _ci(r["ds_pct"]), _f(paper.get("rc_pct"), 2), _f(paper.get("in_per_km"), 2)))
        parts.append(table(["cell", "runs", "routes × seeds", "RC %", "IN/km", "DS %", "paper RC %", "paper IN/km"],
                           rows, id="grid-results", numeric=range(1, 8),
                           caption=f"closed loop in the held-out town and weather; mean [95% bootstrap] over every "
                                   f"planned run (routes × training seeds); penalty table {cl['penalty_version']}. "
                                   f"Paper: CARLA Town02 — a reference, not a comparable figure."))
    else:
        parts.append(note("no closed-loop results (a study from --dataset skips driving)"))
    rounds = doc.get("dagger") or []
    if rounds:
        parts.append(table(
            ["round", "driver", "episodes", "policy share of frames %", "takeovers / km", "driver RC %",
             "driver IN/km", "driver runs"],
            [(r["round"], r["driver_name"], r.get("episodes", "–"),
              _f(None if r.get("policy_share") is None else 100 * r["policy_share"], 0),
              _f(r.get("takeovers_per_km")), _f(r.get("driver_rc_pct")), _f(r.get("driver_in_per_km"), 2),
              r.get("driver_runs") or "–") for r in rounds],
            id="grid-dagger", numeric=(0, *range(2, 8)),
            caption="on-policy rounds (DAgger): the previous round's BRN-only policy drives, the autopilot labels "
                    "every frame and takes over when the car leaves its lane; the driver's closed loop beside"))
    checks = doc.get("perception_checks") or []
    if checks:
        parts.append(table(["network", "step", "metric", "ours", "baseline", "beats it"],
                           [(c["network"], "–" if c["step"] is None else c["step"], c["metric"], _f(c["ours"], 3),
                             f"{c['baseline']} {_f(c['baseline_value'], 3)}",
                             "–" if c["beats"] is None else ("yes" if c["beats"] else "no")) for c in checks],
                           id="grid-perception", numeric=(1, 3),
                           caption="perception on the validation split at the checkpoint the policies freeze, "
                                   "beside doing nothing"))
    ol = doc.get("open_loop") or {}
    metrics = ("w5_l1", "w10_l1", "w10_epe", "speed_mae")
    parts.append(table(["cell", "seeds", *metrics],
                       [(c, len(v["seeds"]), *(_f(v["mean"].get(m), 3) for m in metrics)) for c, v in ol.items()],
                       id="grid-open-loop", numeric=range(1, 6),
                       caption="open loop on the validation split: mean over the cell's seeds (m; m/s)"))
    status = [(r["name"], r["combo"], r["merge"] or "–", r["seed"], r["status"]) for r in doc.get("runs", [])]
    parts.append(table(["run", "combination", "merge", "seed", "status"], status, id="grid-runs",
                       caption="every planned run, whatever its status (nothing is selected)"))
    return Fragment(html="".join(parts), data={"closed_loop": cl, "open_loop": ol, "runs": doc.get("runs"),
                                               "dagger": rounds, "perception": checks})


SECTION = Section(name="grid", title="Results: combination × merge", detect=_detect, render=_render)
