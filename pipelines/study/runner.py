"""``datakit study``: the whole paper in one command, resumable at stage granularity (``docs/study.md``).

Stages, in order (each one the library function its own command calls, so a study is exactly the
commands a user would type, with the preset's sizes)::

    synth      STUDY/raw/                    training towns and weathers (the evaluation town and weather
                                             are held out by the synthetic town itself)
    ingest     STUDY/dataset/                (or --dataset DS: an existing dataset, e.g. ingested CARLA logs)
    train-mpn  STUDY/runs/mpn/               KARNet
    train-dpn  STUDY/runs/dpn/               segmentation, lead distance, light (lead + light without seg)
    grid       STUDY/runs/policies/          every combination × merge × seed (the BRN alone once per seed),
                                             the MPN/DPN caches computed once first (datakit train-apn --grid)
    dagger-K   STUDY/raw/…_rK_…, dataset,    on-policy round K (DAgger): the last grid's BRN-only policy of the
               STUDY/runs/policies-rK/       first seed drives the training towns (datakit synth --driver), the
                                             autopilot labels and takes over; appended to the dataset (ingest
                                             --append: its full shards untouched, the caches recompute only the
                                             shards that changed); the grid again, its BRN warm-started
    evaluate   RUN/eval-val.json             open-loop metrics of every policy run (of the last grid)
    drive      STUDY/drive/s<seed>/          closed loop of every policy run and the baselines on the held-out
                                             town's routes at the protocol's fixed speed (each round's driver on
                                             the first evaluation seed's routes);
               STUDY/drive-speed/s<seed>/    the policies again at their speed head's speed (the second column);
                                             skipped with --dataset (it needs the CARLA agent)
    ablate     RUN/ablation-val.*            Table V of every MPN+DPN+BRN conv run
    results    STUDY/results.json            the headline table: each cell over routes × seeds, the paper beside
    report     STUDY/report.html             everything, in one self-contained page

``STUDY/study.json`` records the preset and each stage's state. A rerun skips the finished stages and
resumes the unfinished one with that stage's own resume (ingest's journal, the training core's exact
resume, the grid, the cache's shards, the drive's route directories); a rerun with another preset or
other options is refused with the differences. One study writes a folder at a time
(``datakit.outputs.output_lock``); ``study.json`` and the grid's ``grid.json`` are read back checked
(``datakit.runfiles``: a run's ``dir`` must be a folder inside the grid); a failed write (a full disk) says
what ingest says.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from datakit.errors import ConfigError, OutputNotWritableError, RunFileError
from datakit.logs import logs_summary
from datakit.options import PROCESSES, SEED, THREADS, Choice, check_options
from datakit.outputs import LOCK_FILE, check_apart, output_lock, write_failures
from datakit.runfiles import Enum, Obj, read_record
from pipelines.common.device import DEVICES
from pipelines.study.presets import Preset, preset

__all__ = ["STUDY_FORMAT", "STAGES", "StudyConfig", "StudySummary", "run", "SEED0", "stages", "DAGGER_EPISODES"]

STUDY_FORMAT = "datakit-study"
STUDY_FILE = "study.json"
STAGES: tuple[str, ...] = ("synth", "ingest", "train-mpn", "train-dpn", "grid", "evaluate", "drive", "ablate",
                           "results", "report")
DAGGER_EPISODES = "*_r[0-9]*_e*"   # the on-policy rounds' episode ids (datakit.synth.episode_id): always train


def stages(p: Preset) -> tuple[str, ...]:
    """The stages of a study of preset ``p``: :data:`STAGES` with one ``dagger-K`` per on-policy round."""
    rounds = tuple(f"dagger-{k}" for k in range(1, p.dagger_rounds + 1))
    i = STAGES.index("grid") + 1
    return (*STAGES[:i], *rounds, *STAGES[i:])
SEED0 = 1337                     # the first training seed (the authors'); a study's seeds are SEED0, SEED0 + 1, …
_RUNTIME = ("workers", "device", "threads", "progress")     # may change between a run and its resume
#: What a rerun relies on in study.json.
STUDY_RECORD = Obj({"format": Enum((STUDY_FORMAT,)), "config": Obj(),
                    "stages": Obj({s: Obj({"status": Enum(("planned", "running", "done"))}) for s in STAGES})})


@dataclass
class StudyConfig:
    """Options of ``datakit study``."""

    out: str = ""                      # the study folder
    preset: str = "tiny"               # micro | tiny | small | paper (pipelines.study.presets)
    seeds: int | None = None           # training seeds per cell (None: the preset's)
    brn_frames: int | None = None      # frames the BRN stacks (None: the preset's; the paper: 3)
    dataset: str = ""                  # an existing dataset instead of the synthetic town ("" → synthesise)
    workers: int = 2                   # processes for synth/ingest/drive, loader workers of every stage
    device: str = "auto"               # where every network runs (training, caching, evaluation, driving)
    threads: int = 1                   # torch intra-op threads per process
    eval_seed: int = 0                 # seed of the closed-loop route set

    def __post_init__(self) -> None:
        self.out, self.dataset = str(self.out), str(self.dataset or "")
        if not self.out:
            raise ConfigError("--out: give the study folder")
        _ = self.sizes                                     # validates preset and seeds
        check_options(self, workers=PROCESSES, device=Choice(DEVICES), threads=THREADS, eval_seed=SEED)
        if self.dataset:
            check_apart(Path(self.out), {"the dataset": Path(self.dataset)})

    @property
    def sizes(self) -> Preset:
        return preset(self.preset, self.seeds, self.brn_frames)

    @property
    def root(self) -> Path:
        return Path(self.out)

    @property
    def dataset_dir(self) -> Path:
        return Path(self.dataset) if self.dataset else self.root / "dataset"

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "sizes": self.sizes.to_dict()}


@dataclass
class StudySummary:
    """What the study did; ``line()`` is the command's last line."""

    out: str
    stages: dict[str, dict[str, Any]]
    seconds: float
    report: str = ""
    skipped: list[str] = field(default_factory=list)       # stages finished before this invocation

    def line(self) -> str:
        done = sum(1 for s in self.stages.values() if s["status"] in ("done", "skipped"))
        return (f"study: {done} of {len(self.stages)} stages ({len(self.skipped)} finished before) in "
                f"{self.seconds:,.0f} s → {self.report or self.out}")


Progress = Callable[..., None]       # progress(stage=, index=, stages=, **the stage's own progress fields)


class _Study:
    """One study folder: :meth:`open` makes or checks ``study.json``, :meth:`run` runs every stage not finished yet,
    in order, each by its own library function with the preset's sizes (a method per stage, named after it).

    Attributes: ``cfg``, ``p`` (the preset's sizes), ``root`` (the study folder) and its ``runs``, ``policies``
    (the grid) and ``drive_dir`` folders, ``doc`` (study.json as held in memory), ``progress``.
    """

    def __init__(self, cfg: StudyConfig, progress: Progress | None) -> None:
        self.cfg, self.p, self.progress = cfg, cfg.sizes, progress
        self.root = cfg.root
        self.runs = self.root / "runs"
        self.rounds = 0 if cfg.dataset else self.p.dagger_rounds  # on-policy rounds need the synthetic town
        self.policies = self.grid_dir(self.rounds)                # the last grid: what is evaluated and reported
        self.drive_dir = self.root / "drive"
        self.speed_dir = self.root / "drive-speed"
        self.stages = stages(self.p)
        self.doc: dict[str, Any] = {}

    def grid_dir(self, round_: int) -> Path:
        """The grid of on-policy round ``round_`` (0: the expert data's)."""
        return self.runs / ("policies" if round_ == 0 else f"policies-r{round_}")

    # ---- the record ------------------------------------------------------------------------------------

    def open(self) -> None:
        path = self.root / STUDY_FILE
        now = self.cfg.to_dict()
        if path.exists() or path.is_symlink():
            saved = read_record(path, "the study record", error=RunFileError)
            if not isinstance(saved, dict) or saved.get("format") != STUDY_FORMAT:
                raise OutputNotWritableError(f"{path}: not a datakit study record; choose another --out")
            saved = read_record(path, "the study record", STUDY_RECORD, RunFileError)
            old = {k: v for k, v in saved["config"].items() if k not in _RUNTIME}
            new = {k: v for k, v in now.items() if k not in _RUNTIME}
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            if diff:
                raise ConfigError(f"{self.root}: holds a study with other options ({', '.join(diff)}); rerun it "
                                  f"with the same options to continue, or choose another --out")
            self.doc = saved
            self.doc["config"] = now
        else:
            if any(p.name != LOCK_FILE for p in self.root.iterdir()):
                raise OutputNotWritableError(f"--out {self.root}: not empty and holds no {STUDY_FILE}; choose an "
                                             f"empty or new folder")
            self.doc = {"format": STUDY_FORMAT, "version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                        "config": now, "stages": {s: {"status": "planned"} for s in self.stages}}
        self.write()

    def write(self) -> None:
        from datakit.safejson import write_json_atomic

        self.doc["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        write_json_atomic(self.root / STUDY_FILE, self.doc)

    # ---- the stages ------------------------------------------------------------------------------------

    def seeds(self) -> tuple[int, ...]:
        return tuple(SEED0 + i for i in range(self.p.seeds))

    def train_options(self, out: Path, epochs: int, steps: int, batch: int, lr: float, **kw: Any) -> Any:
        from pipelines.train.config import TrainConfig

        resume = (out / "latest").exists()
        return TrainConfig(dataset=str(self.cfg.dataset_dir), out=str(out), size=self.p.size, epochs=epochs,
                           max_steps=steps, batch_size=batch, lr=lr, workers=self.cfg.workers,
                           threads=self.cfg.threads, device=self.cfg.device, keep=2, resume=resume,
                           overwrite=out.exists() and not resume, **kw)

    def synth(self) -> str:
        from datakit.synth import SynthConfig, synthesize

        if self.cfg.dataset:
            return "skipped: --dataset given"
        p, raw = self.p, self.root / "raw"
        s = synthesize(SynthConfig(out=raw, episodes=p.episodes, frames=p.frames, size=p.camera_px, seed=0,
                                   towns=p.towns, turn_bias=p.turn_bias, steer_noise=p.steer_noise,
                                   vehicles=p.vehicles, lead_start=p.lead_start, bend_start=p.bend_start,
                                   workers=self.cfg.workers, overwrite=True))
        return s.line()

    def ingest(self) -> str:
        from datakit.ingest import IngestConfig, ingest

        if self.cfg.dataset:
            return "skipped: --dataset given"
        out = self.root / "dataset"
        journal = out / ".ingest-journal.jsonl"
        s = ingest(IngestConfig(raw=self.root / "raw", out=out, workers=self.cfg.workers,
                                val_fraction=self.p.val_fraction, resume=journal.exists(),
                                train_only=(DAGGER_EPISODES,),
                                overwrite=(out / "index.json").exists() and not journal.exists()))
        return s.line()

    def train_mpn(self) -> str:
        from pipelines.train.mpn import TrainMPNConfig, run as run_mpn

        p = self.p
        train = self.train_options(self.runs / "mpn", p.perception_epochs, p.perception_steps, p.batch_size,
                                   p.mpn_lr or p.perception_lr)
        from models import MPNConfig
        from models.encoder import EncoderConfig

        model = MPNConfig(encoder=EncoderConfig(image_size=p.size), residual=p.mpn_residual)
        return run_mpn(TrainMPNConfig(train=train, history=p.history, frame_skip=p.frame_skip, model=model)).line()

    def train_dpn(self) -> str:
        from datakit.store.index import load_index
        from pipelines.train.dpn import HEADS, TrainDPNConfig, run as run_dpn, unlabelled_heads

        p = self.p
        missing = {m for e in load_index(self.cfg.dataset_dir)["episodes"].values() for m in e.get("missing") or []}
        dropped = {"seg": "no segmentation"} if "seg_front" in missing else {}
        dropped.update({h: "no label" for h in unlabelled_heads(str(self.cfg.dataset_dir), HEADS)})
        heads = tuple(h for h in HEADS if h not in dropped)
        note = "; heads left out: " + ", ".join(f"{h} ({why} in the dataset)" for h, why in dropped.items()) \
            if dropped else ""
        if not heads:
            return "skipped: the dataset has no label for any DPN head" + note
        train = self.train_options(self.runs / "dpn", p.perception_epochs, p.dpn_steps or p.perception_steps,
                                   p.batch_size, p.perception_lr)
        return run_dpn(TrainDPNConfig(train=train, heads=heads)).line() + note

    def grid(self, round_: int = 0) -> str:
        from models import BRNConfig
        from pipelines.train.apn import TrainAPNConfig, policy_apn
        from pipelines.train.grid import GridConfig, run as run_grid

        p, out = self.p, self.grid_dir(round_)
        resume = (out / "grid.json").exists()
        epochs = p.policy_epochs if round_ == 0 else p.dagger_epochs
        train = self.train_options(out, epochs, p.policy_steps, 2 * p.batch_size, p.policy_lr)
        train = dataclasses.replace(train, resume=resume, overwrite=False)
        brn = BRNConfig(frames=p.brn_frames, stem_channels=16, widths=(32, 64, 128, 256)) if p.narrow_brn else None
        base = TrainAPNConfig(train=train, mpn=str(self.runs / "mpn"), dpn=str(self.runs / "dpn"), brn=brn,
                              apn=policy_apn(),
                              frame_skip=p.frame_skip, brn_frames=p.brn_frames)
        # a user's dataset (--dataset) is only read: the caches go under the study folder
        caches = str(self.root / "cache") if self.cfg.dataset else ""
        # a grid before the last round only trains what drives the next round: the BRN-only policy
        combos = p.combos if round_ == self.rounds else ("brn",)
        s = run_grid(GridConfig(base=base, combos=combos, merges=p.merges, seeds=self.seeds(), brn=p.grid_brn,
                                warm=str(self.grid_dir(round_ - 1)) if round_ else "", cache_root=caches))
        failed = [r["name"] for r in s.runs if r["status"] != "done"]
        return s.line() + (f"; not finished: {', '.join(failed)}" if failed else "")

    def collector(self, round_: int) -> Path:
        """The policy that drives on-policy round ``round_``: the previous grid's BRN-only run of the first seed."""
        from pipelines.train.grid import brn_run_name

        return self.grid_dir(round_ - 1) / brn_run_name(SEED0)

    def dagger(self, round_: int) -> str:
        """On-policy round ``round_``: collect (the collector drives, the autopilot labels), re-ingest, retrain."""
        from datakit.synth import SynthConfig, synthesize
        from pipelines.drive.collect import PolicyDriverFactory

        p, state = self.p, self.doc["stages"][f"dagger-{round_}"]
        if self.cfg.dataset:
            return "skipped: --dataset given (on-policy rounds drive the synthetic town the data came from)"
        done = state.setdefault("steps", [])
        if "collect" not in done:
            cfg = SynthConfig(out=self.root / "raw", episodes=p.dagger_episodes, frames=p.frames, size=p.camera_px,
                              seed=0, towns=p.towns, turn_bias=p.turn_bias, vehicles=p.vehicles,
                              lead_start=p.lead_start, bend_start=p.bend_start, workers=self.cfg.workers,
                              overwrite=True, driver=str(self.collector(round_)),
                              dagger_round=round_, driver_speed=p.target_speed)
            s = synthesize(cfg, driver=PolicyDriverFactory.for_config(cfg))
            frames = sum(e.frames for e in s.episodes)
            state["collected"] = {"episodes": len(s.episodes), "frames": frames,
                                  "policy_frames": sum(e.policy_frames for e in s.episodes),
                                  "takeovers": sum(e.takeovers for e in s.episodes),
                                  "driven_km": round(sum(e.distance_m for e in s.episodes) / 1000, 4),
                                  "collector": str(self.collector(round_).relative_to(self.root))}
            done.append("collect")
            self.write()
        if "ingest" not in done:   # appended: the expert shards stay as they are, the caches recompute only the rest
            from datakit.ingest import IngestConfig, ingest

            ingest(IngestConfig(raw=self.root / "raw", out=self.root / "dataset", workers=self.cfg.workers,
                                val_fraction=self.p.val_fraction, train_only=(DAGGER_EPISODES,), append=True))
            done.append("ingest")
            self.write()
        c = state["collected"]
        share = c["policy_frames"] / max(c["frames"], 1)
        per_km = c["takeovers"] / max(c["driven_km"], 1e-9)
        return (f"round {round_}: {c['episodes']} episodes, the policy drove {share:.0%} of {c['frames']} frames "
                f"({c['takeovers']} takeovers, {per_km:.1f} per km); " + self.grid(round_))

    def policy_runs(self) -> list[Path]:
        """Every planned policy run of the grid, in grid order (failed ones included: they are reported)."""
        from pipelines.train.grid import read_grid

        return read_grid(self.policies)[1]

    def evaluate(self) -> str:
        from pipelines.evaluate.openloop import EvaluateConfig, evaluate

        done = 0
        for run in self.policy_runs():
            if (run / "summary.json").exists() and not (run / "eval-val.json").exists():
                evaluate(EvaluateConfig(run=str(run), workers=self.cfg.workers, threads=self.cfg.threads,
                                        device=self.cfg.device))
            done += (run / "eval-val.json").exists()
        return f"open-loop metrics of {done} runs"

    def drive(self) -> str:
        from datakit.synth import EVAL_WEATHERS
        from pipelines.drive.run import DriveConfig

        if self.cfg.dataset:
            return ("skipped: closed-loop driving needs the synthetic town the policy was trained in, or the "
                    "CARLA agent for a CARLA dataset (docs/carla.md)")
        p = self.p
        finished = [run for run in self.policy_runs() if (run / "summary.json").exists()]
        rounds = [(self.collector(k), f"{self.collector(k).name}-r{k - 1}") for k in range(1, self.rounds + 1)]
        folders: dict[str, list[DriveConfig]] = {}      # one drive folder per protocol and evaluation seed
        for seed in range(p.eval_seeds):
            weather = EVAL_WEATHERS[seed % len(EVAL_WEATHERS)].name      # each seed another held-out light
            jobs = [(run, run.name, p.target_speed, self.drive_dir) for run in finished]
            if seed == 0:      # each round's driver: the first seed's routes (the on-policy table's RC)
                jobs += [(run, name, p.target_speed, self.drive_dir) for run, name in rounds]
            if seed < p.speed_head_seeds:
                jobs += [(run, run.name, None, self.speed_dir) for run in finished]
            # the speed-head folders drive the policies alone: the baselines keep their own speeds in both
            for run, name, speed, root in jobs:
                out, first = str(root / f"s{seed}"), not folders        # the first drive records its videos
                folders.setdefault(out, []).append(DriveConfig(
                    run=str(run), out=out, routes=p.routes, seed=self.cfg.eval_seed + seed, weather=weather,
                    route_length_m=p.route_length_m, vehicles=p.traffic, pedestrians=p.traffic,
                    max_frames=p.max_frames, workers=1, device=self.cfg.device, batch=min(p.routes, 8),
                    record=first, baselines=root == self.drive_dir, name=name, target_speed=speed))
        _drive_folders(list(folders.values()), self.cfg.workers)
        n = sum(len(v) for v in folders.values())
        return (f"{n} drives of {p.routes} routes in {len(folders)} folders (policies at {p.target_speed:.2f} m/s "
                f"and at their speed heads', each round's driver, baselines; {p.eval_seeds} evaluation seed(s)) → "
                f"{self.drive_dir}")

    def ablate(self) -> str:
        from pipelines.evaluate.ablation import AblateConfig, run as run_ablate

        done = []
        for run in self.policy_runs():
            full = run.name.startswith("mpn+dpn+brn-conv-")
            if full and (run / "summary.json").exists() and not (run / "ablation-val.json").exists():
                run_ablate(AblateConfig(run=str(run), max_windows=self.p.ablate_windows, device=self.cfg.device,
                                        workers=self.cfg.workers))
            if full and (run / "ablation-val.json").exists():
                done.append(run.name)
        return f"Table V of {len(done)} runs" if done else "skipped: no MPN+DPN+BRN conv run finished"

    def results(self) -> str:
        from pipelines.study.results import write_results

        return write_results(self.root, self.policies, self.drive_dir if self.drive_dir.exists() else None,
                             self.speed_dir if self.speed_dir.exists() else None, self.dagger_rounds(),
                             self.p.target_speed, self.runs / "mpn", self.runs / "dpn")

    def dagger_rounds(self) -> list[dict[str, Any]]:
        """Each on-policy round as study.json recorded it (what it collected, with which driver)."""
        return [{"round": k, "driver_name": f"{self.collector(k).name}-r{k - 1}",
                 **self.doc["stages"][f"dagger-{k}"].get("collected", {})} for k in range(1, self.rounds + 1)]

    def report(self) -> str:
        from pipelines.report import ReportConfig, run as run_report

        s = run_report(ReportConfig(root=self.root, out=self.root / "report.html", sample_frames=4))
        self.doc["report"] = str(s.out)
        return f"{s.out} ({s.bytes:,} bytes; sections {', '.join(s.sections)})"

    # ---- the loop --------------------------------------------------------------------------------------

    def run(self) -> StudySummary:
        if self.root.exists() and not self.root.is_dir():
            raise OutputNotWritableError(f"--out {self.root}: is a file, expected the study folder")
        with write_failures(self.root, "the study", "fix the output and run again"):
            self.root.mkdir(parents=True, exist_ok=True)
        with output_lock(self.root, "study"), \
                write_failures(self.root, "the study", "rerun the same command: finished stages are kept"):
            return self._run()

    def run_stage(self, stage: str) -> str:
        """One stage by its method; its note."""
        name, _, k = stage.partition("-")
        return self.dagger(int(k)) if name == "dagger" else getattr(self, stage.replace("-", "_"))()

    def _run(self) -> StudySummary:
        t0 = time.perf_counter()
        self.open()
        skipped = [s for s in self.stages if self.doc["stages"][s]["status"] == "done"]
        for i, stage in enumerate(self.stages):
            state = self.doc["stages"][stage]
            if state["status"] == "done":
                continue
            beside = SIDE_BY_SIDE.get(stage)
            if beside is not None and (self.cfg.workers < 2 or self.doc["stages"][beside]["status"] == "done"):
                beside = None
            if self.progress is not None:
                self.progress(stage=stage + (f" + {beside}" if beside else ""), index=i, stages=len(self.stages))
            started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            for s in (stage, beside) if beside else (stage,):
                self.doc["stages"][s].update(status="running", started=started)
            self.write()
            # an error leaves the stage "running": resumable
            if beside is None:
                self._done(stage, *_timed(self.run_stage, stage))
                continue
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
                other = pool.submit(_stage_in_process, self.cfg, beside)
                try:
                    self._done(stage, *_timed(self.run_stage, stage))
                finally:                                # waits for it either way: one writer of the folder
                    if other.exception() is None:
                        self._done(beside, *other.result())
                other.result()                          # its error stops the study as its own would
        return StudySummary(out=str(self.root), stages=self.doc["stages"], seconds=round(time.perf_counter() - t0, 1),
                            report=self.doc.get("report", ""), skipped=skipped)

    def _done(self, stage: str, note: str, seconds: float) -> None:
        state = self.doc["stages"][stage]
        state.update(status="done", seconds=round(seconds, 1) + state.get("seconds", 0.0), note=note)
        self.write()


#: Stages that run beside the one named first, in a process of their own, when the study has ``workers`` ≥ 2:
#: neither reads what the other writes (the MPN and the DPN each read only the dataset), and each is
#: deterministic on its own, so the runs equal the ones made one after the other.
SIDE_BY_SIDE: dict[str, str] = {"train-mpn": "train-dpn"}


def _timed(fn: Callable[[str], str], stage: str) -> tuple[str, float]:
    s0 = time.perf_counter()
    return fn(stage), time.perf_counter() - s0


def _stage_in_process(cfg: StudyConfig, stage: str) -> tuple[str, float]:
    """A stage of a study run in another process (:data:`SIDE_BY_SIDE`); its note and seconds."""
    study = _Study(cfg, None)
    return _timed(study.run_stage, stage)


@logs_summary
def _drive_folder(configs: list[Any]) -> None:
    """The drives of one folder, in order (a folder has one writer at a time)."""
    from pipelines.drive.run import run as run_drive

    for cfg in configs:
        run_drive(cfg)


def _drive_folders(folders: list[list[Any]], processes: int) -> None:
    """Every folder's drives; folders side by side in up to ``processes`` processes (one route batch each: a
    drive of 8 routes keeps one core busy, and the folders are independent)."""
    if processes <= 1 or len(folders) <= 1:
        for configs in folders:
            _drive_folder(configs)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=min(processes, len(folders)), mp_context=mp.get_context("spawn")) as pool:
        for done in [pool.submit(_drive_folder, configs) for configs in folders]:
            done.result()                                  # a drive's error stops the stage, as in one process


def run(cfg: StudyConfig, progress: Progress | None = None) -> StudySummary:
    """Run (or continue) the study in ``cfg.out``.

    Raises:
        ConfigError: bad options, or a study folder that holds a study with other options.
        OutputNotWritableError: ``--out`` holds files of no study; writing failed (disk full: what ingest says).
        RunLockedError: another study writes ``--out``.
        RunFileError: a damaged ``study.json`` or ``grid.json``.
        (any stage's own errors, with the stage left "running" in study.json for a rerun to resume)
    """
    return _Study(cfg, progress).run()
