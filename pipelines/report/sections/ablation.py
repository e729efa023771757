"""The ablation section (Table V): per run, |Δx|+|Δy| of w_near / w_far when one embedding is zeroed at the merge
input, per path type, with the paper's values beside and the along-path plots. Input: ``ablation-<split>.json``
(and ``.png``) written by ``datakit ablate`` into the run directory, read checked (``datakit.runfiles``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from datakit.errors import RunFileError
from datakit.runfiles import Int, List, Map, Num, Obj, Opt, Str, read_record
from pipelines.report.config import ReportConfig
from pipelines.report.figures import png_file
from pipelines.report.html import Raw, heading, table
from pipelines.report.section import Fragment, Section
from pipelines.scoring.reference import EMBEDDING_SYMBOLS, HORIZONS, PAPER_ORDER, PAPER_TABLE_V

__all__ = ["SECTION"]

_SKIP = {"shards", "checkpoints", "cache"}
#: What the section prints of ``ablation-<split>.json``: path type → horizon → embedding → |Δx|+|Δy|.
ABLATION = Obj({"embeddings": List(Str()), "combo": Str(), "merge": Str(), "split": Str(),
                "values": Map(Obj({h: Map(Opt(Num())) for h in HORIZONS})), "counts": Map(Int(0))},
               {"ranking": Map(List(Str()))})


def _detect(root: Path) -> list[Path] | None:
    found = sorted(p for p in root.rglob("ablation-*.json") if not (_SKIP & set(p.relative_to(root).parts)))
    return found or None


def _f(v: Any) -> str:
    return "–" if v is None else f"{v:.4f}"


def _render(paths: list[Path], cfg: ReportConfig) -> Fragment:
    parts, data = [], []
    for path in paths:
        doc = read_record(path, "the ablation table", ABLATION, RunFileError)
        cols = [e for e in PAPER_ORDER if e in doc["embeddings"]]
        rows = []
        for p, horizons in doc["values"].items():
            for h in HORIZONS:
                paper = PAPER_TABLE_V.get(p, {}).get(h, {})
                rows.append((p, h, doc["counts"].get(p), *(_f(horizons[h].get(e)) for e in cols),
                             *(_f(paper.get(e)) for e in cols)))
        head = ["path", "horizon", "frames", *(EMBEDDING_SYMBOLS[e] for e in cols),
                *(f"paper {EMBEDDING_SYMBOLS[e]}" for e in cols)]
        rank = "; ".join(f"{p}: " + " > ".join(EMBEDDING_SYMBOLS.get(e, e) for e in order)
                         for p, order in doc.get("ranking", {}).items())
        parts.append(heading(3, f"{cfg.rel(path.parent)} ({doc['combo']}, {doc['merge']}), split {doc['split']}"))
        parts.append(table(head, rows, numeric=range(2, len(head)),
                           caption=f"ranking — {rank or 'none'}; "
                                   "paper (the authors' code: CARLA Town01): η_t > ℓ_{t+1} > δ_t >> ℓ_t"))
        png = path.with_suffix(".png")
        if png.exists() or png.is_symlink():
            parts.append(png_file(png, "ablation along the path of a left and a right turn", cfg))
        data.append({"run": cfg.rel(path.parent), "values": doc["values"], "counts": doc["counts"],
                     "ranking": doc.get("ranking")})
    return Fragment(html=Raw("".join(parts)), data=data)


SECTION = Section(name="ablation", title="Ablation (Table V)", detect=_detect, render=_render)
