"""``datakit drive``: a trained policy and the two baselines in closed loop on the held-out evaluation routes.

``run(DriveConfig)`` reads top-down as its steps: load the policy (and refuse what cannot be driven) → build
the evaluation scenarios (and refuse what cannot be placed) → prepare the output folder and write
``drive.json`` and ``plan.json`` **first** (every planned policy × route × seed, so nothing can be selected
afterwards) → drive every route not already finished, for each driver (``autopilot``, ``straight``, the
policy), in worker processes that each step K routes together → score the logs with the existing metrics
(``pipelines.scoring.metrics``) into ``results.json``.

```
OUT/                             default RUN/drive-<town>-s<seed>/
  drive.json                     marker + the scenario set, the end rules, every driver's settings
  plan.json                      written first: policies × (route, seed)
  autopilot/r00_s0/              route.json, events.jsonl (+ topdown.png with --record)
  straight/r00_s0/ …
  <policy>/r00_s0/               … (+ front.mp4 / front.gif with --record)
  results.json                   the aggregate table (penalty-table version, bootstrap), every run's metrics
```
Re-running with the same routes skips finished route directories (resume at route granularity); another
policy driven into the same ``--out`` is added to the plan and reuses the baselines already there. One drive
writes a folder at a time (``datakit.outputs.output_lock``); ``drive.json`` is read back checked
(``datakit.runfiles``: its driver names are plain folder names of OUT); ``--overwrite`` deletes only the files
and route directories a drive writes, and a symbolic link anywhere in OUT stops the drive before anything is
written (no route is ever written, nor anything deleted, through a link).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
import traceback
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from datakit.errors import ConfigError, OutputNotWritableError, RunFileError, WorkerCrashError
from datakit.logs import logs_summary
from datakit.options import PROCESSES, SEED, Choice, Flag, Int, Real, check_options
from datakit.outputs import LOCK_FILE, check_apart, is_link, output_lock, refuse_foreign, remove_own, write_failures
from datakit.runfiles import NAME, Enum, Map, Obj, inside, read_record
from datakit.safejson import write_json_atomic
from datakit.synth import EVAL_TOWN_NAME, EVAL_WEATHER, EvalScenarioConfig, Scenario, eval_scenarios
from models.pid import HOLD_MODES
from pipelines.common.checkpoint import WHICH
from pipelines.common.device import DEVICES
from pipelines.drive.agent import MAX_SPEED_MPS, PRECISIONS, AgentConfig
from pipelines.drive.baselines import BASELINES, Driver, make_baseline
from pipelines.drive.record import VIDEO_FORMATS
from pipelines.drive.rollout import (
    ROUTE_FILES,
    EndRules,
    PolicyDriver,
    RecordConfig,
    RouteJob,
    RouteResult,
    drive_routes,
)
from pipelines.policy import Policy, load_policy
from pipelines.scoring.metrics import ResultsTable, aggregate, metrics_of_logs
from pipelines.scoring.routelog import PLAN_FILE, ROUTE_FILE, read_plan, read_route_logs

__all__ = ["DriveConfig", "DriveSummary", "run", "DRIVE_FILE", "RESULTS_FILE", "DRIVE_FORMAT", "route_dir_name",
           "TOWN_ALIASES"]

DRIVE_FILE = "drive.json"
RESULTS_FILE = "results.json"
DRIVE_FORMAT = "datakit-drive"
TOWN_ALIASES = {"eval": EVAL_TOWN_NAME}    # --town eval = the held-out layout
#: What a later drive into the same folder relies on in drive.json (driver names: folders of OUT).
DRIVE_RECORD = Obj({"format": Enum((DRIVE_FORMAT,)), "scenarios": Obj(), "drivers": Map(Obj(), key=NAME)})


@dataclass
class DriveConfig:
    """``datakit drive RUN``: which routes, which policy settings, how to run them (``docs/evaluation.md``)."""

    run: str = ""                       # the policy's run directory (datakit train-apn)
    out: str = ""                       # output folder ("" → RUN/drive-<town>-s<seed>)
    routes: int = 15                    # routes of the evaluation set (paper: averages over 15 runs per model)
    seed: int = 0                       # seed of the evaluation set (routes, lights, traffic, sensor noise)
    town: str = "eval"                  # "eval" (the held-out SynthTownEval) or a layout name SynthTownNN
    weather: str = ""                   # "" → the held-out WetCloudySunset
    route_length_m: float = 650.0       # m, at least (paper: ≈ 0.65 km)
    vehicles: int = 20                  # vehicles around the ego (paper: 20)
    pedestrians: int = 20               # pedestrians at the route (paper: 20)
    fps: float = 0.0                    # simulation steps per s (0: the training data's frame rate)
    timeout_speed: float = 1.0          # m/s: time budget = route length / this + 60 s
    max_frames: int = 0                 # steps, cap on every route (0: the time budget alone)
    blocked_s: float = 60.0             # s without route progress that end a route as blocked
    stop_on_terminal: bool = True       # end at the first off-road / vehicle or static collision (the paper)
    end_on_route_deviation: bool = True # end when the ego leaves its route by > 4 m (the leaderboard)
    target_speed: float | None = None   # m/s, fixed speed (the authors' code: 10 km/h = 2.78); None → the APN
                                        # speed head
    max_speed: float = MAX_SPEED_MPS    # m/s, clamp of the speed head
    hold: str = "all"                   # all | far | none: the PID aims at the predicted waypoints held in the
    #                                     world until passed (the authors'), or at this step's prediction
    jpeg_quality: int = 90              # JPEG quality of the front camera (as the training data was logged)
    precision: str = "fp32"             # fp32 | fp64 (results independent of --batch, slower)
    checkpoint: str = "best"            # best | latest
    device: str = "auto"                # where the policy's network runs: auto | cpu | cuda (each worker loads it)
    dataset: str = ""                   # the training dataset, if it moved since training ("" → as recorded)
    name: str = ""                      # the policy's name in the logs ("" → the run directory's name)
    workers: int = 1                    # processes, each stepping `batch` routes together
    batch: int = 8                      # K routes per worker stepping together (one batched forward)
    record: bool = False                # write front.mp4/gif and topdown.png per route
    record_format: str = "mp4"          # mp4 | gif
    baselines: bool = True              # also drive autopilot and straight (cached in OUT)
    n_boot: int = 2000                  # bootstrap resamples of the results table
    boot_seed: int = 0                  # bootstrap seed
    overwrite: bool = False             # replace what an earlier drive wrote in OUT (else resume / add)

    def __post_init__(self) -> None:
        self.run, self.out, self.dataset = str(self.run), str(self.out), str(self.dataset)
        if not self.run:
            raise ConfigError("RUN: give the policy's run directory (datakit train-apn --out RUN)")
        check_options(self, routes=Int(1, 10_000), seed=SEED, route_length_m=Real(1, 100_000, option="--route-length"),
                      vehicles=Int(0, 1000), pedestrians=Int(0, 1000), fps=Real(0, 1000),
                      timeout_speed=Real(0, 100, low_open=True), max_frames=Int(0, 10**8),
                      blocked_s=Real(0, 86_400, low_open=True), stop_on_terminal=Flag(),
                      end_on_route_deviation=Flag(), target_speed=Real(0, 100, none=True),
                      max_speed=Real(0, 100, low_open=True), jpeg_quality=Int(1, 100), precision=Choice(PRECISIONS),
                      hold=Choice(HOLD_MODES),
                      checkpoint=Choice(WHICH), device=Choice(DEVICES), workers=PROCESSES, batch=Int(1, 4096),
                      record=Flag(), record_format=Choice(VIDEO_FORMATS), baselines=Flag(), n_boot=Int(1, 1_000_000),
                      boot_seed=SEED, overwrite=Flag())
        if self.name and ("/" in self.name or self.name.startswith(".") or self.name in BASELINES):
            raise ConfigError(f"--name {self.name!r}: a folder name that is not a baseline's "
                              f"({', '.join(BASELINES)})")

    @property
    def town_name(self) -> str:
        return TOWN_ALIASES.get(self.town, self.town)

    def out_dir(self) -> Path:
        """The output folder: ``--out`` or ``RUN/drive-<town>-s<seed>``."""
        return Path(self.out) if self.out else Path(self.run) / f"drive-{self.town}-s{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class DriveSummary:
    """What a drive did: routes driven and skipped, time, the results table."""

    out: Path
    policy: str
    driven: dict[str, int]              # driver → routes driven now
    cached: dict[str, int]              # driver → routes already finished in OUT
    steps: int                          # route-steps driven now
    seconds: float                      # wall time of the driving
    table: ResultsTable
    timing: dict[str, Any] = field(default_factory=dict)

    def row(self, policy: str) -> Any:
        return next((r for r in self.table.rows if r.key.get("policy") == policy), None)

    def line(self) -> str:
        """The command's closing line."""
        n, c = sum(self.driven.values()), sum(self.cached.values())
        rate = f", {self.steps / self.seconds:,.0f} steps/s" if self.seconds > 0 and self.steps else ""
        r = self.row(self.policy)
        score = ""
        if r is not None:
            ipk = "n/a" if r.in_per_km.pooled is None else f"{r.in_per_km.pooled:.2f}"
            score = f"; {self.policy}: RC {r.rc_pct.mean:.1f} %, IN/km {ipk}, DS {r.ds_pct.mean:.1f} % over {r.n} runs"
        return (f"drove {n:,} route(s) in {self.seconds:,.0f} s{rate} ({c:,} already there){score} "
                f"→ {self.out / RESULTS_FILE}")


def route_dir_name(route: str, seed: int) -> str:
    """``r07_s1``: a route directory's name."""
    return f"{route}_s{seed}"


# ---- steps ------------------------------------------------------------------------------------------------


def _scenarios(cfg: DriveConfig, policy: Policy) -> tuple[list[Scenario], int]:
    """The evaluation set at the simulation rate, and the control steps per logged training frame."""
    fps = cfg.fps or 1.0 / policy.dt
    ratio = policy.dt * fps
    steps_per_frame = int(round(ratio))
    if steps_per_frame < 1 or abs(ratio - steps_per_frame) > 1e-6:
        raise ConfigError(f"--fps {fps:g}: the training data was logged at {1 / policy.dt:g} frames/s; the "
                          f"simulation must step a whole number of times per logged frame so the window keeps "
                          f"the training spacing")
    weather = cfg.weather or EVAL_WEATHER.name
    sc_cfg = EvalScenarioConfig(routes=cfg.routes, seed=cfg.seed, route_length_m=cfg.route_length_m,
                                vehicles=cfg.vehicles, pedestrians=cfg.pedestrians,
                                size=max(16, min(2048, policy.camera.width)), fps=fps, weather=weather,
                                town=cfg.town_name, timeout_speed=cfg.timeout_speed)
    return eval_scenarios(sc_cfg), steps_per_frame


def _route_ids(n: int) -> list[str]:
    width = max(2, len(str(n - 1)))
    return [f"r{i:0{width}d}" for i in range(n)]


def _scenario_doc(cfg: DriveConfig, scenarios: Sequence[Scenario], rules: EndRules) -> dict[str, Any]:
    """What every driver's results in this folder must share: the routes and the end rules."""
    return {"seed": cfg.seed, "town": cfg.town_name, "routes": [sc.to_dict() for sc in scenarios],
            "rules": asdict(rules)}


def _check_out(out: Path, cfg: DriveConfig, policy: Policy) -> None:
    """Refuse an output that overlaps the run's checkpoints or the dataset."""
    run = Path(cfg.run).resolve()
    o = out.resolve()
    if o == run or run in o.parents and (o.relative_to(run).parts[0] in ("checkpoints", "samples")) \
            or o in run.parents:
        raise ConfigError(f"--out {out}: overlaps the run directory {cfg.run} (is it, holds it, or lies in its "
                          f"checkpoints); choose RUN/drive-… or a folder outside the run")
    if "://" not in policy.dataset:
        check_apart(out, {"the training dataset": Path(policy.dataset)})


def _own_entries(out: Path, drivers: Sequence[str]) -> tuple[list[Path], list[Path]]:
    """(files and route directories a drive wrote here, anything else) — what an overwrite may delete. A
    symbolic link is never a drive's, wherever it is."""
    own, foreign = [], []
    for p in out.iterdir():
        if p.name == LOCK_FILE:
            continue
        if is_link(p):
            foreign.append(p)
        elif p.is_file() and p.name in (DRIVE_FILE, PLAN_FILE, RESULTS_FILE):
            own.append(p)
        elif p.is_dir() and p.name in drivers:
            for r in p.iterdir():
                name = r.name[1:-len(".partial")] if r.name.startswith(".") and r.name.endswith(".partial") else r.name
                files = list(r.iterdir()) if r.is_dir() and not is_link(r) else []
                if not is_link(r) and r.is_dir() and name.startswith("r") and \
                        all(f.is_file() and not is_link(f) and f.name in ROUTE_FILES for f in files):
                    own.append(r)
                else:
                    foreign.append(r)
        else:
            foreign.append(p)
    return own, foreign


def _replaceable(route_dir: Path) -> bool:
    """True when a route directory without a finished ``route.json`` may be replaced by driving the route again:
    absent, or a real folder holding only regular files under a route directory's names."""
    if not route_dir.exists() and not is_link(route_dir):
        return True
    return route_dir.is_dir() and not is_link(route_dir) and all(
        f.is_file() and not is_link(f) and f.name in ROUTE_FILES for f in route_dir.iterdir())


def _links(out: Path) -> list[Path]:
    """The symbolic links in OUT and in its driver folders (a drive writes and deletes through none of them)."""
    found = []
    for p in out.iterdir():
        if is_link(p):
            found.append(p)
        elif p.is_dir():
            found += [r for r in p.iterdir() if is_link(r)]
    return found


def _prepare_out(out: Path, cfg: DriveConfig, doc: dict[str, Any], drivers: Mapping[str, dict[str, Any]]) -> dict:
    """Reuse (or start) OUT, which the caller has created and locked; returns the drive.json to write (earlier
    drivers kept when the routes agree)."""
    previous: dict[str, Any] = {}
    if any(p.name != LOCK_FILE for p in out.iterdir()):
        marker = out / DRIVE_FILE
        saved = None
        if marker.is_file() and not is_link(marker):
            saved = read_record(marker, "the drive's record", error=RunFileError)
            if isinstance(saved, dict) and saved.get("format") == DRIVE_FORMAT:
                saved = read_record(marker, "the drive's record", DRIVE_RECORD, RunFileError)
        if not isinstance(saved, dict) or saved.get("format") != DRIVE_FORMAT:
            refuse_foreign(out, [p for p in out.iterdir() if p.name != LOCK_FILE],
                           f"write a drive into {out} (no {DRIVE_FILE} of an earlier drive)")
        refuse_foreign(out, _links(out), "drive into a folder holding symbolic links (a drive writes and deletes "
                                         "through no link)")
        own, foreign = _own_entries(out, list(saved["drivers"]))
        if cfg.overwrite:
            refuse_foreign(out, foreign, "overwrite the earlier drive")
            for p in own:
                remove_own(p)
            for name in saved["drivers"]:
                folder = inside(out, name, f"{out / DRIVE_FILE}: drivers", RunFileError)
                if folder.is_dir() and not is_link(folder) and not any(folder.iterdir()):
                    folder.rmdir()
        else:
            if saved["scenarios"] != doc:
                raise ConfigError(f"--out {out}: holds a drive of other routes or end rules (seed, town, routes, "
                                  f"traffic, fps, max frames or blocked time differ); choose another --out or "
                                  f"pass --overwrite")
            previous = dict(saved["drivers"])
            for name, settings in drivers.items():
                if name in previous and previous[name] != settings:
                    diff = sorted(k for k in set(settings) | set(previous[name])
                                  if settings.get(k) != previous[name].get(k))
                    raise ConfigError(f"--out {out}: {name!r} was driven there with other settings "
                                      f"({', '.join(diff)}); choose another --name or --out, or pass --overwrite")
    return {"format": DRIVE_FORMAT, "version": 1, "scenarios": doc, "drivers": {**previous, **drivers}}


def _write_plan(out: Path, drive_doc: dict[str, Any], scenarios: Sequence[Scenario], seed: int) -> None:
    """``plan.json``: every driver of this folder on every route, before anything is driven."""
    routes = []
    for rid, sc in zip(_route_ids(len(scenarios)), scenarios):
        w = sc.world()
        routes.append({"route": rid, "seed": seed, "town": sc.town, "weather": sc.weather,
                       "planned_length_m": round(w.goal_s - w.start_s, 3)})
    policies = [*[b for b in BASELINES if b in drive_doc["drivers"]],
                *sorted(p for p in drive_doc["drivers"] if p not in BASELINES)]
    write_json_atomic(out / PLAN_FILE, {"policies": policies, "routes": routes})


# ---- driving: one driver's pending routes over the workers ----------------------------------------------


@dataclass(frozen=True)
class _DriverSpec:
    """How a worker builds its driver (the policy is loaded in the worker, not sent)."""

    kind: str                           # "policy" or a baseline's name
    dt: float
    run: str = ""
    checkpoint: str = "best"
    dataset: str = ""
    name: str = ""
    device: str = "cpu"
    agent: AgentConfig | None = None
    hold: str = "all"


def _make_driver(spec: _DriverSpec, slots: int, policy: Policy | None = None) -> Driver:
    if spec.kind != "policy":
        return make_baseline(spec.kind, spec.dt, spec.hold)
    if policy is None:
        policy = load_policy(spec.run, spec.checkpoint, spec.dataset or None, spec.name or None, spec.device)
    assert spec.agent is not None
    return PolicyDriver(policy, spec.agent, slots)


def _single_threaded() -> Callable[[], None]:
    """One intra-op thread (torch, OpenCV) for this process; returns the undo."""
    import cv2
    import torch

    t, c = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    def undo() -> None:
        torch.set_num_threads(t)
        cv2.setNumThreads(c)
    return undo


def _worker(spec: _DriverSpec, slots: int, rules: EndRules, record: RecordConfig | None, tasks: Any,
            results: Any) -> None:
    """A drive worker: build the driver, then drive jobs from ``tasks`` (None ends) K at a time."""
    try:
        _single_threaded()
        driver = _make_driver(spec, slots)

        def jobs() -> Iterator[RouteJob]:
            while (job := tasks.get()) is not None:
                yield job

        pending = [0, time.perf_counter()]

        def steps(n: int) -> None:
            pending[0] += n
            if time.perf_counter() - pending[1] > 0.5:
                results.put(("steps", pending[0]))
                pending[:] = [0, time.perf_counter()]

        def done(r: RouteResult) -> None:
            results.put(("steps", pending[0]))
            pending[0] = 0
            results.put(("done", r))

        drive_routes(driver, jobs(), slots, rules, record, on_done=done, on_steps=steps)
        results.put(("exit", None))
    except BaseException as e:  # report, then die: the parent stops the drive with this error
        import pickle

        try:
            pickle.dumps(e)
        except Exception:
            e = RuntimeError(f"{type(e).__name__}: {e}")
        results.put(("error", (e, traceback.format_exc())))


def _worker_context() -> Any:
    """Workers start from a fresh fork server, never by forking this process: a process that has run torch
    (or OpenCV) with several threads holds OpenMP thread-pool state a forked child deadlocks on. The server
    imports the drive stack and builds the held-out town once (``pipelines.drive.warmup``), so a worker
    starts in a fraction of a second."""
    methods = mp.get_all_start_methods()
    if "forkserver" not in methods:
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["pipelines.drive.warmup"])
    return ctx


def _drive_pool(spec: _DriverSpec, jobs: list[RouteJob], cfg: DriveConfig, rules: EndRules,
                record: RecordConfig | None, on_done: Callable[[RouteResult], None],
                on_steps: Callable[[int], None], policy: Policy | None) -> None:
    """Drive ``jobs`` with ``cfg.workers`` processes (in this process for one), ``cfg.batch`` routes each."""
    workers = min(cfg.workers, len(jobs))
    if workers <= 1:
        undo = _single_threaded()
        try:
            drive_routes(_make_driver(spec, cfg.batch, policy), jobs, cfg.batch, rules, record, on_done, on_steps)
        finally:
            undo()
        return
    ctx = _worker_context()
    tasks, results = ctx.Queue(), ctx.Queue()
    for job in jobs:
        tasks.put(job)
    for _ in range(workers):
        tasks.put(None)
    procs = [ctx.Process(target=_worker, args=(spec, cfg.batch, rules, record, tasks, results), daemon=True)
             for _ in range(workers)]
    for p in procs:
        p.start()
    exited = 0
    try:
        while exited < workers:
            try:
                kind, payload = results.get(timeout=0.5)
            except queue.Empty:
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead or all(p.exitcode is not None for p in procs):
                    code = dead[0].exitcode if dead else 0
                    raise WorkerCrashError(f"a drive worker died (exit code {code}) before finishing its routes; "
                                           f"the finished routes are kept: run the same command again to "
                                           f"resume") from None
                continue
            if kind == "steps":
                on_steps(payload)
            elif kind == "done":
                on_done(payload)
            elif kind == "exit":
                exited += 1
            else:
                err, _tb = payload
                raise err
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join(timeout=5)


# ---- the stage --------------------------------------------------------------------------------------------


def _results(out: Path, cfg: DriveConfig, drive_doc: dict[str, Any], timing: dict[str, Any]) -> ResultsTable:
    runs = metrics_of_logs(read_route_logs(out), read_plan(out / PLAN_FILE))
    table = aggregate(runs, ("policy",), n_boot=cfg.n_boot, seed=cfg.boot_seed)
    write_json_atomic(out / RESULTS_FILE, {"format": "datakit-drive-results", "version": 1,
                                     "penalty_version": table.penalty_version, "table": table.to_dict(),
                                     "drivers": drive_doc["drivers"], "timing": timing,
                                     "runs": [m.to_dict() for m in runs]})
    return table


@logs_summary
def run(cfg: DriveConfig, progress: Callable[..., None] | None = None) -> DriveSummary:
    """Drive the policy and the baselines on the evaluation routes; write the logs and the results.

    Args:
        cfg: the drive.
        progress: called as ``progress(done=, total=, steps=, policy=)`` while driving.

    Returns:
        The :class:`DriveSummary`.

    Raises:
        CheckpointError: the run holds no trained policy (no ensemble, no checkpoint, another image size).
        ConfigError: bad options, a policy trained on frames of a nominal camera mount (``--camera-preset``),
            a policy without a speed head and no ``--target-speed``, a town that cannot
            place the requested actors, an ``--out`` that overlaps the run or the dataset or holds a drive of
            other routes.
        OutputNotWritableError: ``--out`` holds files a drive did not write, or a symbolic link; writing failed
            (disk full: the message says what ingest says).
        RunLockedError: another drive writes ``--out``.
        RunFileError: a damaged ``drive.json``.
        WorkerCrashError: a worker process died (finished routes are kept; rerun to resume).
    """
    policy = load_policy(cfg.run, cfg.checkpoint, cfg.dataset or None, cfg.name or None, cfg.device)
    policy.camera.require_mount(cfg.run, "the closed loop cannot render the camera the policy was trained on")
    scenarios, steps_per_frame = _scenarios(cfg, policy)
    dt = scenarios[0].dt
    agent = AgentConfig(dt=dt, target_speed=cfg.target_speed, max_speed=cfg.max_speed,
                        jpeg_quality=cfg.jpeg_quality, precision=cfg.precision, steps_per_frame=steps_per_frame,
                        hold=cfg.hold)
    specs = {b: _DriverSpec(kind=b, dt=dt, hold=cfg.hold) for b in (BASELINES if cfg.baselines else ())}
    specs[policy.name] = _DriverSpec(kind="policy", dt=dt, run=cfg.run, checkpoint=cfg.checkpoint,
                                     dataset=cfg.dataset, name=cfg.name, device=cfg.device, agent=agent)
    drivers = {name: _make_driver(spec, 1, policy).settings() if spec.kind == "policy"
               else make_baseline(spec.kind, dt, cfg.hold).settings() for name, spec in specs.items()}
    rules = EndRules(blocked_s=cfg.blocked_s, stop_on_terminal=cfg.stop_on_terminal,
                     end_on_route_deviation=cfg.end_on_route_deviation, max_frames=cfg.max_frames)
    out = cfg.out_dir()
    _check_out(out, cfg, policy)
    if out.exists() and not out.is_dir():
        raise OutputNotWritableError(f"--out {out}: is a file, expected a folder")
    with ExitStack() as stack:
        with write_failures(out, "the drive's folder", "fix the output and run again"):
            out.mkdir(parents=True, exist_ok=True)
        stack.enter_context(output_lock(out, "drive"))          # a second drive into OUT is refused
        stack.enter_context(write_failures(out, "the drive", "rerun the same command: finished routes are kept"))
        return _drive(cfg, out, policy, scenarios, specs, drivers, rules, progress)


def _drive(cfg: DriveConfig, out: Path, policy: Policy, scenarios: Sequence[Scenario],
           specs: Mapping[str, _DriverSpec], drivers: Mapping[str, dict[str, Any]], rules: EndRules,
           progress: Callable[..., None] | None) -> DriveSummary:
    """The locked part of :func:`run`: OUT's records first, then every pending route, then the results."""
    drive_doc = _prepare_out(out, cfg, _scenario_doc(cfg, scenarios, rules), drivers)
    write_json_atomic(out / DRIVE_FILE, {**drive_doc, "config": cfg.to_dict()})
    _write_plan(out, drive_doc, scenarios, cfg.seed)
    record = RecordConfig(fmt=cfg.record_format) if cfg.record else None
    ids = _route_ids(len(scenarios))
    pending = {name: [RouteJob(sc, rid, cfg.seed, out / name / route_dir_name(rid, cfg.seed))
                      for rid, sc in zip(ids, scenarios)
                      if not (out / name / route_dir_name(rid, cfg.seed) / ROUTE_FILE).is_file()]
               for name in specs}
    refuse_foreign(out, [j.out for jobs in pending.values() for j in jobs if not _replaceable(j.out)],
                   "replace unfinished route directories holding what a drive does not write")
    total = sum(len(v) for v in pending.values())
    counts = {"done": 0, "steps": 0}
    timing: dict[str, Any] = {}
    t0 = time.perf_counter()
    for name, spec in specs.items():
        if not pending[name]:
            continue
        (out / name).mkdir(exist_ok=True)
        t_driver, steps_before = time.perf_counter(), counts["steps"]

        def on_done(r: RouteResult, name: str = name) -> None:      # name bound now, not at call time
            counts["done"] += 1
            if progress is not None:
                progress(done=counts["done"], total=total, steps=counts["steps"], policy=name)

        def on_steps(n: int, name: str = name) -> None:
            counts["steps"] += n
            if progress is not None:
                progress(done=counts["done"], total=total, steps=counts["steps"], policy=name)

        _drive_pool(spec, pending[name], cfg, rules, record, on_done, on_steps, policy)
        seconds = time.perf_counter() - t_driver
        steps = counts["steps"] - steps_before
        timing[name] = {"routes": len(pending[name]), "steps": steps, "seconds": round(seconds, 3),
                        "steps_per_s": round(steps / seconds, 1) if seconds > 0 else None,
                        "workers": min(cfg.workers, len(pending[name])), "batch": cfg.batch}
    seconds = time.perf_counter() - t0
    table = _results(out, cfg, drive_doc, timing)
    return DriveSummary(out=out, policy=policy.name, driven={n: len(v) for n, v in pending.items()},
                        cached={n: len(scenarios) - len(v) for n, v in pending.items()}, steps=counts["steps"],
                        seconds=seconds, table=table, timing=timing)
