"""``datakit train-mpn`` and ``datakit train-dpn``: parse, build the stage config, run it (``docs/training.md``).

Under ``torchrun --nproc-per-node N -m pipelines.cli train-… …`` every process runs the same command;
only rank 0 draws the progress bar and prints the summary line.
"""

from __future__ import annotations

import os
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Callable, Mapping

import typer

from datakit.cli.common import run_command
from datakit.cli.configfile import build_config, config_option
from datakit.cli.options import ProgressOpt, out_option, workers_option
from datakit.cli.progress import ProgressBar
from pipelines.cli.options import Device, DeviceOpt, VectorDtype, Which, WhichOpt

__all__ = ["app"]

app = typer.Typer(add_completion=False)


class Optimizer(str, Enum):
    adam = "adam"
    adamw = "adamw"
    sgd = "sgd"


class Schedule(str, Enum):
    constant = "constant"
    cosine = "cosine"
    plateau = "plateau"


class GridBRN(str, Enum):
    train = "train"
    init = "init"
    freeze = "freeze"


class ClassWeights(str, Enum):
    none = "none"
    stats = "stats"


# ---- options every training command shares --------------------------------------------------------

DatasetIn = Annotated[Path, typer.Argument(help="Processed dataset directory (datakit ingest).")]
OutOpt = out_option("Run directory to write (config, metrics, checkpoints).")
SizeOpt = Annotated[int, typer.Option("--size", help="Side the front camera is resized to, px (paper: 256).")]
EpochsOpt = Annotated[int, typer.Option("--epochs", help="Passes over the train split.")]
MaxStepsOpt = Annotated[int, typer.Option("--max-steps", help="Stop after this many steps (0: --epochs decides).")]
BatchOpt = Annotated[int, typer.Option("--batch-size", "-b", help="Windows per step and per process.")]
LrOpt = Annotated[float, typer.Option("--lr", help="Learning rate (peak).")]
OptimOpt = Annotated[Optimizer, typer.Option("--optimizer", help="adam, adamw or sgd (momentum 0.9).")]
DecayOpt = Annotated[float, typer.Option("--weight-decay", help="Weight decay.")]
ScheduleOpt = Annotated[Schedule, typer.Option("--schedule", help="constant, cosine (per step) or plateau.")]
PatienceOpt = Annotated[int, typer.Option("--plateau-patience", help="Validations without improvement before a cut.")]
FactorOpt = Annotated[float, typer.Option("--plateau-factor", help="lr multiplier at a plateau.")]
ClipOpt = Annotated[float, typer.Option("--grad-clip", help="Max gradient L2 norm (0: off).")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Seed of weights, data order and every generator.")]
WorkersOpt = workers_option("Loader worker processes per training process (0: in process).")
ThreadsOpt = Annotated[int, typer.Option("--threads", help="torch intra-op threads (0: torch's default).")]
ValEveryOpt = Annotated[int, typer.Option("--val-every", help="Validate every N steps (0: every epoch).")]
ValSplitOpt = Annotated[str, typer.Option("--val-split", help="Split validated on.")]
LogEveryOpt = Annotated[int, typer.Option("--log-every", help="Steps per metrics.jsonl line.")]
CkptEveryOpt = Annotated[int, typer.Option("--checkpoint-every", help="Steps between checkpoints (0: at validations).")]
KeepOpt = Annotated[int, typer.Option("--keep", help="Newest checkpoints kept (plus the best).")]
EarlyOpt = Annotated[int, typer.Option("--early-stop", help="Stop after N validations without improvement (0: off).")]
MinDeltaOpt = Annotated[float, typer.Option("--min-delta", help="Validation-loss improvement that counts (best, "
                                                                "early stop).")]
CacheDirOpt = Annotated[Path | None, typer.Option("--cache-dir", help="Local mirror of a remote dataset "
                                                                      "(default ~/.cache/datakit).")]
SamplesOpt = Annotated[int, typer.Option("--samples", help="Fixed validation windows drawn in samples/*.png.")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its latest checkpoint.")]
OverwriteRunOpt = Annotated[bool, typer.Option("--overwrite", help="Replace a previous datakit run in --out.")]
TensorBoardOpt = Annotated[bool, typer.Option("--tensorboard",
                                              help="Also write TensorBoard event files beside metrics.jsonl "
                                                   "(pip install 'datakit[tensorboard]').")]


def _train_config(p: Mapping[str, Any]) -> Any:
    """The :class:`TrainConfig` of a training command, field by field from its parsed parameters
    (``ctx.params``: click's values, strings for paths and choices)."""
    from pipelines.train.config import TrainConfig

    return TrainConfig(dataset=p["dataset"], out=p["out"], size=p["size"], epochs=p["epochs"],
                       max_steps=p["max_steps"], batch_size=p["batch_size"], lr=p["lr"], optimizer=p["optimizer"],
                       weight_decay=p["weight_decay"], schedule=p["schedule"],
                       plateau_patience=p["plateau_patience"], plateau_factor=p["plateau_factor"],
                       grad_clip=p["grad_clip"], seed=p["seed"], workers=p["workers"], device=p["device"],
                       threads=p["threads"], val_every=p["val_every"], val_split=p["val_split"],
                       log_every=p["log_every"], checkpoint_every=p["checkpoint_every"], keep=p["keep"],
                       early_stop=p["early_stop"], min_delta=p["min_delta"], cache_dir=p["cache_dir"] or "",
                       resume=p["resume"], overwrite=p["overwrite"])


def _rank() -> int:
    return int(os.environ.get("RANK", "0"))


def _run(ctx: typer.Context, label: str, make: Callable[[], Any], run: Callable[..., Any], progress: bool) -> None:
    cfg = run_command(build_config, ctx, make)
    shown = progress and _rank() == 0
    with ProgressBar(label, "steps", rate_of="samples", rate_unit="samples", enabled=shown, eta=True,
                     formats={"epoch": "d", "loss": ".4g"}, hidden=("samples",), epoch=0, loss=float("nan"),
                     samples=0) as bar:
        def report(step: int, total: int, epoch: int, loss: float, samples: int) -> None:
            bar.update(step, total, epoch=epoch, loss=loss, samples=samples)

        summary = run_command(run, cfg, progress=report if shown else None)
    if _rank() == 0:
        typer.echo(summary.line())


MPNConfigFile = config_option(lift=("train",), aliases={"model.latent_weight": "latent_weight"})
DPNConfigFile = config_option(lift=("train",))
APNConfigFile = config_option(lift=("base", "train"), aliases={
    "brn.frames": "brn_frames", "brn.stem_channels": "brn_stem", "brn.widths": "brn_widths",
    "apn.speed_head": "speed_head", "apn.speed_weight": "speed_weight", "apn.turn_weight": "turn_weight",
    "combos": "combo", "merges": "merge",
    "brn": "grid_brn"})


@app.command("train-mpn")
def train_mpn(
    ctx: typer.Context,
    dataset: DatasetIn,
    out: OutOpt,
    size: SizeOpt = 256,
    history: Annotated[int, typer.Option("--history", help="Input frames T per window (T + 1 are read: each "
                                                           "input's next frame is its target). The authors' "
                                                           "sequences of 4 frames are 3 inputs: --history 3.")] = 4,
    frame_skip: Annotated[int, typer.Option("--frame-skip", help="Logged frames between window frames "
                                                                 "(the authors' code: 4).")] = 1,
    latent_weight: Annotated[float, typer.Option("--latent-weight", help="Weight of the latent-consistency "
                                                                         "term.")] = 0.0,
    residual: Annotated[bool, typer.Option("--residual", help="Decode the change from the last frame (the "
                                                              "prediction starts at copying it).")] = False,
    epochs: EpochsOpt = 100, max_steps: MaxStepsOpt = 0, batch_size: BatchOpt = 64, lr: LrOpt = 1e-3,
    optimizer: OptimOpt = Optimizer.adam, weight_decay: DecayOpt = 0.0, schedule: ScheduleOpt = Schedule.plateau,
    plateau_patience: PatienceOpt = 5, plateau_factor: FactorOpt = 0.95, grad_clip: ClipOpt = 0.0,
    seed: SeedOpt = 1337, workers: WorkersOpt = 2, device: DeviceOpt = Device.auto, threads: ThreadsOpt = 0,
    val_every: ValEveryOpt = 0, val_split: ValSplitOpt = "val", log_every: LogEveryOpt = 10,
    checkpoint_every: CkptEveryOpt = 0, keep: KeepOpt = 3, early_stop: EarlyOpt = 0, min_delta: MinDeltaOpt = 0.0,
    cache_dir: CacheDirOpt = None, samples: SamplesOpt = 4, resume: ResumeOpt = False,
    overwrite: OverwriteRunOpt = False, tensorboard: TensorBoardOpt = False, progress: ProgressOpt = True,
    config: MPNConfigFile = None,
) -> None:
    """Train the MPN (KARNet world model): next gray front frames from T frames and ego states, 1 − MS-SSIM."""

    def make() -> Any:
        from models import MPNConfig
        from models.encoder import EncoderConfig
        from pipelines.train.mpn import TrainMPNConfig

        t = _train_config(ctx.params)
        try:
            model = MPNConfig(encoder=EncoderConfig(image_size=size), latent_weight=latent_weight, residual=residual)
        except ValueError as e:
            from datakit.errors import ConfigError

            raise ConfigError(f"--size {size}: {e}") from e
        return TrainMPNConfig(train=t, history=history, frame_skip=frame_skip, model=model, samples=samples)

    from pipelines.train.mpn import run

    _run(ctx, "train-mpn", make, run, progress)


@app.command("train-dpn")
def train_dpn(
    ctx: typer.Context,
    dataset: DatasetIn,
    out: OutOpt,
    size: SizeOpt = 256,
    heads: Annotated[str, typer.Option("--heads", help="Comma-separated heads to train: seg,lead,light.")]
    = "seg,lead,light",
    seg_weight: Annotated[float, typer.Option("--seg-weight", help="Weight of the segmentation loss.")] = 1.0,
    lead_weight: Annotated[float, typer.Option("--lead-weight", help="Weight of the lead-distance loss.")] = 1.0,
    light_weight: Annotated[float, typer.Option("--light-weight", help="Weight of the traffic-light loss.")] = 1.0,
    class_weights: Annotated[ClassWeights, typer.Option("--class-weights", help="none, or stats: inverse "
                                                        "frequency of lead/light classes (stats.json).")]
    = ClassWeights.none,
    epochs: EpochsOpt = 100, max_steps: MaxStepsOpt = 0, batch_size: BatchOpt = 64, lr: LrOpt = 1e-3,
    optimizer: OptimOpt = Optimizer.adam, weight_decay: DecayOpt = 0.0, schedule: ScheduleOpt = Schedule.plateau,
    plateau_patience: PatienceOpt = 5, plateau_factor: FactorOpt = 0.95, grad_clip: ClipOpt = 0.0,
    seed: SeedOpt = 1337, workers: WorkersOpt = 2, device: DeviceOpt = Device.auto, threads: ThreadsOpt = 0,
    val_every: ValEveryOpt = 0, val_split: ValSplitOpt = "val", log_every: LogEveryOpt = 10,
    checkpoint_every: CkptEveryOpt = 0, keep: KeepOpt = 3, early_stop: EarlyOpt = 0, min_delta: MinDeltaOpt = 0.0,
    cache_dir: CacheDirOpt = None, samples: SamplesOpt = 4, resume: ResumeOpt = False,
    overwrite: OverwriteRunOpt = False, tensorboard: TensorBoardOpt = False, progress: ProgressOpt = True,
    config: DPNConfigFile = None,
) -> None:
    """Train the DPN: segmentation, lead-distance and traffic-light heads on the gray front camera."""

    def make() -> Any:
        from pipelines.train.dpn import TrainDPNConfig

        return TrainDPNConfig(train=_train_config(ctx.params), heads=_names(heads), seg_weight=seg_weight,
                              lead_weight=lead_weight, light_weight=light_weight, class_weights=class_weights.value,
                              samples=samples)

    from pipelines.train.dpn import run

    _run(ctx, "train-dpn", make, run, progress)


# ---- train-apn (and --grid) ----------------------------------------------------------------------------

def _names(text: str | None) -> tuple[str, ...]:
    return tuple(s.strip() for s in (text or "").split(",") if s.strip())


def _ints(text: str, option: str) -> tuple[int, ...]:
    from datakit.errors import ConfigError

    try:
        return tuple(int(s) for s in _names(text))
    except ValueError as e:
        raise ConfigError(f"{option}: expected comma-separated integers, got {text!r}") from e


@app.command("train-apn")
def train_apn(
    ctx: typer.Context,
    dataset: DatasetIn,
    out: OutOpt,
    combo: Annotated[str | None, typer.Option("--combo", help="brn, mpn+brn, dpn+brn or mpn+dpn+brn (with --grid: "
                                                              "a comma-separated list, default all).")] = None,
    merge: Annotated[str | None, typer.Option("--merge", help="conv, convex, stack or attention (with --grid: a "
                                                              "comma-separated list, default all).")] = None,
    mpn: Annotated[Path | None, typer.Option("--mpn", help="The MPN's run (default: the run the MPN cache "
                                                           "records).")] = None,
    dpn: Annotated[Path | None, typer.Option("--dpn", help="The DPN's run (default: the run the DPN cache "
                                                           "records).")] = None,
    mpn_cache: Annotated[Path | None, typer.Option("--mpn-cache", help="MPN cache directory (default: found "
                                                                       "under DATASET/cache).")] = None,
    dpn_cache: Annotated[Path | None, typer.Option("--dpn-cache", help="DPN cache directory (default: found "
                                                                       "under DATASET/cache).")] = None,
    init_brn: Annotated[Path | None, typer.Option("--init-brn", help="Warm-start the BRN from this BRN-only "
                                                                     "train-apn run.")] = None,
    freeze_brn: Annotated[Path | None, typer.Option("--freeze-brn", help="Freeze the BRN of this BRN-only run; "
                                                                         "η from its cache, no image read.")] = None,
    brn_cache: Annotated[Path | None, typer.Option("--brn-cache", help="That BRN's cache directory.")] = None,
    which: WhichOpt = Which.best,
    cache_dtype: Annotated[VectorDtype, typer.Option("--cache-dtype", help="Storage dtype of the caches (part "
                                                                           "of their key).")] = VectorDtype.fp16,
    brn_frames: Annotated[int, typer.Option("--brn-frames", help="Frames the BRN stacks (authors: 1).")] = 1,
    frame_skip: Annotated[int, typer.Option("--frame-skip", help="Logged frames between the BRN's frames "
                                                                 "(0: the MPN's, else 1).")] = 0,
    brn_stem: Annotated[int, typer.Option("--brn-stem", help="BRN stem width (paper: 64).")] = 64,
    brn_widths: Annotated[str, typer.Option("--brn-widths", help="BRN stage widths (paper: "
                                                                 "256,512,1024,2048).")] = "256,512,1024,2048",
    speed_head: Annotated[bool, typer.Option("--speed-head/--no-speed-head", help="Predict a target speed "
                                                                                   "too.")] = True,
    speed_weight: Annotated[float, typer.Option("--speed-weight", help="Weight of the speed L1 term.")] = 0.1,
    turn_weight: Annotated[float, typer.Option("--turn-weight", help="Weight of the waypoint L1 of targets that "
                                                                     "turn (far waypoint ≥ 1.5 m to a side; 1: "
                                                                     "unweighted).")] = 1.0,
    grid: Annotated[bool, typer.Option("--grid", help="Train every combination × merge × seed, each run in "
                                                      "RUN/<combo>-<merge>-s<seed>/; writes RUN/grid.json.")]
    = False,
    seeds: Annotated[str, typer.Option("--seeds", help="With --grid: comma-separated seeds of every cell "
                                                       "(default: --seed).")] = "",
    grid_brn: Annotated[GridBRN, typer.Option("--grid-brn", help="With --grid: the BRN of the MPN/DPN runs: train "
                                                             "(from scratch), init (warm start from the grid's "
                                                             "BRN-only run of the seed) or freeze (that BRN "
                                                             "frozen, η cached: no image read).")] = GridBRN.train,
    size: SizeOpt = 256, epochs: EpochsOpt = 100, max_steps: MaxStepsOpt = 0, batch_size: BatchOpt = 128,
    lr: LrOpt = 1e-4, optimizer: OptimOpt = Optimizer.adam, weight_decay: DecayOpt = 0.0,
    schedule: ScheduleOpt = Schedule.plateau, plateau_patience: PatienceOpt = 5, plateau_factor: FactorOpt = 0.95,
    grad_clip: ClipOpt = 0.0, seed: SeedOpt = 1337, workers: WorkersOpt = 2, device: DeviceOpt = Device.auto,
    threads: ThreadsOpt = 0, val_every: ValEveryOpt = 0, val_split: ValSplitOpt = "val", log_every: LogEveryOpt = 10,
    checkpoint_every: CkptEveryOpt = 0, keep: KeepOpt = 3, early_stop: EarlyOpt = 0, min_delta: MinDeltaOpt = 0.0,
    cache_dir: CacheDirOpt = None, resume: ResumeOpt = False, overwrite: OverwriteRunOpt = False,
    tensorboard: TensorBoardOpt = False, progress: ProgressOpt = True, config: APNConfigFile = None,
) -> None:
    """Train the policy (BRN + merge + APN; MPN/DPN vectors from their caches) — or, with --grid, all of them."""

    def base(combo_name: str, merge_name: str) -> Any:
        from datakit.errors import ConfigError
        from models import BRNConfig
        from pipelines.train.apn import TrainAPNConfig, policy_apn

        try:
            brn = BRNConfig(frames=brn_frames, stem_channels=brn_stem, widths=_ints(brn_widths, "--brn-widths"))
            apn = policy_apn(speed_head=speed_head, speed_input=speed_head, speed_weight=speed_weight,
                             turn_weight=turn_weight)
        except ValueError as e:
            raise ConfigError(f"--brn-*/--speed-weight/--turn-weight: {e}") from e
        default_brn = brn_stem == 64 and brn_widths == "256,512,1024,2048"
        paths = {k: str(v) if v else "" for k, v in dict(mpn=mpn, dpn=dpn, mpn_cache=mpn_cache, dpn_cache=dpn_cache,
                                                          init_brn=init_brn, freeze_brn=freeze_brn,
                                                          brn_cache=brn_cache).items()}
        return TrainAPNConfig(train=_train_config(ctx.params), combo=combo_name, merge=merge_name, which=which.value,
                              cache_dtype=cache_dtype.value, brn_frames=brn_frames, frame_skip=frame_skip,
                              brn=None if default_brn else brn, apn=apn, **paths)

    if not grid:
        from pipelines.train.apn import run

        _run(ctx, "train-apn", lambda: base(combo or "mpn+dpn+brn", merge or "conv"), run, progress)
        return

    def make_grid() -> Any:
        from models import COMBOS, MERGE_KINDS
        from pipelines.train.grid import GridConfig

        combos, merges = _names(combo) or COMBOS, _names(merge) or MERGE_KINDS
        return GridConfig(base=base("mpn+dpn+brn", merges[0]), combos=combos, merges=merges,
                          seeds=_ints(seeds, "--seeds") or (seed,), brn=grid_brn.value)

    cfg = run_command(build_config, ctx, make_grid)
    from pipelines.train.grid import run as run_grid

    shown = progress and _rank() == 0
    with ProgressBar("train-apn grid", "steps", rate_of="samples", rate_unit="samples", enabled=shown,
                     formats={"run": "d", "runs": "d", "loss": ".4g"}, hidden=("samples",), run=0, runs=0,
                     loss=float("nan"), samples=0) as bar:
        def report(run: int, runs: int, name: str, step: int, total: int, epoch: int, loss: float,
                   samples: int) -> None:
            bar.update(step, total, run=run, runs=runs, loss=loss, samples=samples)

        summary = run_command(run_grid, cfg, progress=report if shown else None)
    if _rank() == 0:
        from pipelines.train.grid import format_grid

        typer.echo(format_grid(summary.runs))
        typer.echo(summary.line())
