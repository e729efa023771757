"""The report's sections, in page order: one module each, one line each in :data:`SECTIONS`.

To add a section, write ``pipelines/report/sections/<name>.py`` defining ``SECTION = Section(...)``
(``docs/report.md`` § Adding a section) and insert it below where it belongs on the page.
"""

from pipelines.report.section import Section
from pipelines.report.sections import closed_loop, dataset, provenance

__all__ = ["SECTIONS"]

SECTIONS: tuple[Section, ...] = (
    dataset.SECTION,          # counts, class balance, quarantine, sample frames (index.json)
    # training curves of every run: with the training stage (metrics.jsonl)
    # the grid table, combination × merge: with the study
    closed_loop.SECTION,      # results per policy, every run (route.json + events.jsonl)
    # ablation table and plots: with the ablation stage
    provenance.SECTION,       # versions, config hashes, seeds, cache keys, penalty table (always)
)
