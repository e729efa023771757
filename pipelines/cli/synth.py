"""``datakit synth``: the synthetic town's rollouts, driven by its autopilot or — on-policy data — by a trained policy.

It lives beside the model commands because ``--driver RUN`` runs a trained policy (the drive stack); without it
the command needs nothing above the data layer.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from datakit.cli.common import run_command
from datakit.cli.options import OverwriteOpt, ProgressOpt, out_option, workers_option
from datakit.cli.progress import ProgressBar
from pipelines.cli.drive import Hold

__all__ = ["app"]

app = typer.Typer(add_completion=False)

SynthOut = out_option("Folder to write episode folders into.")
EpisodeWorkers = workers_option("Processes over episodes.", low=1)


class ImageFormat(str, Enum):
    jpg = "jpg"
    png = "png"


@app.command("synth")
def synth(
    out: SynthOut,
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 4,
    frames: Annotated[int, typer.Option(help="Frames per episode.")] = 100,
    size: Annotated[int, typer.Option(help="Camera image width = height, px.")] = 256,
    seed: Annotated[int, typer.Option(help="Seed (≥ 0); same arguments give byte-identical files.")] = 0,
    fps: Annotated[float, typer.Option(help="Frames per second of the log.")] = 10.0,
    towns: Annotated[int, typer.Option(help="Distinct town layouts; episode e uses layout e % towns.")] = 2,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality 1..100 of the rgb cameras.")] = 90,
    image_format: Annotated[ImageFormat, typer.Option("--format", help="Encoding of the rgb cameras.")]
    = ImageFormat.jpg,
    steer_noise: Annotated[float, typer.Option(
        help="Steering perturbations per second (recovery data; the logged control stays the autopilot's).")] = 0.0,
    turn_bias: Annotated[float, typer.Option(
        help="In [0, 1): routes go straight at a junction with weight 1 − bias (more turns in the data).")] = 0.0,
    vehicles: Annotated[int, typer.Option(help="Other vehicles around the ego (more traffic, more stops).")] = 6,
    pedestrians: Annotated[int, typer.Option(help="Pedestrians on the sidewalks.")] = 80,
    lead_start: Annotated[float, typer.Option(help="In [0, 1]: share of episodes that start behind a slower vehicle "
                                                   "6-30 m ahead in the ego lane (lead-distance labels).")] = 0.0,
    bend_start: Annotated[float, typer.Option(help="In [0, 1]: share of episodes whose route starts on a road into a "
                                                   "bend (a corner without a junction).")] = 0.0,
    driver: Annotated[Optional[Path], typer.Option(
        "--driver", help="On-policy data (DAgger): this train-apn run drives, the autopilot labels every frame and "
                         "takes over when the car leaves its lane.")] = None,
    dagger_round: Annotated[int, typer.Option("--round", help="With --driver: the round (≥ 1), part of the episode "
                                                              "ids synth_s{seed}_r{round}_e{NNNN}.")] = 1,
    takeover_m: Annotated[float, typer.Option(help="With --driver: m off the lane centre at which the autopilot "
                                                   "takes over.")] = 0.8,
    takeover_s: Annotated[float, typer.Option(help="With --driver: s the autopilot drives once it took over.")] = 1.0,
    driver_speed: Annotated[float, typer.Option(help="With --driver: the policy's fixed speed, m/s (the evaluation "
                                                     "protocol, 10 km/h); 0: its speed head.")] = 10.0 / 3.6,
    hold: Annotated[Hold, typer.Option("--hold", help="With --driver: what the policy's PID aims at (as drive "
                                                      "--hold).")] = Hold.all,
    workers: EpisodeWorkers = 1,
    overwrite: OverwriteOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Drive the autopilot (or, with --driver, a trained policy) through the synthetic town; write native rollouts."""
    from datakit.synth import SynthConfig, synthesize

    cfg = run_command(lambda: SynthConfig(
        out=out, episodes=episodes, frames=frames, size=size, seed=seed, fps=fps, towns=towns,
        jpeg_quality=jpeg_quality, image_format=image_format.value, steer_noise=steer_noise,
        turn_bias=turn_bias, vehicles=vehicles, pedestrians=pedestrians, lead_start=lead_start, bend_start=bend_start,
        workers=workers, overwrite=overwrite,
        driver=str(driver) if driver else "", dagger_round=dagger_round if driver else 0, takeover_m=takeover_m,
        takeover_s=takeover_s, driver_speed=driver_speed, driver_hold=hold.value))
    factory = None
    if driver:
        from pipelines.drive.collect import PolicyDriverFactory

        factory = run_command(PolicyDriverFactory.for_config, cfg)
    with ProgressBar("synth", "frames", enabled=progress) as bar:
        bar.update(completed=0, total=cfg.episodes * cfg.frames)
        summary = run_command(synthesize, cfg, progress=bar.advance, driver=factory)
    typer.echo(summary.line())
