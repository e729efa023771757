"""``datakit ingest RAW --out DS --engine ray``: plan, run the parts as Ray Core tasks, merge (``docs/scale-out.md``).

Each part is one task (:func:`datakit.ingest.partition.run_part`: pure and idempotent, committed by its
``part.json``), so Ray may run it anywhere, retry it or run it twice. Retries are only for what is not
the input's fault: a crashed worker (Ray's ``max_retries``) and one transient I/O error type
(:data:`TRANSIENT`, ``retry_exceptions``); a datakit error is final and raised as it is, naming the part.
A part running past ``speculate_factor`` × the median of the finished parts (and at least
``speculate_after_s``) gets one speculative duplicate; the first commit wins, the other attempt's commit is
a no-op (or a loud error if its content differs) and it is cancelled. Ray Data is not used: its
webdataset writer puts the current time and random names into tar headers, and its task retries are
unbounded by default.

Ray is imported only here (the ``scale`` extra: ``pip install 'datakit[scale]'``). With ``RAY_ADDRESS`` set
the run joins that cluster; otherwise it starts a local one (no dashboard, usage statistics off unless
``RAY_USAGE_STATS_ENABLED`` says otherwise).
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from datakit.errors import ConfigError, DatakitError, WorkerCrashError
from datakit.ingest.config import IngestConfig
from datakit.ingest.partition import merge_as_committed, plan_ingest, run_part
from datakit.ingest.plan import load_plan
from datakit.ingest.writer import IngestSummary, ProgressFn
from datakit.store.shards import ShardInfo

__all__ = ["TRANSIENT", "RayOptions", "RayReport", "ensure_ray", "run_parts_on_ray", "ingest_on_ray"]

TRANSIENT: tuple[type[BaseException], ...] = (TimeoutError,)   # the one I/O error type a retry may cure


@dataclass(frozen=True)
class RayOptions:
    """How parts run on Ray."""

    max_retries: int = 3                 # retries of a part whose worker crashed (or hit TRANSIENT)
    speculate_factor: float = 3.0        # a part running past this × the median of finished parts …
    speculate_after_s: float = 120.0     # … and at least this long (s) gets one speculative duplicate
    poll_s: float = 0.5                  # s between looks at the running parts
    # fault injection for the tests and bench/scaleout.py: part → "crash" (its first attempt's worker dies) or
    # "slow:S" (its first attempt sleeps S seconds first); each applies once, marked in ``fault_dir``
    faults: Mapping[int, str] = field(default_factory=dict)
    fault_dir: str = ""


@dataclass
class RayReport:
    """What the parts did on Ray."""

    parts: int
    committed: int                       # parts committed by this run (the others were committed before)
    speculative: int                     # duplicates launched for stragglers
    seconds: float                       # wall time of the parts
    attempts: dict[int, int] = field(default_factory=dict)   # part → attempts launched by the driver


def ensure_ray() -> Any:
    """Import Ray and connect: to ``RAY_ADDRESS`` when set, else to a local cluster started here."""
    try:
        import ray
    except ImportError as e:
        raise ConfigError("--engine ray needs Ray: pip install 'datakit[scale]' (or ray)") from e
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False, configure_logging=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    return ray


def _apply_fault(fault: str, part: int, fault_dir: str) -> None:
    """The injected fault of a part's first attempt (see :attr:`RayOptions.faults`)."""
    marker = Path(fault_dir) / f"fault-{part}"
    try:
        fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return                                   # applied once already
    os.close(fd)
    if fault == "crash":
        os._exit(1)                              # the worker dies as if killed
    if fault.startswith("slow:"):
        time.sleep(float(fault.split(":", 1)[1]))


def _part_task(cfg: IngestConfig, i: int, n: int, fault: str, fault_dir: str) -> dict[str, Any]:
    if fault:
        _apply_fault(fault, i, fault_dir)
    s = run_part(replace(cfg, part=(i, n), engine="local", parts=0))
    return {"committed": s.committed, "seconds": s.seconds}


def run_parts_on_ray(cfg: IngestConfig, options: RayOptions = RayOptions(),
                     committed: Callable[[int], None] | None = None,
                     stop: Callable[[], BaseException | None] | None = None) -> RayReport:
    """Run every part of the plan in ``cfg.out`` as Ray tasks, speculating on stragglers.

    Args:
        committed: called with i once part i is committed and its duplicate, if any, cancelled (a merge
            running beside the parts takes it then: :func:`~datakit.ingest.partition.merge_as_committed`).
        stop: looked at every ``poll_s``: an exception it returns is raised (the running parts cancelled).

    Raises:
        DatakitError: a part failed on its input or output (final: never retried), as the part raised it.
        WorkerCrashError: a part's worker died more than ``max_retries`` times.
    """
    ray = ensure_ray()
    from ray.exceptions import RayTaskError, TaskCancelledError, WorkerCrashedError

    t0 = time.perf_counter()
    n = len(load_plan(cfg.out)["parts"])
    remote = ray.remote(_part_task).options(num_cpus=max(cfg.workers, 1), max_retries=options.max_retries,
                                            retry_exceptions=list(TRANSIENT))
    running: dict[Any, tuple[int, float]] = {}            # ref → (part, launched at)
    attempts = {i: 0 for i in range(n)}
    done: dict[int, float] = {}                           # part → seconds its first finished attempt ran
    fresh = speculative = 0

    def launch(i: int, fault: str = "") -> None:
        attempts[i] += 1
        running[remote.remote(cfg, i, n, fault, options.fault_dir)] = (i, time.perf_counter())

    for i in range(n):
        launch(i, options.faults.get(i, ""))
    try:
        while len(done) < n:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=options.poll_s)
            for ref in ready:
                i, started = running.pop(ref)
                try:
                    result = ray.get(ref)
                except TaskCancelledError:
                    continue
                except RayTaskError as e:
                    cause = getattr(e, "cause", None)
                    if isinstance(cause, DatakitError):
                        raise cause from None           # final, named: the input's or output's fault
                    raise
                except WorkerCrashedError as e:
                    if i in done:
                        continue
                    raise WorkerCrashError(f"part {i} of {n}: its worker died {options.max_retries + 1} times "
                                           f"(killed, or out of memory); run it again: datakit ingest RAW --out "
                                           f"{cfg.out} --part {i}/{n}, then --merge") from e
                if i in done:
                    continue
                done[i] = time.perf_counter() - started
                fresh += bool(result["committed"])
                for other, (j, _) in list(running.items()):   # the first commit won: its twin is not needed
                    if j == i:
                        ray.cancel(other, force=True)
                if committed is not None:
                    committed(i)
            failed = stop() if stop is not None else None
            if failed is not None:
                raise failed
            if done:
                median = statistics.median(done.values())
                twins = {j for j, _ in running.values() if attempts[j] > 1}
                for j, started in list(running.values()):
                    late = time.perf_counter() - started
                    if j not in done and j not in twins and late > max(options.speculate_factor * median,
                                                                       options.speculate_after_s):
                        launch(j)
                        speculative += 1
                        twins.add(j)
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
    return RayReport(parts=n, committed=fresh, speculative=speculative, seconds=time.perf_counter() - t0,
                     attempts=attempts)


def ingest_on_ray(cfg: IngestConfig, progress: ProgressFn | None = None,
                  on_shard: Callable[[ShardInfo], None] | None = None,
                  options: RayOptions = RayOptions()) -> IngestSummary:
    """Plan ``cfg.parts`` parts (default 4 per CPU of the cluster), run them on Ray and merge them as they
    commit, in plan order (:func:`~datakit.ingest.partition.merge_as_committed`: the merge runs here, beside
    the parts, as ``--workers``' writer runs beside its decoders).

    Returns:
        The merge's summary (the dataset equals a one-shot ingest of the same input byte for byte).
    """
    ray = ensure_ray()
    n = cfg.parts or 4 * max(int(ray.cluster_resources().get("CPU", 1)), 1)
    local = replace(cfg, engine="local", parts=0)
    plan_ingest(replace(local, plan=n))
    summary, _ = merge_as_committed(local, lambda committed, stop: run_parts_on_ray(local, options, committed, stop),
                                    progress, on_shard)
    return summary
