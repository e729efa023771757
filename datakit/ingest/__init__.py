"""Raw logs → a verified dataset: validation, quarantine, derived targets, the EKF ego state, the ingest run."""

from datakit.ingest.config import IngestConfig, parse_bytes
from datakit.ingest.episode import EpisodeResult, process_episode
from datakit.ingest.inspect import InspectConfig, InspectReport, inspect_raw
from datakit.ingest.run import IngestSummary, ingest
from datakit.ingest.targets import TargetsConfig
from datakit.ingest.validation import ValidationConfig

__all__ = ["IngestConfig", "IngestSummary", "EpisodeResult", "TargetsConfig", "ValidationConfig",
           "InspectConfig", "InspectReport", "ingest", "inspect_raw", "parse_bytes", "process_episode"]
