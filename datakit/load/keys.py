"""The batch contract: the names of every entry of a loader batch, their dtypes and the fill of absent values.

Data stages and networks meet here: the training adapters in ``pipelines/`` read batches only by
these names.

Batch keys (``B`` windows, ``L = history + future`` frames per window, oldest first)::

    key                  list[str] (B,)   sample key of each window's current frame (index history-1)
    index                int64 (B,)       window id (0 … N-1 over the split, ``datakit.load.windows``)
    frame                int64 (B, L)     frame numbers
    rgb_front …          uint8 (B, L, C, H, W), float32 when preprocess has mean/std
    seg_front            uint8 (B, L, H, W) CARLA tags
    measurement.<path>   float32 (B, L, D) numeric leaves of the measurement record; NaN if absent
    targets.<name>       (B, L, ...) derived targets; absent class labels are IGNORE_INDEX
    <side name>          (B, L, D) vectors from a SideData store, by sample key
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datakit.schema import T

__all__ = ["KEY", "INDEX", "FRAME", "MEASUREMENT_PREFIX", "TARGET_PREFIX", "IGNORE_INDEX", "TARGETS",
           "LIST_TARGETS", "BRANCH_TARGETS", "N_BRANCHES", "SKIPPED", "SLOT", "ROWS_N"]

KEY, INDEX, FRAME = "key", "index", "frame"     # batch keys of the window bookkeeping
MEASUREMENT_PREFIX = "measurement."             # batch key of a measurement field: "measurement.speed"
TARGET_PREFIX = "targets."                      # batch key of a target: "targets.waypoints"
IGNORE_INDEX = -100                             # absent class label (torch cross_entropy's default)
# Derived targets the loader can batch: name → (dtype, fill when absent).
TARGETS: dict[str, tuple[Any, Any]] = {
    T.WAYPOINTS: (np.float32, np.nan), T.WAYPOINTS_VALID: (np.bool_, False),
    T.LEAD_CLASS: (np.int64, IGNORE_INDEX), T.LIGHT: (np.int64, IGNORE_INDEX),
    T.BRANCH: (np.int64, IGNORE_INDEX), T.EGO_STATE: (np.float32, np.nan), T.SPEED: (np.float32, np.nan),
    T.SPEED_AHEAD: (np.float32, np.nan),
    T.BRANCH_WAYPOINTS: (np.float32, np.nan), T.BRANCH_WAYPOINTS_VALID: (np.bool_, False),
}
LIST_TARGETS = (T.WAYPOINTS, T.WAYPOINTS_VALID, T.EGO_STATE, T.BRANCH_WAYPOINTS,
                T.BRANCH_WAYPOINTS_VALID)   # sized from the first sample
#: List targets a frame may lack (a frame without a logged route): sized from another target, N_BRANCHES ×.
BRANCH_TARGETS: dict[str, str] = {T.BRANCH_WAYPOINTS: T.WAYPOINTS, T.BRANCH_WAYPOINTS_VALID: T.WAYPOINTS_VALID}
N_BRANCHES = 4
SKIPPED = "__skipped__"              # batch entry carrying skipped samples from a worker to the main process
SLOT, ROWS_N = "__slot__", "__n__"   # batch entries naming the pool slot of a worker's batch
