"""Closed-loop evaluation: the drive (policy agent, baselines, rollouts, recording), route logs, metrics.

Metrics are pure functions of the logs (``docs/evaluation.md``): read a folder of route directories with
:func:`read_route_logs`, score each run with :func:`route_metrics` (or :func:`metrics_of_logs`, which also
counts planned runs that left no log), summarise with :func:`aggregate` and print with :func:`print_table`.
The drive that writes those logs — :func:`load_policy`, :class:`Agent`, :class:`DriveConfig` and
``pipelines.evaluate.drive.run`` — needs torch and is imported on first use, so reading logs
(``datakit report``) does not.
"""

from pipelines.evaluate.collisions import (MAX_AREA_OF_COLLISION_M, MAX_ID_TIME_S, MIN_AREA_OF_COLLISION_M,
                                           dedup_collisions, time_order)
from pipelines.evaluate.metrics import (GROUP_FIELDS, IN_KEYS, GroupRow, RatioSummary, ResultsTable, RouteMetrics,
                                        Summary, aggregate, format_ratio, format_summary, metrics_of_logs,
                                        not_run_metrics, print_table, route_metrics)
from pipelines.evaluate.penalties import LEADERBOARD_2X, PenaltyTable
from pipelines.evaluate.reference import PAPER_RESULTS, PaperResult
from pipelines.evaluate.routelog import (ACTOR_TYPES, BASELINE_POLICIES, END_NOT_RUN, END_REASONS, EVENT_KINDS,
                                         EVENTS_FILE, PLAN_FILE, ROUTE_FILE, TOPDOWN_FILE, Event, Plan, PlannedRun,
                                         RouteLog, RouteRecord, find_route_dirs, read_events, read_plan,
                                         read_route_dir, read_route_logs, read_route_record, write_events,
                                         write_route_record)

# name → module of the drive stack, imported on first access (PEP 562): they pull in torch.
_LAZY = {
    "FrontCamera": "policy", "Policy": "policy", "load_policy": "policy",
    "Agent": "agent", "AgentConfig": "agent", "AgentInput": "agent", "AgentOutput": "agent",
    "FrameHistory": "agent",
    "Decision": "baselines", "Driver": "baselines", "AutopilotDriver": "baselines", "StraightDriver": "baselines",
    "BASELINES": "baselines",
    "EndRules": "rollout", "PolicyDriver": "rollout", "RouteJob": "rollout", "drive_routes": "rollout",
    "DriveConfig": "drive", "DriveSummary": "drive",
}


def __getattr__(name: str):  # noqa: ANN202 - PEP 562 module attribute
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(f"pipelines.evaluate.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'pipelines.evaluate' has no attribute {name!r}")


__all__ = [*_LAZY,
    "ACTOR_TYPES", "BASELINE_POLICIES", "END_NOT_RUN", "END_REASONS", "EVENT_KINDS", "EVENTS_FILE", "PLAN_FILE",
    "ROUTE_FILE", "TOPDOWN_FILE", "Event", "Plan", "PlannedRun", "RouteLog", "RouteRecord", "find_route_dirs",
    "read_events", "read_plan", "read_route_dir", "read_route_logs", "read_route_record", "write_events",
    "write_route_record",
    "MAX_AREA_OF_COLLISION_M", "MAX_ID_TIME_S", "MIN_AREA_OF_COLLISION_M", "dedup_collisions", "time_order",
    "LEADERBOARD_2X", "PenaltyTable", "PAPER_RESULTS", "PaperResult",
    "GROUP_FIELDS", "IN_KEYS", "GroupRow", "RatioSummary", "ResultsTable", "RouteMetrics", "Summary", "aggregate",
    "format_ratio", "format_summary", "metrics_of_logs", "not_run_metrics", "print_table", "route_metrics",
]
