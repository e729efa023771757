"""Closed-loop scoring from logs, without torch: route logs, collision dedup, penalties, metrics, reference tables.

Metrics are pure functions of the logs (``docs/evaluation.md``): read a folder of route directories with
:func:`read_route_logs`, score each run with :func:`route_metrics` (or :func:`metrics_of_logs`, which also
counts planned runs that left no log), summarise with :func:`aggregate` and print with :func:`print_table`.
Nothing here imports torch, so ``datakit report`` reads logs without it; the drive that writes them is
``pipelines.drive``.
"""

from pipelines.scoring.collisions import (
    MAX_AREA_OF_COLLISION_M,
    MAX_ID_TIME_S,
    MIN_AREA_OF_COLLISION_M,
    dedup_collisions,
    time_order,
)
from pipelines.scoring.metrics import (
    GROUP_FIELDS,
    IN_KEYS,
    GroupRow,
    RatioSummary,
    ResultsTable,
    RouteMetrics,
    Summary,
    aggregate,
    format_ratio,
    format_summary,
    metrics_of_logs,
    not_run_metrics,
    print_table,
    route_metrics,
)
from pipelines.scoring.penalties import LEADERBOARD_2X, PenaltyTable
from pipelines.scoring.reference import PAPER_RESULTS, PaperResult
from pipelines.scoring.routelog import (
    ACTOR_TYPES,
    BASELINE_POLICIES,
    END_NOT_RUN,
    END_REASONS,
    EVENT_KINDS,
    EVENTS_FILE,
    PLAN_FILE,
    ROUTE_FILE,
    TOPDOWN_FILE,
    Event,
    Plan,
    PlannedRun,
    RouteLog,
    RouteRecord,
    find_route_dirs,
    read_events,
    read_plan,
    read_route_dir,
    read_route_logs,
    read_route_record,
    write_events,
    write_route_record,
)

__all__ = [
    "ACTOR_TYPES", "BASELINE_POLICIES", "END_NOT_RUN", "END_REASONS", "EVENT_KINDS", "EVENTS_FILE", "PLAN_FILE",
    "ROUTE_FILE", "TOPDOWN_FILE", "Event", "Plan", "PlannedRun", "RouteLog", "RouteRecord", "find_route_dirs",
    "read_events", "read_plan", "read_route_dir", "read_route_logs", "read_route_record", "write_events",
    "write_route_record",
    "MAX_AREA_OF_COLLISION_M", "MAX_ID_TIME_S", "MIN_AREA_OF_COLLISION_M", "dedup_collisions", "time_order",
    "LEADERBOARD_2X", "PenaltyTable", "PAPER_RESULTS", "PaperResult",
    "GROUP_FIELDS", "IN_KEYS", "GroupRow", "RatioSummary", "ResultsTable", "RouteMetrics", "Summary", "aggregate",
    "format_ratio", "format_summary", "metrics_of_logs", "not_run_metrics", "print_table", "route_metrics",
]
