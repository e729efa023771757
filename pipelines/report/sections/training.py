"""The training section: every run under DIR — its stage, steps, final and best validation — and its curves.

Inputs: run directories (``config.json`` with the ``datakit-run`` marker and a ``summary.json``) under DIR; the
curves are the runs' own ``curves.png`` (redrawn by the training core after every validation), shown open. Both
JSON files are read checked (``datakit.runfiles``): a damaged one stops the report with one line naming it. A DPN
run trained without some heads says which; in a study (``DIR/study.json``) also why — the dataset had no labels
for them — as the study's train-dpn stage recorded it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from datakit.errors import DatakitError, RunFileError
from datakit.runfiles import Obj, Str, read_record
from datakit.safejson import read_json
from pipelines.common.rundir import RUN_FORMAT, SUMMARY
from pipelines.report.config import ReportConfig
from pipelines.report.figures import png_file
from pipelines.report.html import Raw, details, note, table
from pipelines.report.section import Fragment, Section, find_dirs_with

__all__ = ["SECTION"]

_METRICS = ("total", "w10_l1", "pred_msssim", "copy_msssim", "miou", "lead_acc", "light_acc")


def _detect(root: Path) -> list[Path] | None:
    runs = []
    for d in find_dirs_with(root, "summary.json"):
        config = d / "config.json"
        if not config.exists() and not config.is_symlink():
            continue                           # a summary.json of something else
        doc = read_record(config, "the run's config", error=RunFileError)
        if isinstance(doc, dict) and doc.get("format") == RUN_FORMAT:
            runs.append(d)
    return runs or None


_DPN_HEADS = ("seg", "lead", "light")        # pipelines.train.dpn.HEADS (the report imports no training code)
_LEFT_OUT = "heads left out: "               # how the study's train-dpn note names them


def _left_out_why(root: Path) -> str:
    """What the study recorded about DPN heads it left out ("" outside a study or when none were)."""

    path = root / "study.json"
    if not path.is_file():
        return ""
    try:
        doc = read_json(path, "the study record")
        text = str(((doc.get("stages") or {}).get("train-dpn") or {}).get("note") or "")
    except (DatakitError, AttributeError):
        return ""
    return text.split(_LEFT_OUT, 1)[1] if _LEFT_OUT in text else ""


def _heads_note(runs: list[Path], cfg: ReportConfig) -> str:
    notes = []
    for d in runs:
        try:
            doc = read_json(d / "config.json", "the run's config")
        except DatakitError:
            continue
        if not isinstance(doc, dict):
            continue
        heads = (doc.get("config") or {}).get("heads") if doc.get("stage") == "train-dpn" else None
        if isinstance(heads, list) and set(_DPN_HEADS) - set(heads):
            missing = ", ".join(h for h in _DPN_HEADS if h not in heads)
            notes.append(f"{cfg.rel(d)}: trained heads {', '.join(map(str, heads))}; not trained: {missing}")
    why = _left_out_why(cfg.root)
    if notes and why:
        notes.append(f"the study left them out: {why}")
    return "".join(note(n) for n in notes)


def _val(summary: dict[str, Any], which: str) -> dict[str, Any]:
    v = summary.get(which) or {}
    found = v.get("val") or v.get("metrics") or {}
    return found if isinstance(found, dict) else {}


def _num(v: Any) -> str:
    return "–" if not isinstance(v, (int, float)) or isinstance(v, bool) else f"{v:.4g}"


def _render(runs: list[Path], cfg: ReportConfig) -> Fragment:
    rows, data, figures = [], [], []
    for d in runs:
        summary = read_record(d / "summary.json", "the run's summary", SUMMARY, RunFileError)
        stage = read_record(d / "config.json", "the run's config", Obj({"stage": Str()}), RunFileError)["stage"]
        final, best = _val(summary, "final"), _val(summary, "best")
        b = summary.get("best") or {}
        rows.append((cfg.rel(d), stage, summary.get("steps"), summary.get("stopped", ""),
                     *(_num(final.get(m)) for m in ("total", "w10_l1")), _num(b.get("step")), _num(b.get("val_loss"))))
        data.append({"run": cfg.rel(d), "stage": stage, "steps": summary.get("steps"),
                     "final": {m: final.get(m) for m in _METRICS if m in final},
                     "best": {m: best.get(m) for m in _METRICS if m in best}})
        curves = d / "curves.png"
        if curves.exists() or curves.is_symlink():
            figures.append(details(f"{cfg.rel(d)} ({stage})", png_file(curves, f"curves of {cfg.rel(d)}", cfg),
                                   open=True))
    html = table(["run", "stage", "steps", "stopped", "final val loss", "final w10 L1", "best step", "best val loss"],
                 rows, id="training-runs", numeric=[2, 4, 5, 6, 7],
                 caption="every run under DIR; the final and the best validation (lowest loss) of each")
    return Fragment(html=html + Raw(_heads_note(runs, cfg) + "".join(figures)), data=data)


SECTION = Section(name="training", title="Training", detect=_detect, render=_render)
