"""The data commands of the ``datakit`` command line, their shared options and the progress bar."""

from datakit.cli.app import app
from datakit.cli.common import reader_options, run_command, set_verbose
from datakit.cli.progress import ProgressBar

__all__ = ["app", "run_command", "set_verbose", "reader_options", "ProgressBar"]
