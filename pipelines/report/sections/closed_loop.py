"""The closed-loop section: results per policy (RC, IN/km, driving score with 95% intervals, baselines first,
the paper's numbers beside them), the penalty table, and every run with how it ended.

Inputs: the route directories under DIR (``docs/evaluation.md``) and ``plan.json`` when there is one: one block
per drive folder (a folder holding a ``plan.json``, e.g. a study's ``drive/s0``, ``drive/s1`` and
``drive-speed/s0``: each its own route set or protocol), or the route directories found when there is none. The
top-down picture of a route is the route directory's ``topdown.png`` when the drive stage wrote one; until
then its cell is an empty slot (``<span class="slot" data-slot="topdown">``). Rollout videos (``front.mp4``,
H.264, ``datakit drive --record``) are embedded as playable ``<video>`` elements, the first
:data:`MAX_VIDEOS` of at most :data:`MAX_VIDEO_BYTES` each; the others are listed by path.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from datakit.errors import RouteLogError
from pipelines.report.config import ReportConfig
from pipelines.report.figures import MP4_BRAND, figure, figure_png, mp4_video, png_file, png_img
from pipelines.report.html import Raw, details, esc, heading, note, table
from pipelines.report.section import Fragment, Section, find_dirs_with
from pipelines.scoring import (
    LEADERBOARD_2X,
    PAPER_RESULTS,
    PLAN_FILE,
    TOPDOWN_FILE,
    RouteMetrics,
    aggregate,
    find_route_dirs,
    format_ratio,
    format_summary,
    metrics_of_logs,
    read_plan,
    read_route_logs,
)
from pipelines.scoring.metrics import ResultsTable

__all__ = ["SECTION", "ClosedLoopInputs", "MAX_VIDEOS", "MAX_VIDEO_BYTES", "VIDEO_NAME"]

VIDEO_NAME = "front.mp4"             # pipelines.drive.record.VIDEO_FILE["mp4"] (the report imports no drive code)
MAX_VIDEOS = 8                       # videos embedded in the page
MAX_VIDEO_BYTES = 8 << 20            # bytes of one embedded video


@dataclass(frozen=True)
class ClosedLoopInputs:
    """The route directories found and the plan that goes with them."""

    root: Path
    routes: tuple[Path, ...]
    plan: Path | None


def _detect(root: Path) -> list[ClosedLoopInputs] | None:
    routes = find_route_dirs(root)
    if not routes:
        return None
    plans = [d / PLAN_FILE for d in find_dirs_with(root, PLAN_FILE, max_depth=3)]
    if not plans:
        return [ClosedLoopInputs(root=root, routes=tuple(routes), plan=None)]
    folders = sorted(p.parent for p in plans)
    outside = [r for r in routes if not any(f == r or f in r.parents for f in folders)]
    if outside:
        raise RouteLogError(f"{outside[0]}: a route log outside every drive folder with a {PLAN_FILE} "
                            f"({', '.join(str(f) for f in folders[:3])}); report one evaluation at a time")
    return [ClosedLoopInputs(root=f, routes=tuple(r for r in routes if f == r or f in r.parents), plan=f / PLAN_FILE)
            for f in folders]


def _results_table(results: ResultsTable, suffix: str = "") -> str:
    rows = []
    for r in results.rows:
        policy = esc(r.key["policy"]) + (Raw(" <em>(baseline)</em>") if r.baseline else "")
        ipk = r.in_per_km
        spread = f" ± {ipk.std:.2f}" if ipk.std is not None else ""
        per_run = "n/a" if ipk.mean is None else f"{ipk.mean:.2f}" + spread
        if ipk.n_undefined:
            per_run += f" ({ipk.n_undefined} run(s) drove nothing)"
        rows.append((Raw(policy), r.n, f"{r.routes} × {r.seeds}", format_summary(r.rc_pct), format_ratio(ipk),
                     per_run, format_summary(r.ds_pct), format_summary(r.penalty, 3),
                     ", ".join(f"{k} {v}" for k, v in r.ends.items())))
    return table(["policy", "runs", "routes × seeds", "RC %", "IN/km pooled", "IN/km per run", "DS %", "penalty",
                  "ends"], rows, id=f"closed-loop-results{suffix}", numeric=range(1, 8),
                 caption="mean ± std [95% bootstrap interval] over runs; IN/km pooled = Σ infractions / Σ km")


def _penalty_table(results: ResultsTable) -> str:
    p = results.penalty
    rows = [(k, f"{v:.2f}") for k, v in p["factors"].items()]
    rows += [(k, f"{rule}, base {base}") for k, (base, rule) in p["percent"].items()]
    return table(["infraction", "factor per event"], rows, caption=f"penalty table {p['version']}", numeric=[1])


def _paper_table() -> str:
    rows = [(r.combo, r.merge, f"{r.rc_pct:.2f}", f"{r.in_per_km:.2f}", r.where) for r in PAPER_RESULTS]
    return table(["embeddings", "merge", "RC %", "IN/km", "where"], rows, id="closed-loop-paper", numeric=[2, 3],
                 caption="the paper's numbers (CARLA Town02, averages over 15 runs; our tables follow its "
                         "definitions, the authors' public code keeps the best 5 episodes and counts lane invasions "
                         "only): a scale, "
                         "not comparable one to one")


_THUMB_PX = 360          # px, longest side of a route's top-down picture in the page (the file keeps its size)


def _topdown(source: str | None, cfg: ReportConfig) -> str:
    path = Path(source) / TOPDOWN_FILE if source else None
    if path is not None and (path.exists() or path.is_symlink()):
        return png_file(path, "top-down view of the route", cfg, cls="topdown", max_px=_THUMB_PX)
    return Raw('<span class="slot" data-slot="topdown"></span>')


def _videos(runs: list[RouteMetrics], cfg: ReportConfig) -> str:
    """The recorded rollouts: embedded H.264 players, the rest listed (a page of dozens of videos stays light)."""
    found = [(m, Path(m.source) / VIDEO_NAME) for m in runs if m.source and (Path(m.source) / VIDEO_NAME).is_file()]
    if not found:
        return ""
    shown, listed = [], []
    for m, path in found:
        data = path.read_bytes() if path.stat().st_size <= MAX_VIDEO_BYTES and len(shown) < MAX_VIDEOS else b""
        label = f"{m.policy} {m.route} seed {m.seed}: {m.end}"
        if data[4:8] == MP4_BRAND:
            shown.append(f"<figure>{mp4_video(data, label)}<figcaption>{esc(label)}</figcaption></figure>")
        else:
            listed.append(cfg.rel(path))
    body = '<div class="row">' + "".join(shown) + "</div>\n"
    if listed:
        body += note(f"{len(listed)} more video(s) not embedded (at most {MAX_VIDEOS}, {MAX_VIDEO_BYTES >> 20} MiB "
                     f"each): {', '.join(listed[:10])}" + (" …" if len(listed) > 10 else ""))
    return details(f"rollout videos ({len(found)})", body, open=True)


def _runs_table(runs: list[RouteMetrics], cfg: ReportConfig, suffix: str = "") -> str:
    rows = []
    for m in runs:
        ipk = f"{m.in_per_km:.2f}" if m.in_per_km is not None else Raw(f"n/a: {esc(m.in_per_km_note)}")
        rows.append((m.policy, m.route, m.seed, m.town, m.weather, m.end, m.place or "", m.failure or "",
                     f"{m.rc_pct:.1f}",
                     f"{m.driven_km:.3f}", m.in_count, ipk, f"{m.penalty:.3f}", f"{m.ds_pct:.1f}",
                     ", ".join(f"{k} {v}" for k, v in m.counts.items()), m.collisions_merged, _topdown(m.source, cfg)))
    return table(["policy", "route", "seed", "town", "weather", "end", "where", "failure", "RC %", "km", "IN",
                  "IN/km", "penalty", "DS %", "infractions", "merged", "top-down"], rows,
                 id=f"closed-loop-routes{suffix}", numeric=[2, 8, 9, 10, 11, 12, 13, 15],
                 caption="every run (nothing selected): how and where on its route it ended")


def _strip_figure(runs: list[RouteMetrics], policies: list[str]) -> str:
    with figure(4.5 * 2, 0.5 + 0.35 * max(len(policies), 2), ncols=2, squeeze=False) as (fig, axes):
        for ax, (name, attr) in zip(axes[0], (("RC %", "rc_pct"), ("driving score %", "ds_pct"))):
            for i, p in enumerate(policies):
                values = [getattr(m, attr) for m in runs if m.policy == p]
                offsets = [(j % 7 - 3) * 0.05 for j in range(len(values))]    # fixed jitter: deterministic
                ax.scatter(values, [i + o for o in offsets], s=12, color="#4a7aa8", alpha=0.8)
                ax.plot([sum(values) / len(values)] * 2, [i - 0.3, i + 0.3], color="#c0392b")
            ax.set_yticks(range(len(policies)), policies)
            ax.set_xlim(-2, 102)
            ax.invert_yaxis()
            ax.set_title(f"{name} per run (red: mean)")
        png = figure_png(fig)
    return Raw(f"<figure>{png_img(png, 'route completion and driving score per run and policy')}"
               f"<figcaption>every run per policy</figcaption></figure>\n")


def _block(inputs: ClosedLoopInputs, cfg: ReportConfig, suffix: str) -> tuple[list[str], dict[str, Any]]:
    """One drive folder: its results table, figure, every run; and the block's data."""
    plan = read_plan(inputs.plan) if inputs.plan else None
    runs = metrics_of_logs(read_route_logs(inputs.root), plan, LEADERBOARD_2X)
    results = aggregate(runs, ("policy",), n_boot=cfg.n_boot, seed=cfg.seed, table=LEADERBOARD_2X)
    order = {str(r.key["policy"]): i for i, r in enumerate(results.rows)}      # baselines first, as the results
    runs = sorted(runs, key=lambda m: (order[m.policy], m.route, m.seed))
    parts = [note(f"{len(runs)} run(s) from {len(inputs.routes)} route log(s); "
                  + (f"plan {cfg.rel(inputs.plan)}: every planned run counts, a missing one with RC 0"
                     if inputs.plan else f"no {PLAN_FILE}: the runs found are counted, none left out"))]
    if results.baselines_missing:
        parts.append(note(f"baselines missing: {', '.join(results.baselines_missing)} — evaluate them on the same "
                          f"routes so the numbers have a scale"))
    parts += [_results_table(results, suffix),
              note(f"penalty table {results.penalty_version}; bootstrap {results.n_boot} resamples of runs, "
                   f"seed {results.seed}"),
              _strip_figure(runs, [str(r.key["policy"]) for r in results.rows]),
              heading(3, "runs"), _runs_table(runs, cfg, suffix), Raw(_videos(runs, cfg))]
    shown = [replace(m, source=cfg.rel(m.source) if m.source else None).to_dict() for m in runs]
    return parts, {"folder": cfg.rel(inputs.root), "results": results.to_dict(), "runs": shown,
                   "plan": cfg.rel(inputs.plan) if inputs.plan else None}


def _render(inputs: list[ClosedLoopInputs], cfg: ReportConfig) -> Fragment:
    parts: list[str] = []
    blocks = []
    for i, one in enumerate(inputs):
        if len(inputs) > 1:
            parts.append(heading(3, f"drive {cfg.rel(one.root)}"))
        html, data = _block(one, cfg, "" if i == 0 else f"-{i + 1}")
        parts += html
        blocks.append(data)
    first = aggregate([], ("policy",), table=LEADERBOARD_2X)
    parts.append(Raw('<div class="row">' + _penalty_table(first) + _paper_table() + "</div>\n"))
    return Fragment(html="".join(parts), data={"folders": blocks, "paper": [r.to_dict() for r in PAPER_RESULTS]})


SECTION = Section(name="closed-loop", title="Closed loop", detect=_detect, render=_render)
