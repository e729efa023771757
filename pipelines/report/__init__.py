"""``datakit report``: one static, self-contained HTML page of a dataset, a run, an evaluation or a study.

The page is assembled from sections (``pipelines.report.sections.SECTIONS``); each finds its inputs under
DIR and renders a fragment with the helpers of :mod:`pipelines.report.html` (tables, escaped text, embedded
JSON) and :mod:`pipelines.report.figures` (inline PNG). ``docs/report.md`` describes the page and how to add
a section.
"""

from pipelines.report.config import ReportConfig
from pipelines.report.html import external_references
from pipelines.report.run import ReportSummary, detect_sections, render_report, run
from pipelines.report.section import Fragment, Section, find_dirs_with
from pipelines.report.sections import SECTIONS

__all__ = ["ReportConfig", "ReportSummary", "Fragment", "Section", "SECTIONS", "detect_sections", "render_report",
           "run", "external_references", "find_dirs_with"]
