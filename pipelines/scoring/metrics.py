"""Closed-loop metrics as pure functions of route logs: per route (RC, IN/km, penalty, driving score) and per group
(mean, std and a bootstrap 95% interval over routes × seeds; every planned run counts).

Definitions (``docs/evaluation.md``):

- **RC** (route completion, %) = 100 · completed_m / planned_length_m, clipped to [0, 100] (the paper's RC;
  the leaderboard's ``score_route``).
- **IN/km** = (collisions with vehicles or pedestrians + lane invasions + off-road events) / km driven
  (odometer), after collision deduplication; red lights, stop signs and static collisions are not in it
  (the paper's definition, its § Results: "collisions with vehicles, pedestrians, lane deviations, and off-road
  excursions"; the authors' public code counts lane invasions only). With 0 m driven it is undefined: ``None`` with
  the reason, never count / ε. The group value is pooled (Σ counts / Σ km over every run, so a run that
  drove nothing still adds its infractions), as the leaderboard's ``compute_global_statistics`` does.
- **penalty** = Π factor(event) over the deduplicated events (:mod:`pipelines.scoring.penalties`);
  **driving score** (%) = RC · penalty.
"""

from __future__ import annotations

import json
import zlib
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from datakit.errors import ConfigError, RouteLogError
from pipelines.scoring.collisions import dedup_collisions
from pipelines.scoring.penalties import LEADERBOARD_2X, PenaltyTable
from pipelines.scoring.routelog import BASELINE_POLICIES, END_NOT_RUN, Event, Plan, RouteLog, RouteRecord

__all__ = ["IN_KEYS", "GROUP_FIELDS", "RouteMetrics", "route_metrics", "metrics_of_logs", "not_run_metrics",
           "Summary", "RatioSummary", "GroupRow", "ResultsTable", "aggregate", "format_summary", "format_ratio",
           "print_table"]

# The paper's IN/km numerator: collisions with vehicles or pedestrians + lane deviations + off-road events.
IN_KEYS: tuple[str, ...] = ("collision_vehicle", "collision_pedestrian", "lane_invasion", "off_road")
GROUP_FIELDS: tuple[str, ...] = ("policy", "town", "weather", "route", "seed")   # what aggregate may group by
_CONFIDENCE = 0.95


# ---- one route ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RouteMetrics:
    """The metrics of one run (a policy on one route with one seed)."""

    policy: str
    route: str
    seed: int
    town: str
    weather: str
    end: str                                 # END_REASONS, or "not_run" (planned, no log)
    rc_pct: float                            # %, route completion
    driven_km: float                         # km, odometer
    counts: dict[str, int]                   # infraction key → events after deduplication
    collisions_merged: int                   # collision contacts dropped as repeats of one crash
    in_count: int                            # the IN/km numerator (IN_KEYS)
    in_per_km: float | None                  # 1/km; None when nothing was driven
    in_per_km_note: str | None               # why in_per_km is None
    penalty: float                           # in [0, 1]
    ds_pct: float                            # %, driving score = rc_pct · penalty
    penalty_version: str
    failure: str | None = None               # route.json failure text
    source: str | None = None                # the route directory, as read
    place: str | None = None                 # route.json place: where on the route the run ended (the synthetic
    #                                          town's drives; Route.place_at), None when the log has none

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (all fields; counts sorted by key)."""
        d = asdict(self)
        d["counts"] = dict(sorted(self.counts.items()))
        return d


def route_metrics(record: RouteRecord, events: Iterable[Event], table: PenaltyTable = LEADERBOARD_2X,
                  source: str | None = None) -> RouteMetrics:
    """The metrics of one route from its record and its events (collisions deduplicated first).

    Args:
        record: the route's ``route.json``.
        events: its ``events.jsonl`` (any order; deduplication is idempotent).
        table: the penalty table.
        source: where the log was read from, kept for the report.

    Returns:
        The :class:`RouteMetrics`.
    """
    kept, dropped = dedup_collisions(events)
    counts = Counter(e.key for e in kept)
    penalty = 1.0
    for e in kept:
        penalty *= table.factor(e.key, e.value)
    rc = 100.0 * min(max(record.completed_m / record.planned_length_m, 0.0), 1.0)
    km = record.driven_m / 1000.0
    n_in = sum(counts.get(k, 0) for k in IN_KEYS)
    in_per_km, note = (n_in / km, None) if km > 0 else (
        None, f"nothing driven (driven_m = 0): IN/km undefined; its {n_in} infraction(s) still count "
              "in the pooled value")
    return RouteMetrics(policy=record.policy, route=record.route, seed=record.seed, town=record.town,
                        weather=record.weather, end=record.end, rc_pct=rc, driven_km=km,
                        counts=dict(sorted(counts.items())), collisions_merged=len(dropped), in_count=n_in,
                        in_per_km=in_per_km, in_per_km_note=note, penalty=penalty, ds_pct=rc * penalty,
                        penalty_version=table.version, failure=record.failure, source=source,
                        place=str(record.extra["place"]) if "place" in record.extra else None)


def not_run_metrics(policy: str, route: str, seed: int, town: str = "?", weather: str = "?",
                    table: PenaltyTable = LEADERBOARD_2X) -> RouteMetrics:
    """A planned run with no route log: it counts, with RC 0, driving score 0 and nothing driven."""
    return RouteMetrics(policy=policy, route=route, seed=seed, town=town, weather=weather, end=END_NOT_RUN,
                        rc_pct=0.0, driven_km=0.0, counts={}, collisions_merged=0, in_count=0, in_per_km=None,
                        in_per_km_note="not run: no route log for a planned run", penalty=1.0, ds_pct=0.0,
                        penalty_version=table.version, failure="planned run without a route log")


def metrics_of_logs(logs: Sequence[RouteLog], plan: Plan | None = None,
                    table: PenaltyTable = LEADERBOARD_2X) -> list[RouteMetrics]:
    """:func:`route_metrics` of every log; with a plan, every planned run that has no log counts as not run.

    Args:
        logs: the route logs (``read_route_logs``).
        plan: ``plan.json``, when the evaluation has one.
        table: the penalty table.

    Returns:
        One :class:`RouteMetrics` per log and per missing planned run, sorted by (policy, route, seed).

    Raises:
        RouteLogError: with a plan, a log whose (policy, route, seed) the plan does not list (counting it
            would select runs after the fact).
    """
    out = [route_metrics(g.record, g.events, table, source=str(g.path)) for g in logs]
    if plan is not None:
        have = {(m.policy, m.route, m.seed) for m in out}
        planned = {(p, r.route, r.seed) for p, r in plan.expected()}
        extra = sorted(have - planned)
        if extra:
            policy, route, seed = extra[0]
            raise RouteLogError(f"{len(extra)} route log(s) not in plan.json, e.g. policy {policy!r} route {route!r} "
                                f"seed {seed}: add them to the plan or move them out of the evaluation folder")
        out += [not_run_metrics(p, r.route, r.seed, r.town, r.weather, table) for p, r in plan.expected()
                if (p, r.route, r.seed) not in have]
    return sorted(out, key=lambda m: (m.policy, m.route, m.seed))


# ---- groups of routes -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Summary:
    """Mean, sample std (n − 1) and a percentile-bootstrap interval of one metric over n runs."""

    mean: float
    std: float | None                 # None for n < 2
    ci95: tuple[float, float] | None  # None for n < 2
    n: int


@dataclass(frozen=True)
class RatioSummary:
    """IN/km of a group: pooled Σ counts / Σ km with a bootstrap interval; mean/std of the defined per-run values."""

    pooled: float | None              # None when the group drove nothing at all
    ci95: tuple[float, float] | None
    mean: float | None                # mean of the runs with km > 0
    std: float | None
    n: int                            # runs
    n_undefined: int                  # runs with nothing driven (in the pooled value, not in mean/std)
    count: int                        # Σ IN counts
    km: float                         # Σ km driven


@dataclass(frozen=True)
class GroupRow:
    """One row of a results table: one value of the group_by fields."""

    key: dict[str, Any]
    n: int                            # runs (routes × seeds)
    routes: int                       # distinct routes
    seeds: int                        # distinct seeds
    ends: dict[str, int]              # end reason → runs
    rc_pct: Summary
    ds_pct: Summary
    penalty: Summary
    in_per_km: RatioSummary
    counts: dict[str, int]            # infraction key → Σ events
    collisions_merged: int
    baseline: bool                    # the row is a baseline policy

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ResultsTable:
    """The results of :func:`aggregate`, with what is needed to read and reproduce them."""

    group_by: tuple[str, ...]
    rows: tuple[GroupRow, ...]
    penalty: dict[str, Any]           # PenaltyTable.to_dict() of the routes' table
    n_boot: int
    seed: int
    baselines_missing: tuple[str, ...]   # baseline policies absent (only when grouping by policy)

    @property
    def penalty_version(self) -> str:
        return str(self.penalty["version"])

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``json.dumps(table.to_dict())``)."""
        return {"group_by": list(self.group_by), "penalty": self.penalty, "bootstrap": {
            "resamples": self.n_boot, "seed": self.seed, "confidence": _CONFIDENCE, "unit": "run (route × seed)"},
            "baselines_missing": list(self.baselines_missing), "rows": [r.to_dict() for r in self.rows]}


def _std(x: np.ndarray) -> float | None:
    return float(np.std(x, ddof=1)) if len(x) > 1 else None


def _interval(samples: np.ndarray) -> tuple[float, float] | None:
    samples = samples[np.isfinite(samples)]
    if not len(samples):
        return None
    lo, hi = np.quantile(samples, [(1 - _CONFIDENCE) / 2, (1 + _CONFIDENCE) / 2])
    return float(lo), float(hi)


def _summary(x: np.ndarray, idx: np.ndarray | None) -> Summary:
    if idx is None:
        return Summary(float(x.mean()), None, None, len(x))
    return Summary(float(x.mean()), _std(x), _interval(x[idx].mean(axis=1)), len(x))


def _ratio(count: np.ndarray, km: np.ndarray, idx: np.ndarray | None) -> RatioSummary:
    defined = km > 0
    per_run = count[defined] / km[defined]
    pooled = float(count.sum() / km.sum()) if km.sum() > 0 else None
    ci = None
    if idx is not None:
        den = km[idx].sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ci = _interval(np.where(den > 0, count[idx].sum(axis=1) / np.where(den > 0, den, 1.0), np.nan))
    return RatioSummary(pooled=pooled, ci95=ci, mean=float(per_run.mean()) if len(per_run) else None,
                        std=_std(per_run), n=len(count), n_undefined=int((~defined).sum()), count=int(count.sum()),
                        km=float(km.sum()))


def _group_rng(seed: int, key: Mapping[str, Any]) -> np.random.Generator:
    # one stream per group, from the seed and the group's own key: a group's interval does not depend on
    # which other groups the table holds
    digest = zlib.crc32(json.dumps(key, sort_keys=True, default=str).encode())
    return np.random.default_rng(np.random.SeedSequence([seed, digest]))


def _row(key: dict[str, Any], runs: list[RouteMetrics], n_boot: int, seed: int) -> GroupRow:
    n = len(runs)
    idx = _group_rng(seed, key).integers(0, n, size=(n_boot, n)) if n > 1 else None   # (B, n) resampled runs
    arr = lambda name: np.array([getattr(m, name) for m in runs], dtype=np.float64)  # noqa: E731
    counts: Counter[str] = Counter()
    for m in runs:
        counts.update(m.counts)
    return GroupRow(key=key, n=n, routes=len({m.route for m in runs}), seeds=len({m.seed for m in runs}),
                    ends=dict(sorted(Counter(m.end for m in runs).items())), rc_pct=_summary(arr("rc_pct"), idx),
                    ds_pct=_summary(arr("ds_pct"), idx), penalty=_summary(arr("penalty"), idx),
                    in_per_km=_ratio(arr("in_count"), arr("driven_km"), idx), counts=dict(sorted(counts.items())),
                    collisions_merged=sum(m.collisions_merged for m in runs),
                    baseline=key.get("policy") in BASELINE_POLICIES)


def aggregate(runs: Sequence[RouteMetrics], group_by: Sequence[str] = ("policy",), n_boot: int = 2000,
              seed: int = 0, table: PenaltyTable = LEADERBOARD_2X) -> ResultsTable:
    """Summarise runs per group: mean ± std and a bootstrap 95% interval over runs (routes × seeds).

    Every run counts, whatever its end (a crash, a timeout, an agent error or a planned run that was not
    run all score what they achieved); nothing is selected. The bootstrap resamples runs with
    replacement, ``n_boot`` times, with a generator seeded from ``seed`` and the group's key
    (percentile interval); the same resamples serve every metric of a group.

    Args:
        runs: per-run metrics (:func:`route_metrics`, :func:`metrics_of_logs`).
        group_by: fields of :data:`GROUP_FIELDS` that define a row.
        n_boot: bootstrap resamples.
        seed: bootstrap seed.
        table: the penalty table the runs were scored with (checked against theirs).

    Returns:
        A :class:`ResultsTable`: baseline policies first, then the other groups sorted by key.

    Raises:
        ConfigError: an unknown group_by field or n_boot < 1.
        RouteLogError: runs scored with another penalty table than ``table``.
    """
    bad = [g for g in group_by if g not in GROUP_FIELDS]
    if bad or not group_by:
        raise ConfigError(f"group_by {list(group_by)!r}: fields must be some of {', '.join(GROUP_FIELDS)}")
    if n_boot < 1:
        raise ConfigError(f"n_boot must be >= 1, got {n_boot}")
    versions = sorted({m.penalty_version for m in runs} - {table.version})
    if versions:
        raise RouteLogError(f"runs were scored with penalty table {versions[0]!r}, this table is {table.version!r}; "
                            f"rescore them with one table")
    groups: dict[tuple[Any, ...], list[RouteMetrics]] = {}
    for m in runs:
        groups.setdefault(tuple(getattr(m, g) for g in group_by), []).append(m)

    def order(k: tuple[Any, ...]) -> tuple[int, Any]:
        policy = k[group_by.index("policy")] if "policy" in group_by else None
        rank = BASELINE_POLICIES.index(policy) if policy in BASELINE_POLICIES else len(BASELINE_POLICIES)
        return rank, tuple(str(v) for v in k)

    rows = tuple(_row(dict(zip(group_by, k)), groups[k], n_boot, seed) for k in sorted(groups, key=order))
    missing = tuple(p for p in BASELINE_POLICIES if p not in {m.policy for m in runs}) if "policy" in group_by else ()
    return ResultsTable(group_by=tuple(group_by), rows=rows, penalty=table.to_dict(), n_boot=n_boot, seed=seed,
                        baselines_missing=missing)


# ---- printing -------------------------------------------------------------------------------------


def format_summary(s: Summary, digits: int = 1) -> str:
    """``mean ± std [lo, hi]`` (std and interval left out when undefined)."""
    text = f"{s.mean:.{digits}f}"
    if s.std is not None:
        text += f" ± {s.std:.{digits}f}"
    if s.ci95 is not None:
        text += f" [{s.ci95[0]:.{digits}f}, {s.ci95[1]:.{digits}f}]"
    return text


def format_ratio(r: RatioSummary, digits: int = 2) -> str:
    """``pooled [lo, hi]`` of IN/km, or ``n/a (nothing driven)``; notes runs left out of the per-run mean."""
    if r.pooled is None:
        return "n/a (nothing driven)"
    text = f"{r.pooled:.{digits}f}"
    if r.ci95 is not None:
        text += f" [{r.ci95[0]:.{digits}f}, {r.ci95[1]:.{digits}f}]"
    return text


def print_table(table: ResultsTable, console: Any = None) -> None:
    """Print a results table with rich: one row per group, the penalty table version and bootstrap settings below."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    t = Table(title="closed loop: mean ± std [95% bootstrap interval] over runs (routes × seeds)", title_justify="left")
    for g in table.group_by:
        t.add_column(g)
    for column in ("runs", "RC %", "IN/km (pooled)", "DS %", "penalty", "ends"):
        t.add_column(column, justify="left" if column == "ends" else "right")
    for r in table.rows:
        name = [str(r.key[g]) + (" (baseline)" if g == "policy" and r.baseline else "") for g in table.group_by]
        t.add_row(*name, str(r.n), format_summary(r.rc_pct), format_ratio(r.in_per_km), format_summary(r.ds_pct),
                  format_summary(r.penalty, 3), ", ".join(f"{k} {v}" for k, v in r.ends.items()))
    console.print(t)
    console.print(f"penalty table {table.penalty_version}; bootstrap {table.n_boot} resamples, seed {table.seed}")
    if table.baselines_missing:
        console.print(f"baselines missing: {', '.join(table.baselines_missing)} (a number needs a scale: "
                      f"evaluate them on the same routes)")
