"""The whole study in one command: presets, the resumable stage sequence, the headline results table."""

from pipelines.study.presets import PRESETS, Preset, preset
from pipelines.study.runner import STAGES, StudyConfig, StudySummary, run

__all__ = ["PRESETS", "Preset", "preset", "STAGES", "StudyConfig", "StudySummary", "run"]
