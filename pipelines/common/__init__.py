"""What every stage of ``pipelines`` shares: the batch → network contract, devices, DDP, run directories,
checkpoints, figures and the search for directories holding a file."""

from pipelines.common.checkpoint import (CHECKPOINT_FORMAT, META_FILE, MODEL_FILE, TRAINER_FILE, load_model_state,
                                         load_network, load_payload, prune_checkpoints, read_meta, read_pointer,
                                         save_checkpoint, tensor_digest, write_pointer)
from pipelines.common.curves import draw_curves, draw_grid
from pipelines.common.device import DEVICES, autocast, resolve_device, seed_everything, set_threads
from pipelines.common.distributed import DistContext, GlobalBatchNorm, init_distributed, unwrap, wrap_model
from pipelines.common.rundir import RUN_FORMAT, MetricsLog, RunDir, prepare_run_dir, read_metrics

__all__ = ["CHECKPOINT_FORMAT", "META_FILE", "MODEL_FILE", "TRAINER_FILE", "load_model_state", "load_network",
           "load_payload", "prune_checkpoints", "read_meta", "read_pointer", "save_checkpoint", "tensor_digest",
           "write_pointer", "draw_curves", "draw_grid", "DEVICES", "autocast", "resolve_device", "seed_everything",
           "set_threads", "DistContext", "GlobalBatchNorm", "init_distributed", "unwrap", "wrap_model",
           "RUN_FORMAT", "MetricsLog", "RunDir", "prepare_run_dir", "read_metrics"]
