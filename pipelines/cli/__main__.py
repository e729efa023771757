"""``python -m pipelines.cli`` runs the ``datakit`` command."""

from pipelines.cli import main

main()
