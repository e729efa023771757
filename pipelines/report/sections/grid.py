"""The grid section: the study's headline table — RC, IN/km and driving score with 95% intervals per
combination × merge over routes × seeds, baselines first, the paper's numbers beside (a reference) — and the
open-loop table per cell. Input: ``results.json`` of ``datakit study`` (``pipelines.study.results``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipelines.report.config import ReportConfig
from pipelines.report.html import Raw, esc, note, table
from pipelines.report.section import Fragment, Section, find_dirs_with

__all__ = ["SECTION"]

RESULTS_FORMAT = "datakit-study-results"


def _detect(root: Path) -> Path | None:
    for d in find_dirs_with(root, "results.json", max_depth=2):
        try:
            doc = json.loads((d / "results.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and doc.get("format") == RESULTS_FORMAT:
            return d / "results.json"
    return None


def _f(v: Any, digits: int = 1) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _ci(s: dict[str, Any], digits: int = 1) -> str:
    ci = s.get("ci95")
    return _f(s.get("mean"), digits) + (f" [{_f(ci[0], digits)}, {_f(ci[1], digits)}]" if ci else "")


def _render(path: Path, cfg: ReportConfig) -> Fragment:
    doc = json.loads(path.read_text())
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
                                                     if ipk.get("ci95") else ""),
                         _ci(r["ds_pct"]), _f(paper.get("rc_pct"), 2), _f(paper.get("in_per_km"), 2)))
        parts.append(table(["cell", "runs", "routes × seeds", "RC %", "IN/km", "DS %", "paper RC %", "paper IN/km"],
                           rows, id="grid-results", numeric=range(1, 8),
                           caption=f"closed loop in the held-out town and weather; mean [95% bootstrap] over every "
                                   f"planned run (routes × training seeds); penalty table {cl['penalty_version']}. "
                                   f"Paper: CARLA Town02 — a reference, not a comparable figure."))
    else:
        parts.append(note("no closed-loop results (a study from --dataset skips driving)"))
    ol = doc.get("open_loop") or {}
    metrics = ("w5_l1", "w10_l1", "w10_epe", "speed_mae")
    parts.append(table(["cell", "seeds", *metrics],
                       [(c, len(v["seeds"]), *(_f(v["mean"][m], 3) for m in metrics)) for c, v in ol.items()],
                       id="grid-open-loop", numeric=range(1, 6),
                       caption="open loop on the validation split: mean over the cell's seeds (m; m/s)"))
    status = [(r["name"], r["combo"], r["merge"] or "–", r["seed"], r["status"]) for r in doc.get("runs", [])]
    parts.append(table(["run", "combination", "merge", "seed", "status"], status, id="grid-runs",
                       caption="every planned run, whatever its status (nothing is selected)"))
    return Fragment(html="".join(parts), data={"closed_loop": cl, "open_loop": ol, "runs": doc.get("runs")})


SECTION = Section(name="grid", title="Results: combination × merge", detect=_detect, render=_render)
