"""``datakit train-apn --grid``: every combination × merge × seed as independent train-apn runs, resumable.

```
RUN/
  grid.json                      every planned run with its status and final/best validation metrics
  grid.md                        the same as a table
  brn-s1337/                     the BRN alone: no merge, one run per seed
  mpn+brn-conv-s1337/            <combo>-<merge>-s<seed>: a train-apn run directory each
  ...
```
The caches of the frozen networks are computed (or found complete: ``0 of N shards to compute``) once
before the runs and shared by all of them. Runs are independent, so a killed grid rerun with
``--resume`` skips the finished runs, resumes a half-done one from its latest checkpoint (the core's
exact resume) and starts the rest. Every planned run is listed and reported, whatever its result:
results vary with the seed, so several seeds per cell are reported side by side, never selected.
"""

from __future__ import annotations

import dataclasses
import math
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from datakit.errors import ConfigError, DatakitError, OutputNotWritableError, RunFileError, TrainingError
from datakit.logs import logs_summary
from datakit.options import SEED, Choice, Flag, Names, check_options
from datakit.outputs import LOCK_FILE, check_apart, output_lock, write_atomic
from datakit.runfiles import NAME, Enum, Int, List, Obj, Opt, Str, inside, read_record
from datakit.safejson import write_json_atomic
from models import COMBOS, MERGE_KINDS
from pipelines.cache.config import CacheConfig
from pipelines.cache.run import run as run_cache
from pipelines.common.rundir import SUMMARY, RunDir, config_differences, read_metrics
from pipelines.train.apn import TrainAPNConfig, _uses, run as run_apn

__all__ = ["GRID_FORMAT", "GRID_FILE", "GRID_TABLE", "BRN_MODES", "GridConfig", "GridSummary", "PlannedRun",
           "plan_runs", "brn_run_name", "format_grid", "run", "read_grid", "SUMMARY", "GRID_RECORD"]

GRID_FORMAT = "datakit-grid"
GRID_FILE = "grid.json"
BRN_MODES: tuple[str, ...] = ("train", "init", "freeze")
GRID_TABLE = "grid.md"
_MUTABLE = ("base.train.workers", "base.train.threads", "base.train.device", "base.train.resume",
            "base.train.overwrite", "base.train.log_every", "base.train.dataset", "base.train.cache_dir")
_TABLE_METRICS = ("w5_l1", "w10_l1", "w10_epe", "speed_mae", "left.w10_l1", "right.w10_l1")
#: What grid.json's readers rely on (its runs' ``dir`` is a plain name inside the grid, checked again where it is
#: followed: ``datakit.runfiles.inside``); a run's summary.json is ``pipelines.common.rundir.SUMMARY``.
GRID_RUN = Obj({"name": NAME, "combo": Enum(COMBOS), "merge": Opt(Str()), "seed": Int(0), "dir": NAME,
                "status": Str()})
GRID_RECORD = Obj({"format": Enum((GRID_FORMAT,)), "config": Obj(), "runs": List(GRID_RUN)}, {"caches": Obj()})


@dataclass
class GridConfig:
    """A grid of train-apn runs: ``base`` for every run (``base.train.out`` is the grid's directory)."""

    base: TrainAPNConfig                     # every run's options; combo, merge and train.seed/out set per run
    combos: tuple[str, ...] = COMBOS         # combinations trained
    merges: tuple[str, ...] = MERGE_KINDS    # merges of every combination with more than one embedding
    seeds: tuple[int, ...] = (1337,)         # seeds of every cell (each its own run)
    caches: bool = True                      # compute (or find complete) the frozen networks' caches first
    cache_root: str = ""                     # folder of the grid's caches (<root>/mpn, dpn, brn-s<seed>); "" → the
    #                                          dataset's cache/ (a study of a user's dataset writes none there)
    brn: str = "train"                       # the BRN of the runs with MPN/DPN: "train" from scratch with the APN;
    #                                          "init": warm-started from the BRN-only run of the same seed (paper:
    #                                          "a good initial policy for warm starting"); "freeze": that run's BRN
    #                                          frozen, η from its cache (no image read: the fast path)
    warm: str = ""                           # an earlier grid (e.g. the previous on-policy round's): each BRN-only
    #                                          run starts from the BRN of that grid's BRN-only run of its seed

    def __post_init__(self) -> None:
        if isinstance(self.base, Mapping):
            self.base = TrainAPNConfig.from_dict(self.base)
        for name in ("combos", "merges"):
            if isinstance(getattr(self, name), str):
                setattr(self, name, (getattr(self, name),))
        if isinstance(self.seeds, int) and not isinstance(self.seeds, bool):
            self.seeds = (self.seeds,)
        check_options(self, combos=Names(COMBOS, option="--combo"), merges=Names(MERGE_KINDS, option="--merge"),
                      caches=Flag(), brn=Choice(BRN_MODES, option="--grid-brn"))
        self.combos = tuple(v for v in COMBOS if v in self.combos)
        self.merges = tuple(v for v in MERGE_KINDS if v in self.merges)
        if self.brn != "train" and ("brn" not in self.combos or self.base.init_brn or self.base.freeze_brn):
            raise ConfigError(f"--grid-brn {self.brn}: takes each seed's BRN-only run of this grid, so the grid must "
                              f"train combo brn and no --init-brn/--freeze-brn may be given")
        self.warm = str(self.warm or "")
        if self.warm and "brn" not in self.combos:
            raise ConfigError(f"--warm {self.warm}: warm-starts the grid's BRN-only runs, and it trains none")
        seeds = tuple(self.seeds) if isinstance(self.seeds, (list, tuple)) else ()
        if not 1 <= len(seeds) <= 1000 or len(set(seeds)) != len(seeds) or any(SEED.problem(s) for s in seeds):
            raise ConfigError(f"--seeds: expected 1 to 1000 distinct integers in 0..{SEED.high}, got {self.seeds!r}")
        self.seeds = seeds

    def to_dict(self) -> dict[str, Any]:
        return {"base": self.base.to_dict(), "combos": list(self.combos), "merges": list(self.merges),
                "seeds": list(self.seeds), "caches": self.caches, "brn": self.brn, "warm": self.warm,
                **({"cache_root": self.cache_root} if self.cache_root else {})}   # grids before it resume unchanged


@dataclass(frozen=True)
class PlannedRun:
    """One run of the grid."""

    name: str
    combo: str
    merge: str
    seed: int


def plan_runs(cfg: GridConfig) -> list[PlannedRun]:
    """Every run, in order: combination, merge, seed (the BRN alone once per seed: it has no merge)."""
    out = []
    for combo in cfg.combos:
        merges = (cfg.merges[0],) if combo == "brn" else cfg.merges
        for merge in merges:
            for seed in cfg.seeds:
                name = brn_run_name(seed) if combo == "brn" else f"{combo}-{merge}-s{seed}"
                out.append(PlannedRun(name, combo, merge, seed))
    return out


def _run_config(cfg: GridConfig, planned: PlannedRun, root: Path, resume: bool, overwrite: bool) -> TrainAPNConfig:
    base, uses = cfg.base, _uses(planned.combo)
    train = dataclasses.replace(base.train, out=str(root / planned.name), seed=planned.seed, resume=resume,
                                overwrite=overwrite)
    caches = {f"{m}_cache": _cache_dir(cfg, m) for m in ("mpn", "dpn") if uses[m] and not getattr(base, f"{m}_cache")}
    unused = {name: "" for name in ("mpn", "dpn", "mpn_cache", "dpn_cache") if not uses[name.split("_")[0]]}
    brn: dict[str, str] = {}
    if cfg.brn != "train" and planned.combo != "brn":       # this seed's BRN-only run of the grid
        brn = {f"{cfg.brn}_brn": str(root / brn_run_name(planned.seed))}
        if cfg.brn == "freeze":
            brn["brn_cache"] = _cache_dir(cfg, brn_run_name(planned.seed))
    if cfg.warm and planned.combo == "brn":                 # the earlier grid's BRN of this seed
        brn = {"init_brn": str(Path(cfg.warm) / brn_run_name(planned.seed))}
    return dataclasses.replace(base, train=train, combo=planned.combo, merge=planned.merge, model=None, sources={},
                               **{**caches, **unused}, **brn)


def _cache_dir(cfg: GridConfig, name: str) -> str:
    """The cache folder of ``name`` (mpn, dpn, brn-s<seed>) under ``cache_root``; "" → found in the dataset."""
    return str(Path(cfg.cache_root) / name) if cfg.cache_root else ""


def brn_run_name(seed: int) -> str:
    """The directory name of a grid's BRN-only run of ``seed``."""
    return f"brn-s{seed}"


# ---- the record --------------------------------------------------------------------------------------

@dataclass
class GridSummary:
    """What the grid did; ``line()`` is the command's last line."""

    out: str
    runs: list[dict[str, Any]]
    seconds: float
    trained: int                       # runs trained (or resumed) by this invocation
    skipped: int                       # runs found finished

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.runs:
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out

    def line(self) -> str:
        counts = ", ".join(f"{n} {s}" for s, n in sorted(self.counts().items()))
        return (f"train-apn --grid: {len(self.runs)} runs ({counts}; {self.trained} trained now, {self.skipped} "
                f"finished before) in {self.seconds:,.0f} s → {Path(self.out) / GRID_FILE}")


def _best_val(run: Path, step: int | None) -> dict[str, Any] | None:
    if step is None or step < 0 or not RunDir(run).metrics.exists():
        return None
    rows = [r for r in read_metrics(RunDir(run).metrics) if r.get("split") == "val" and r.get("step") == step]
    return {k: v for k, v in rows[-1].items() if k not in ("split", "step", "epoch")} if rows else None


def _finished(run: Path) -> dict[str, Any] | None:
    summary = RunDir(run).summary
    return read_record(summary, "the run's summary", SUMMARY, RunFileError) if summary.exists() else None


def _entry(planned: PlannedRun, root: Path, status: str, error: str | None = None) -> dict[str, Any]:
    run = root / planned.name
    entry: dict[str, Any] = {"name": planned.name, "combo": planned.combo, "merge": None if planned.combo == "brn"
                             else planned.merge, "seed": planned.seed, "dir": planned.name, "status": status,
                             "error": error}
    summary = _finished(run) if status == "done" else None
    if summary is not None:
        best = dict(summary.get("best") or {})
        best["val"] = _best_val(run, best.get("step"))
        entry.update(steps=summary["steps"], epochs=summary["epochs"], stopped=summary["stopped"],
                     seconds=summary["seconds"], final=summary["final"], best=best)
    return entry


def read_grid(root: Path | str) -> tuple[dict[str, Any], list[Path]]:
    """A grid's ``grid.json``, checked (:data:`GRID_RECORD`), and the folder of each planned run in grid order:
    ``runs[].dir`` is a plain name of a folder inside the grid, never a path elsewhere (issue 20 §1).

    Raises:
        InputNotFoundError: no ``grid.json`` there.
        RunFileError: a damaged record, or a ``dir`` that is absolute, climbs out with ``..`` or leads outside.
    """
    root = Path(root)
    path = root / GRID_FILE
    doc = read_record(path, "the grid record", GRID_RECORD, RunFileError)
    return doc, [inside(root, r["dir"], f"{path}: runs[{i}].dir", RunFileError) for i, r in enumerate(doc["runs"])]


def _cell(v: Any) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else (
        f"{v:.3f}" if isinstance(v, float) else str(v))


def format_grid(runs: list[dict[str, Any]]) -> str:
    """A markdown table: one row per planned run; final validation metrics (m, m/s) and the best step."""
    head = ["run", "combo", "merge", "seed", "status", "steps", *(f"final {m}" for m in _TABLE_METRICS),
            "best step", "best val loss"]
    rows = []
    for r in runs:
        val = (r.get("final") or {}).get("val") or {}
        best = r.get("best") or {}
        rows.append([r["name"], r["combo"], r["merge"] or "—", r["seed"], r["status"], r.get("steps"),
                     *(val.get(m) for m in _TABLE_METRICS), best.get("step"), best.get("val_loss")])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


class _Grid:
    """One grid of train-apn runs: :meth:`prepare` makes (or checks, on ``--resume``) the grid directory and its
    grid.json, the frozen networks' caches are computed once, then every planned run is trained (or skipped when
    finished) in plan order and its status and metrics recorded in ``entries`` (run name → its grid.json entry).

    Attributes: ``cfg``, ``root`` (the grid directory), ``planned`` (every run, in order), ``entries``,
    ``brn_caches`` (a BRN-only run's η cache, with ``brn="freeze"``), and the progress callbacks.
    """

    def __init__(self, cfg: GridConfig, progress: Callable[..., None] | None,
                 on_step: Callable[..., None] | None) -> None:
        self.cfg, self.progress, self.on_step = cfg, progress, on_step
        self.root = Path(cfg.base.train.out)
        self.planned = plan_runs(cfg)
        self.entries: dict[str, dict[str, Any]] = {}
        self.brn_caches: dict[str, dict[str, Any]] = {}     # BRN-only run → its η cache (brn="freeze")

    def prepare(self, lock: ExitStack) -> dict[str, Any]:
        """The grid directory: new, or (``--resume``) one whose grid.json holds this very grid; locked into ``lock``."""
        cfg, root = self.cfg, self.root
        base = cfg.base
        inputs = {f"--{n.replace('_', '-')} {getattr(base, n)}": Path(getattr(base, n)) for n in
                  ("mpn", "dpn", "mpn_cache", "dpn_cache", "init_brn", "freeze_brn", "brn_cache") if getattr(base, n)}
        check_apart(root, {"the dataset": Path(base.train.dataset), **inputs})
        doc = {"format": GRID_FORMAT, "version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
               "config": cfg.to_dict(), "caches": {}, "runs": []}
        if root.exists() and not root.is_dir():
            raise OutputNotWritableError(f"--out {root}: is a file, expected the grid's folder")
        root.mkdir(parents=True, exist_ok=True)
        lock.enter_context(output_lock(root, "train-apn --grid"))
        path = root / GRID_FILE
        if path.exists() or path.is_symlink():
            saved = read_record(path, "the grid record", error=RunFileError)
            if not isinstance(saved, dict) or saved.get("format") != GRID_FORMAT:
                raise OutputNotWritableError(f"{path}: not a datakit grid record; choose another --out")
            saved = read_record(path, "the grid record", GRID_RECORD, RunFileError)
            if not cfg.base.train.resume:
                raise OutputNotWritableError(f"--out {root}: holds a grid; pass --resume to continue it")
            diff = config_differences(saved["config"], doc["config"], _MUTABLE)
            if diff:
                raise ConfigError(f"{root}: cannot resume the grid with a changed config: " + "; ".join(diff))
            doc["created"] = saved.get("created", doc["created"])
        elif any(p.name != LOCK_FILE for p in root.iterdir()):
            raise OutputNotWritableError(f"--out {root}: not empty and holds no {GRID_FILE}; choose another --out")
        return doc

    def caches(self) -> dict[str, Any]:
        """The frozen networks' caches, once for every run (incremental: a complete one costs a plan)."""
        base, out = self.cfg.base, {}
        uses = {m: any(_uses(p.combo)[m] for p in self.planned) for m in ("mpn", "dpn")}
        jobs = [(m, getattr(base, m), getattr(base, f"{m}_cache")) for m in ("mpn", "dpn")
                if uses[m] and getattr(base, m)]
        if base.freeze_brn:
            jobs.append(("brn", base.freeze_brn, base.brn_cache))
        for model, checkpoint, where in jobs:
            s = run_cache(CacheConfig(dataset=base.train.dataset, model=model, checkpoint=checkpoint,
                                      which=base.which, out=where or _cache_dir(self.cfg, model),
                                      dtype=base.cache_dtype, loader_workers=base.train.workers,
                                      device=base.train.device,
                                      threads=base.train.threads))
            out[model] = {"dir": s.cache_dir, "key": s.key, "plan": s.plan}
        return out

    def write(self, doc: dict[str, Any]) -> None:
        doc["runs"] = [self.entries[p.name] for p in self.planned]
        if self.brn_caches:
            doc.setdefault("caches", {})["brn"] = dict(sorted(self.brn_caches.items()))
        doc["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        write_json_atomic(self.root / GRID_FILE, doc)
        write_atomic(self.root / GRID_TABLE, (format_grid(doc["runs"]) + "\n").encode())

    def one(self, i: int, planned: PlannedRun) -> str:
        """Train (or resume) one run; returns its status."""
        run = RunDir(self.root / planned.name)
        resume = run.config.exists() and run.latest.exists()
        overwrite = run.root.exists() and any(run.root.iterdir()) and not resume
        cfg = _run_config(self.cfg, planned, self.root, resume=resume, overwrite=overwrite)

        def report(**kw: Any) -> None:
            if self.progress is not None:
                self.progress(run=i + 1, runs=len(self.planned), name=planned.name, **kw)

        if cfg.freeze_brn:                      # η of this seed's BRN: cached once (incremental afterwards)
            base = self.cfg.base
            c = run_cache(CacheConfig(dataset=base.train.dataset, model="brn", checkpoint=cfg.freeze_brn,
                                      which=base.which, out=cfg.brn_cache, dtype=base.cache_dtype,
                                      loader_workers=base.train.workers, device=base.train.device,
                                      threads=base.train.threads))
            self.brn_caches[Path(cfg.freeze_brn).name] = {"dir": c.cache_dir, "key": c.key, "plan": c.plan}
        try:
            run_apn(cfg, progress=report, on_step=self.on_step)
        except TrainingError as e:              # this run diverged: recorded, the grid goes on
            self.entries[planned.name] = _entry(planned, self.root, "failed", str(e))
            return "failed"
        return "done"

    def run(self) -> GridSummary:
        with ExitStack() as lock:       # one writer of the grid at a time; each run locks its own folder too
            return self._run(lock)

    def _run(self, lock: ExitStack) -> GridSummary:
        t0 = time.perf_counter()
        doc = self.prepare(lock)
        finished = {p.name for p in self.planned if _finished(self.root / p.name) is not None}
        for p in self.planned:
            self.entries[p.name] = _entry(p, self.root, "done" if p.name in finished else "planned")
        self.write(doc)
        if self.cfg.caches:
            doc["caches"] = self.caches()
            self.write(doc)
        trained = 0
        for i, p in enumerate(self.planned):
            if p.name in finished:
                continue
            self.entries[p.name] = _entry(p, self.root, "running")
            self.write(doc)
            try:
                status = self.one(i, p)
            except DatakitError as e:           # a user error (a stale cache, a bad option): stop the grid here
                self.entries[p.name] = _entry(p, self.root, "failed", str(e))
                self.write(doc)
                raise
            except BaseException:               # killed (KeyboardInterrupt) or a bug: the run stays "running"
                self.write(doc)
                raise
            trained += 1
            if status == "done":
                self.entries[p.name] = _entry(p, self.root, "done")
            self.write(doc)
        return GridSummary(out=str(self.root), runs=doc["runs"], seconds=round(time.perf_counter() - t0, 2),
                           trained=trained, skipped=len(finished))


@logs_summary
def run(cfg: GridConfig, progress: Callable[..., None] | None = None,
        on_step: Callable[..., None] | None = None) -> GridSummary:
    """Train every planned run of the grid into ``cfg.base.train.out`` (resumable, see the module docstring).

    Args:
        cfg: the grid.
        progress: called after each step with ``run=, runs=, name=`` and the core's ``step, total, epoch,
            loss, samples``.
        on_step: passed to every run's training loop (tests).

    Raises:
        ConfigError, OutputNotWritableError, StaleCacheError …: a user error stops the grid (grid.json says
            where); a run whose loss diverges is recorded as failed and the grid goes on.
    """
    return _Grid(cfg, progress, on_step).run()
