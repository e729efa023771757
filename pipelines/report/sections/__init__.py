"""The report's sections, in page order: one module each, one line each in :data:`SECTIONS`.

To add a section, write ``pipelines/report/sections/<name>.py`` defining ``SECTION = Section(...)``
(``docs/report.md`` § Adding a section) and insert it below where it belongs on the page.
"""

from pipelines.report.section import Section
from pipelines.report.sections import ablation, closed_loop, dataset, grid, provenance, training

__all__ = ["SECTIONS"]

SECTIONS: tuple[Section, ...] = (
    dataset.SECTION,          # counts, class balance, quarantine, sample frames (index.json)
    training.SECTION,         # every run, its final/best validation and curves (config.json + summary.json)
    grid.SECTION,             # the headline table, combination × merge over routes × seeds (study results.json)
    closed_loop.SECTION,      # results per policy, every run (route.json + events.jsonl)
    ablation.SECTION,         # Table V and the along-path plots (ablation-<split>.json)
    provenance.SECTION,       # versions, config hashes, seeds, cache keys, penalty table (always)
)
