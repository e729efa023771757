"""``datakit drive RUN``: closed-loop evaluation of a trained policy and the baselines (``docs/evaluation.md``)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from datakit.cli.common import run_command
from datakit.cli.configfile import build_config, config_option
from datakit.cli.options import OverwriteOpt, ProgressOpt, workers_option
from datakit.cli.progress import ProgressBar
from pipelines.cli.options import Device, DeviceOpt, Which, WhichOpt

__all__ = ["app"]

app = typer.Typer(add_completion=False)


class Precision(str, Enum):
    fp32 = "fp32"
    fp64 = "fp64"


class VideoFormat(str, Enum):
    mp4 = "mp4"
    gif = "gif"


class Hold(str, Enum):
    all = "all"
    far = "far"
    none = "none"


DriveConfigFile = config_option(aliases={"route_length_m": "route_length", "checkpoint": "which"})
DriveWorkers = workers_option("Worker processes, each stepping --batch routes.", low=1)


@app.command("drive")
def drive(
    ctx: typer.Context,
    run: Annotated[Path, typer.Argument(help="The policy's run directory (datakit train-apn --out RUN).")],
    routes: Annotated[int, typer.Option("--routes", help="Routes of the evaluation set (paper: 15).")] = 15,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the evaluation set (routes, traffic, noise).")] = 0,
    town: Annotated[str, typer.Option("--town", help="eval (the held-out SynthTownEval) or SynthTownNN.")] = "eval",
    weather: Annotated[str, typer.Option("--weather", help="Weather preset (default: the held-out "
                                                           "WetCloudySunset).")] = "",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output folder (default "
                                                                    "RUN/drive-<town>-s<seed>).")] = None,
    route_length: Annotated[float, typer.Option("--route-length", help="m of route, at least.")] = 650.0,
    vehicles: Annotated[int, typer.Option("--vehicles", help="Vehicles around the ego.")] = 20,
    pedestrians: Annotated[int, typer.Option("--pedestrians", help="Pedestrians at the route.")] = 20,
    target_speed: Annotated[Optional[float], typer.Option(
        "--target-speed", help="Fixed speed in m/s (the authors' code: 2.78 = 10 km/h); default: the APN's speed "
                               "head.")] = None,
    max_speed: Annotated[float, typer.Option("--max-speed", help="Clamp of the speed head, m/s.")] = 10.0,
    hold: Annotated[Hold, typer.Option("--hold", help="What the PID aims at: all (the predicted waypoints held in "
                                       "the world until passed, the authors'), far (the far one only), none "
                                       "(this step's prediction).")] = Hold.all,
    jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", help="JPEG quality of the camera (as logged).")]
    = 90,
    precision: Annotated[Precision, typer.Option("--precision", help="fp32, or fp64: results independent of "
                                                 "--batch (slower).")] = Precision.fp32,
    which: WhichOpt = Which.best,
    device: DeviceOpt = Device.auto,
    dataset: Annotated[Optional[Path], typer.Option("--dataset", help="The training dataset, if it moved.")] = None,
    name: Annotated[str, typer.Option("--name", help="The policy's name in the logs (default: RUN's name).")] = "",
    fps: Annotated[float, typer.Option("--fps", help="Simulation steps per s (0: the training data's).")] = 0.0,
    max_frames: Annotated[int, typer.Option("--max-frames", help="Steps per route at most (0: the route's time "
                                                                 "budget).")] = 0,
    stop_on_terminal: Annotated[bool, typer.Option(help="End a route at its first off-road or vehicle/static "
                                                        "collision (the paper).")] = True,
    end_on_route_deviation: Annotated[bool, typer.Option(help="End a route when the ego leaves it (the "
                                                              "leaderboard).")] = True,
    workers: DriveWorkers = 1,
    batch: Annotated[int, typer.Option("--batch", "-k", help="Routes per worker stepping together.")] = 8,
    record: Annotated[bool, typer.Option("--record", help="Write front.mp4 and topdown.png per route.")] = False,
    record_format: Annotated[VideoFormat, typer.Option("--record-format", help="mp4 or gif.")] = VideoFormat.mp4,
    baselines: Annotated[bool, typer.Option(help="Also drive the autopilot and straight baselines.")] = True,
    n_boot: Annotated[int, typer.Option("--n-boot", help="Bootstrap resamples of the results.")] = 2000,
    overwrite: OverwriteOpt = False,
    progress: ProgressOpt = True,
    config: DriveConfigFile = None,
) -> None:
    """Drive the trained policy (and the autopilot and straight baselines) on the held-out routes; score them."""
    from pipelines.drive.run import DriveConfig, run as drive_run
    from pipelines.scoring.metrics import print_table

    cfg = run_command(build_config, ctx, lambda: DriveConfig(
        run=str(run), out=str(out) if out else "", routes=routes, seed=seed, town=town, weather=weather,
        route_length_m=route_length, vehicles=vehicles, pedestrians=pedestrians, target_speed=target_speed,
        max_speed=max_speed, hold=hold.value, jpeg_quality=jpeg_quality, precision=precision.value,
        checkpoint=which.value, device=device.value,
        dataset=str(dataset) if dataset else "", name=name, fps=fps, max_frames=max_frames,
        stop_on_terminal=stop_on_terminal, end_on_route_deviation=end_on_route_deviation, workers=workers,
        batch=batch, record=record, record_format=record_format.value, baselines=baselines, n_boot=n_boot,
        overwrite=overwrite))
    with ProgressBar("drive", "routes", rate_of="steps", rate_unit="steps", enabled=progress, eta=True,
                     formats={"policy": ""}, hidden=("steps",), policy="", steps=0) as bar:
        def report(done: int, total: int, steps: int, policy: str) -> None:
            bar.update(done, total, steps=steps, policy=policy)

        summary = run_command(drive_run, cfg, progress=report if progress else None)
    print_table(summary.table)
    typer.echo(summary.line())


@app.command("serve-policy")
def serve_policy(
    run: Annotated[Path, typer.Argument(help="The policy's run directory (datakit train-apn --out RUN).")],
    port: Annotated[int, typer.Option("--port", "-p", help="TCP port on 127.0.0.1 (loopback only).")] = 5555,
    checkpoint: Annotated[Which, typer.Option("--checkpoint", help="best or latest checkpoint.")] = Which.best,
    dataset: Annotated[Optional[Path], typer.Option("--dataset", help="The training dataset, if it moved (only "
                                                                      "for runs that record no inputs).")] = None,
    connections: Annotated[int, typer.Option("--connections", help="Serve this many leaderboard connections, "
                                                                   "then exit (0: until Ctrl-C).")] = 0,
) -> None:
    """Serve the policy's CARLA agent on 127.0.0.1:PORT for pipelines/drive/thin_agent.py (docs/carla.md)."""
    from pipelines.drive.server import ServeConfig, serve

    cfg = run_command(lambda: ServeConfig(run=str(run), port=port, checkpoint=checkpoint.value,
                                          dataset=str(dataset) if dataset else "", connections=connections))
    served = run_command(serve, cfg, ready=lambda p: typer.echo(f"serving {run} on 127.0.0.1:{p} (Ctrl-C stops)",
                                                               err=True))
    typer.echo(f"serve-policy: {served} connection(s) served")
