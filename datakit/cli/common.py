"""What every command shares: the error boundary, the ``--verbose`` state, the library's log on stderr.

A command parses its options, builds the stage's config and calls one library function inside
:func:`run_command`: a user error (:class:`~datakit.errors.DatakitError`) becomes one line on stderr and
exit code 1 (:data:`~datakit.cli.options.EXIT_INPUT`); any other exception is a bug in datakit and also
becomes one line (what failed, and how to report it) with exit code 70
(:data:`~datakit.cli.options.EXIT_BUG`); ``--verbose`` adds the traceback to either. The library logs
warnings (and, at INFO, each stage's summary line) through :mod:`logging` under the ``datakit``,
``pipelines`` and ``models`` loggers; a command shows the warnings on stderr as ``warning: …`` lines
(:func:`log_to_stderr`), a notebook user turns them up with ``logging.basicConfig(level=logging.INFO)``.
"""

from __future__ import annotations

import logging
import traceback
from typing import Annotated, Any, Callable, TypeVar

import typer

from datakit.cli.options import EXIT_BUG, EXIT_INPUT
from datakit.errors import DatakitError

__all__ = ["run_command", "set_verbose", "log_to_stderr", "reader_options", "LOGGERS", "FormatOpt", "RotateOpt",
           "JumpOpt", "ConventionOpt", "XYFrameOpt", "FrameDtOpt", "CameraPresetOpt", "CameraOpt"]

_STATE = {"verbose": False}
R = TypeVar("R")
LOGGERS = ("datakit", "pipelines", "models")     # the library's loggers (each module's logging.getLogger(__name__))

# Raw-reader flags shared by `inspect` and `ingest`; each applies to one format.
FormatOpt = Annotated[str, typer.Option("--format", help="Raw layout: auto, native, collector or transfuser.")]
RotateOpt = Annotated[int | None, typer.Option(help="collector: deg CCW to undo a rolled camera (0/90/180/270).")]
JumpOpt = Annotated[float | None, typer.Option(help="collector: location jump (m) that starts an episode (20).")]
ConventionOpt = Annotated[str | None, typer.Option(help="collector: command convention auto, roadoption or carla08.")]
XYFrameOpt = Annotated[str | None, typer.Option(help="transfuser: gps (x north, y east) or carla.")]
FrameDtOpt = Annotated[float | None, typer.Option(help="transfuser: s between saved frames (0.5).")]
CameraPresetOpt = Annotated[str | None, typer.Option(
    "--camera-preset", help="The producer's camera mounts: lbc-2020, transfuser-2021, transfuser-2022 (transfuser "
                            "logs) or collector (the paper's collector); without it mounts are nominal.")]
CameraOpt = Annotated[list[str] | None, typer.Option(
    "--camera", help="A camera mount NAME:x,y,z,roll,pitch,yaw,fov (m, deg) in CARLA's vehicle frame, as the "
                     "agent's sensors() declares it; wins over the preset. Repeatable.")]


class _Lines(logging.Handler):
    """A library log record as one ``warning: …`` (or ``info: …``) line on the current stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            typer.echo(f"{record.levelname.lower()}: {record.getMessage()}", err=True)
        except Exception:  # a log line must never end a command
            self.handleError(record)


_HANDLER = _Lines()


def log_to_stderr(verbose: bool = False) -> None:
    """Show the library's warnings (with ``verbose``, its INFO lines too) on stderr, once per process."""
    for name in LOGGERS:
        log = logging.getLogger(name)
        if _HANDLER not in log.handlers:
            log.addHandler(_HANDLER)
        log.setLevel(logging.INFO if verbose else logging.WARNING)


def set_verbose(verbose: bool) -> None:
    """Show tracebacks with errors and the library's INFO log lines (the root ``--verbose`` flag)."""
    _STATE["verbose"] = verbose
    log_to_stderr(verbose)


def run_command(fn: Callable[..., R], *args: Any, **kwargs: Any) -> R:
    """Call a library function; turn any failure into one line on stderr and a non-zero exit.

    A :class:`~datakit.errors.DatakitError` is the user's to fix and is printed as it is (exit 1); any
    other exception is a datakit bug, printed with its type and a request to report it (exit 70).
    ``--verbose`` adds the traceback.
    """
    try:
        return fn(*args, **kwargs)
    except DatakitError as e:
        if _STATE["verbose"]:
            traceback.print_exc()
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(code=EXIT_INPUT) from e
    except Exception as e:  # the boundary: never a bare traceback on a user's terminal
        if _STATE["verbose"]:
            traceback.print_exc()
        what = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        typer.echo(f"error: unexpected {type(e).__name__}{': ' + what if what else ''} — this is a datakit bug; "
                   f"please report it with the output of the same command run with `datakit -v`", err=True)
        raise typer.Exit(code=EXIT_BUG) from e


def reader_options(rotate_images: int | None = None, jump_m: float | None = None,
                   command_convention: str | None = None, xy_frame: str | None = None,
                   frame_dt: float | None = None, camera_preset: str | None = None,
                   cameras: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Raw-reader options by format from the CLI flags that were given (shared by inspect and ingest).

    ``--camera-preset NAME`` goes to the reader of its producer's format, and so do the ``--camera``
    overrides (``NAME:x,y,z,roll,pitch,yaw,fov``); without a preset they apply to whichever format is read.
    """
    from datakit.formats.cameras import PRESETS, check_camera_options, parse_camera
    from datakit.formats.detect import ANY_FORMAT

    collector = {k: v for k, v in (("rotate_images", rotate_images), ("jump_m", jump_m),
                                   ("command_convention", command_convention)) if v is not None}
    transfuser = {k: v for k, v in (("xy_frame", xy_frame), ("dt", frame_dt)) if v is not None}
    by_format = {"collector": collector, "transfuser": transfuser, ANY_FORMAT: {}}
    overrides = {}
    for text in cameras or []:
        name, cam = parse_camera(text)
        overrides[name] = [cam.x, cam.y, cam.z, cam.roll, cam.pitch, cam.yaw, cam.fov]
    target = ANY_FORMAT
    if camera_preset:
        if camera_preset not in PRESETS:
            check_camera_options(camera_preset, {}, "")              # raises, naming the presets
        target = PRESETS[camera_preset].format
        by_format[target]["camera_preset"] = camera_preset
    if overrides:
        by_format[target]["cameras"] = overrides
    return {name: opts for name, opts in by_format.items() if opts}
