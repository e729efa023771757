"""What every stage of ``pipelines`` shares: the batch → network contract, devices, DDP, run directories,
checkpoints, figures, open-loop waypoint metrics and the search for directories holding a file.

The names are re-exported lazily (PEP 562): importing ``pipelines.common.rundir`` or ``finddirs`` — what the
torch-free ``datakit report`` needs — must not import torch through this package.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "checkpoint": ("CHECKPOINT_FORMAT", "META_FILE", "MODEL_FILE", "TRAINER_FILE", "load_model_state", "load_network",
                   "load_payload", "prune_checkpoints", "read_meta", "read_pointer", "save_checkpoint",
                   "tensor_digest", "write_pointer"),
    "curves": ("draw_curves", "draw_grid"),
    "device": ("DEVICES", "autocast", "resolve_device", "seed_everything", "set_threads"),
    "distributed": ("DistContext", "GlobalBatchNorm", "init_distributed", "unwrap", "wrap_model"),
    "rundir": ("RUN_FORMAT", "MetricsLog", "RunDir", "prepare_run_dir", "read_metrics"),
    "finddirs": ("find_dirs_with",),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str) -> Any:
    if name in _MODULE_OF:
        return getattr(importlib.import_module(f"pipelines.common.{_MODULE_OF[name]}"), name)
    raise AttributeError(f"module 'pipelines.common' has no attribute {name!r}")
