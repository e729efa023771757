"""Reading a processed dataset for training: the batch contract, windows, epoch order, preprocessing, the Loader."""

from datakit.load.config import LoaderConfig
from datakit.load.keys import FRAME, IGNORE_INDEX, INDEX, KEY, MEASUREMENT_PREFIX, TARGET_PREFIX, TARGETS
from datakit.load.loader import Loader
from datakit.load.preprocess import Preprocess
from datakit.load.side import ArraySideData, SideData

__all__ = ["LoaderConfig", "Loader", "Preprocess", "SideData", "ArraySideData",
           "KEY", "INDEX", "FRAME", "MEASUREMENT_PREFIX", "TARGET_PREFIX", "IGNORE_INDEX", "TARGETS"]
