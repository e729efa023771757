"""Training stages on one core: the shared options (TrainConfig), the loop (Stage, train), MPN, DPN, the policy
(train-apn) and its grids.

``docs/training.md``: commands, the run directory, checkpoints, exact resume, DDP, the Stage interface.
"""

from pipelines.train.apn import APNStage, TrainAPNConfig
from pipelines.train.config import MUTABLE, OPTIMIZERS, SCHEDULES, TrainConfig
from pipelines.train.dpn import DPNStage, TrainDPNConfig
from pipelines.train.grid import GridConfig, GridSummary
from pipelines.train.loop import Stage, TrainSummary, train
from pipelines.train.mpn import MPNStage, TrainMPNConfig

__all__ = ["TrainConfig", "MUTABLE", "OPTIMIZERS", "SCHEDULES", "Stage", "TrainSummary", "train", "TrainMPNConfig",
           "MPNStage", "TrainDPNConfig", "DPNStage", "TrainAPNConfig", "APNStage", "GridConfig", "GridSummary"]
