"""The dataset section: counts per split/town/weather/command, class balance, field statistics, quarantine
reasons and a few frames rendered as ``datakit show`` renders them, for every dataset under DIR."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Mapping

from datakit.errors import DatakitError
from datakit.store.frames import load_frames
from datakit.store.index import INDEX_FILE, load_index
from datakit.store.quarantine import load_quarantine
from datakit.store.show import load_sample, render_sample
from datakit.store.stats import CLASSES, GROUPS, dataset_stats, load_stats
from pipelines.report.config import ReportConfig
from pipelines.report.figures import bgr_png, figure, figure_png, png_img
from pipelines.report.html import Raw, details, esc, heading, note, table
from pipelines.report.section import Fragment, Section, find_dirs_with

__all__ = ["SECTION", "quarantine_reasons", "sample_keys"]

_MAX_REASONS = 25        # quarantine reasons listed; the rest are summed in one row
_NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w.])")


def _detect(root: Path) -> list[Path] | None:
    return find_dirs_with(root, INDEX_FILE) or None


def _what(problem: str, file: str | None) -> str:
    """A problem without its file prefix and with numbers replaced by N: the reason's kind, countable."""
    if file and problem.startswith(f"{file}: "):
        problem = problem[len(file) + 2:]
    elif ": " in problem and "/" in problem.split(": ", 1)[0]:
        problem = problem.split(": ", 1)[1]
    return _NUMBER.sub("N", problem)


def quarantine_reasons(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Count quarantine problems by kind (file prefix dropped, numbers → N).

    Args:
        records: ``quarantine.jsonl`` records.

    Returns:
        ``[{"reason", "frames", "episodes", "example"}]``, most frames first (ties by reason); a frame with
        two problems counts under both; an episode record counts its ``frames``.
    """
    frames: Counter[str] = Counter()
    episodes: dict[str, set[str]] = {}
    example: dict[str, str] = {}
    for r in records:
        problems = r.get("problems") or [r.get("reason", "")]
        n = int(r.get("frames") or 0) if r.get("frame") is None else 1
        for p in problems:
            kind = _what(str(p), r.get("file"))
            frames[kind] += n
            episodes.setdefault(kind, set()).add(str(r.get("episode")))
            example.setdefault(kind, str(p))
    order = sorted(frames, key=lambda k: (-frames[k], k))
    return [{"reason": k, "frames": frames[k], "episodes": len(episodes[k]), "example": example[k]} for k in order]


def sample_keys(keys: list[str], k: int) -> list[str]:
    """``k`` keys spread evenly over the dataset (first and last included), in dataset order."""
    n, k = len(keys), min(k, len(keys))
    if k <= 0:
        return []
    if k == 1:
        return [keys[0]]
    return [keys[i] for i in sorted({round(j * (n - 1) / (k - 1)) for j in range(k)})]


def _count(v: Any) -> int:
    """A count that a writer may have stored as the list of what it counts."""
    return len(v) if isinstance(v, (list, tuple)) else int(v or 0)


def _share(n: int, total: int) -> str:
    return f"{n:,} ({100.0 * n / (total or 1):.1f}%)"


def _counts_tables(stats: Mapping[str, Any]) -> str:
    out = []
    for group in GROUPS:
        counts = stats["counts"][group]
        total = sum(counts.values())
        out.append(table([group, "frames"], [(label, _share(n, total)) for label, n in counts.items()],
                         caption=f"frames per {group}", numeric=[1]))
    return Raw('<div class="row">' + "".join(out) + "</div>\n")


def _balance_tables(stats: Mapping[str, Any]) -> str:
    splits = stats["splits"]
    out = []
    for cls in CLASSES:
        overall = stats["balance"][cls]
        totals = {s: sum(splits[s][cls].values()) for s in splits}
        rows = [(label, _share(n, sum(overall.values())), *(_share(splits[s][cls].get(label, 0), totals[s])
                                                             for s in splits)) for label, n in overall.items()]
        out.append(table([cls, "all", *splits], rows, caption=f"class balance: {cls}",
                         numeric=range(1, 2 + len(splits))))
    return Raw('<div class="row">' + "".join(out) + "</div>\n")


def _balance_figure(stats: Mapping[str, Any]) -> str:
    panels = [("command", stats["counts"]["command"])] + [(c, stats["balance"][c]) for c in CLASSES]
    with figure(3.0 * len(panels), 2.6, ncols=len(panels), squeeze=False) as (fig, axes):
        for ax, (name, counts) in zip(axes[0], panels):
            labels = list(counts)
            ax.bar(range(len(labels)), [counts[k] for k in labels], color="#4a7aa8")
            ax.set_xticks(range(len(labels)), labels, rotation=35, ha="right")
            ax.set_title(name)
            ax.set_ylabel("frames")
        png = figure_png(fig)
    return Raw(f"<figure>{png_img(png, 'class balance: frames per command, branch, light, lead class')}"
               f"<figcaption>frames per command and per class</figcaption></figure>\n")


def _fields_table(fields: Mapping[str, Mapping[str, Any]]) -> str:
    rows = [(name, f"{f['count']:,}", f"{f['mean']:.4g}", f"{f['std']:.4g}", f"{f['min']:.4g}", f"{f['max']:.4g}")
            for name, f in sorted(fields.items())]
    return details(f"stats.json: {len(rows)} numeric fields (count, mean, population std, min, max)",
                   table(["field", "count", "mean", "std", "min", "max"], rows, numeric=range(1, 6)))


def _quarantine(path: Path, cfg: ReportConfig) -> tuple[str, dict[str, Any]]:
    try:
        records = list(load_quarantine(path))
    except DatakitError as e:
        return note(cfg.scrub(str(e))), {"error": cfg.scrub(str(e))}
    reasons = quarantine_reasons(records)
    whole = [r for r in records if r.get("frame") is None]
    frames = sum(int(r.get("frames") or 0) if r.get("frame") is None else 1 for r in records)
    parts = [note(f"{len(records):,} quarantine record(s), {frames:,} frame(s), "
                  f"{len(whole)} whole episode(s); reasons by kind (file prefix dropped, numbers shown as N)")]
    if reasons:
        shown = reasons[:_MAX_REASONS]
        rows = [(r["reason"], f"{r['frames']:,}", r["episodes"], r["example"]) for r in shown]
        rest = reasons[_MAX_REASONS:]
        if rest:
            rows.append((f"… {len(rest)} more kind(s)", f"{sum(r['frames'] for r in rest):,}", "", ""))
        parts.append(table(["reason", "frames", "episodes", "example"], rows, caption="quarantine reasons",
                           numeric=[1, 2]))
    if whole:
        parts.append(table(["episode", "frames", "reason"],
                           [(r.get("episode"), r.get("frames"), r.get("reason")) for r in whole],
                           caption="episodes quarantined whole", numeric=[1]))
    return Raw("".join(parts)), {"records": len(records), "frames": frames, "episodes_whole": len(whole),
                                 "reasons": reasons}


def _samples(path: Path, keys: list[str], cfg: ReportConfig) -> str:
    figs = []
    for key in keys:
        try:
            members, index = load_sample(path, key)
            png = bgr_png(render_sample(members, index))
        except DatakitError as e:
            figs.append(note(f"{key}: cannot render ({cfg.scrub(str(e))})"))
            continue
        figs.append(Raw(f"<figure>{png_img(png, f'sample {key}', width=480)}<figcaption>{esc(key)}</figcaption>"
                        f"</figure>\n"))
    return Raw("".join(figs))


def _one(path: Path, cfg: ReportConfig) -> tuple[str, dict[str, Any]]:
    name = cfg.rel(path)
    head = heading(3, f"dataset {name}")
    try:
        index = load_index(path)
        stats = {**dataset_stats(path), "dataset": name}
    except DatakitError as e:
        return Raw(head + note(f"cannot read this dataset: {cfg.scrub(str(e))}")), {"path": name,
                                                                                  "error": cfg.scrub(str(e))}
    overview = table(["frames seen", "ingested", "quarantined", "episodes", "shards", "schema"],
                     [(f"{index['frames_seen']:,}", f"{index['frames_ingested']:,}", f"{index['frames_quarantined']:,}",
                       stats["episodes"], stats["shards"], index["schema_version"])], numeric=range(5))
    splits = table(["split", "episodes", "frames"], [(s, _count(v.get("episodes")), f"{_count(v.get('frames')):,}")
                                                     for s, v in sorted(index["splits"].items())],
                   caption="splits", numeric=[1, 2])
    parts = [head, Raw('<div class="row">' + overview + splits + "</div>\n"), _counts_tables(stats),
             _balance_tables(stats), _balance_figure(stats)]
    data: dict[str, Any] = {"path": name, "stats": stats, "splits": index["splits"]}
    try:
        fields = load_stats(path).get("fields", {})
        parts.append(_fields_table(fields))
        data["fields"] = fields
    except DatakitError as e:
        parts.append(note(cfg.scrub(str(e))))
    qhtml, data["quarantine"] = _quarantine(path, cfg)
    parts += [heading(4, "quarantine"), qhtml]
    keys = sample_keys(load_frames(path).column("key").to_pylist(), cfg.sample_frames)
    if keys:
        parts += [heading(4, f"{len(keys)} sample frame(s), as `datakit show` renders them"), _samples(path, keys, cfg)]
    data["samples"] = keys
    return Raw("".join(parts)), data


def _render(paths: list[Path], cfg: ReportConfig) -> Fragment:
    rendered = [_one(p, cfg) for p in paths]
    return Fragment(html="".join(h for h, _ in rendered), data=[d for _, d in rendered])


SECTION = Section(name="dataset", title="Dataset", detect=_detect, render=_render)
