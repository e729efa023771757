"""Training stages on one core: the shared options (TrainConfig), the loop (Stage, train), MPN and DPN.

``docs/training.md``: commands, the run directory, checkpoints, exact resume, DDP, the Stage interface.
"""

from pipelines.train.config import MUTABLE, OPTIMIZERS, SCHEDULES, TrainConfig
from pipelines.train.core import Stage, TrainSummary, train
from pipelines.train.dpn import DPNStage, TrainDPNConfig
from pipelines.train.mpn import MPNStage, TrainMPNConfig

__all__ = ["TrainConfig", "MUTABLE", "OPTIMIZERS", "SCHEDULES", "Stage", "TrainSummary", "train", "TrainMPNConfig",
           "MPNStage", "TrainDPNConfig", "DPNStage"]
