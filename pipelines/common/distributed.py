"""The process group of a training run: who am I (rank, world size), DDP wrapping, synced batch norm, reductions.

One mechanism for every launcher: ``torchrun`` (or ``python -m torch.distributed.run``) sets
``RANK``/``WORLD_SIZE``/``LOCAL_RANK``/``MASTER_ADDR``/``MASTER_PORT`` and :func:`init_distributed`
joins that group (NCCL on CUDA, gloo on the CPU); a caller that already initialised
``torch.distributed`` (a test spawning gloo processes) is used as it is. Without either, the run is
one process and everything here is a no-op.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.distributed as dist
from torch import nn

from datakit import errors
from datakit.errors import DatakitError

__all__ = ["DistContext", "init_distributed", "shutdown", "wrap_model", "unwrap", "all_gather_objects",
           "all_reduce_sum", "broadcast_object", "barrier", "run_on_main", "GlobalBatchNorm", "convert_batchnorm"]


@dataclass(frozen=True)
class DistContext:
    """This process's place in the run."""

    rank: int = 0              # 0 … world_size − 1; rank 0 writes metrics, checkpoints and curves
    world_size: int = 1        # processes training together (each with its own batches)
    local_rank: int = 0        # index of this process on its machine (its GPU)
    owned: bool = False        # the group was created here (and is destroyed by `shutdown`)

    @property
    def main(self) -> bool:
        """True on the process that writes (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "auto") -> DistContext:
    """Join the process group the launcher describes (environment of torchrun), or run as one process.

    Args:
        device: the ``--device`` choice; ``cpu`` selects gloo even where a GPU exists.
    """
    if dist.is_available() and dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    cuda = device != "cpu" and torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), owned=True)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group if :func:`init_distributed` created it."""
    if ctx.owned and dist.is_initialized():
        dist.destroy_process_group()


# ---- the model ------------------------------------------------------------------------------------

def _sum_over_ranks(t: torch.Tensor) -> torch.Tensor:
    t = t.contiguous()
    dist.all_reduce(t)
    return t


class _GlobalBatchNormFn(torch.autograd.Function):
    """Batch norm of the global batch: statistics summed over ranks, gradients as for one batch of N·B.

    Forward: the global mean (one sum over ranks), then the global variance about it (a second one:
    two passes keep the digits that E[x²] − E[x]² loses), then the fused ``F.batch_norm`` kernel with
    those statistics. Backward (as torch's ``SyncBatchNorm``): Σ dy and Σ dy·x̂ summed over ranks (one
    collective), dx = w·invstd·(dy − mean(dy) − x̂·mean(dy·x̂)); dw, db stay local (DDP averages them).
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor | None, bias: torch.Tensor | None,
                eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # type: ignore[override]
        c = x.shape[1]
        dims = [0, *range(2, x.dim())]
        view = (1, c, *([1] * (x.dim() - 2)))                      # (1, C, 1, ...) broadcasts over N, spatial
        first = _sum_over_ranks(torch.cat([x.sum(dims), x.new_full((1,), x.numel() // c)]))   # (C + 1,)
        count = first[-1]
        mean = first[:c] / count
        xc = x - mean.view(view)
        var = _sum_over_ranks((xc * xc).sum(dims)) / count           # biased, as batch norm normalises with
        invstd = torch.rsqrt(var + eps)
        y = xc.mul_(invstd.view(view))                               # x̂, in place of xc
        ctx.save_for_backward(y, invstd, weight)
        ctx.mark_non_differentiable(mean, var, count)
        ctx.count, ctx.has_weight, ctx.has_bias = count, weight is not None, bias is not None
        if weight is not None:
            y = y * weight.view(view)
        if bias is not None:
            y = y + bias.view(view)
        return y, mean, var, count

    @staticmethod
    def backward(ctx: Any, gy: torch.Tensor, *_: Any) -> tuple[Any, ...]:  # type: ignore[override]
        xhat, invstd, weight = ctx.saved_tensors
        c = gy.shape[1]
        dims = [0, *range(2, gy.dim())]
        view = (1, c, *([1] * (gy.dim() - 2)))
        sum_g, sum_gx = gy.sum(dims), (gy * xhat).sum(dims)         # this rank's Σ dy, Σ dy·x̂
        both = _sum_over_ranks(torch.cat([sum_g, sum_gx]))
        scale = invstd if weight is None else invstd * weight
        dx = (gy - (both[:c] / ctx.count).view(view) - xhat * (both[c:] / ctx.count).view(view)) * scale.view(view)
        return dx, (sum_gx if ctx.has_weight else None), (sum_g if ctx.has_bias else None), None


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm whose training statistics are those of the whole global batch (all ranks), on any device.

    torch's ``SyncBatchNorm`` runs on GPUs only (its kernels have no CPU version); this one is the same
    computation with ``all_reduce`` (gloo or NCCL): B per rank × N ranks normalise like one batch of N·B,
    with the global variance computed about the global mean (:class:`_GlobalBatchNormFn`). Parameters and
    buffers have the names of ``nn.BatchNorm*d``: state dicts load into either.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"GlobalBatchNorm: expected an input (N, C, ...), got {input.dim()}-D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input_dim(x)
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        y, mean, var, count = _GlobalBatchNormFn.apply(x, self.weight, self.bias, self.eps)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean, alpha=m)
                self.running_var.mul_(1 - m).add_(var * (count / (count - 1).clamp(min=1)), alpha=m)
        return y


def convert_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    """Every ``BatchNorm*d`` → torch's ``SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm` elsewhere (same state)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, GlobalBatchNorm):
        out = GlobalBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                              module.track_running_stats)
        out.load_state_dict(module.state_dict())
        out.train(module.training)
        for name, p in out.named_parameters(recurse=False):     # a frozen network's batch norm stays frozen
            p.requires_grad_(getattr(module, name).requires_grad)
        return out
    for name, child in module.named_children():
        module.add_module(name, convert_batchnorm(child, device))
    return module


def wrap_model(model: nn.Module, ctx: DistContext, device: torch.device) -> nn.Module:
    """DDP around ``model`` (gradients averaged over ranks, batch norm over the global batch); as is for one process."""
    if not ctx.distributed:
        return model
    model = convert_batchnorm(model, device)
    ids = [device.index] if device.type == "cuda" else None
    # The synced statistics keep batch-norm buffers equal on every rank: no per-step broadcast needed.
    return nn.parallel.DistributedDataParallel(model, device_ids=ids, forward_sync_buffers=False)


def unwrap(model: nn.Module) -> nn.Module:
    """The network inside a DDP wrapper (what checkpoints hold)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


# ---- collectives (identity for one process) -------------------------------------------------------

def _active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over ranks, in place (through the GPU when the backend is NCCL)."""
    if not _active():
        return t
    if dist.get_backend() == "nccl" and not t.is_cuda:     # NCCL reduces GPU tensors only
        on_gpu = t.cuda()
        dist.all_reduce(on_gpu)
        return t.copy_(on_gpu.cpu())
    dist.all_reduce(t)
    return t


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order (``[obj]`` for one process)."""
    if not _active():
        return [obj]
    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if not _active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier() -> None:
    if _active():
        dist.barrier()


def run_on_main(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` on rank 0 only and hand its result (or its :class:`DatakitError`) to every rank.

    A user error on rank 0 (a refused run directory, a full disk) then stops every rank with the same
    message instead of leaving the others waiting in their next collective.
    """
    if not _active():
        return fn()
    result, error, raised = None, None, None
    if dist.get_rank() == 0:
        try:
            result = fn()
        except DatakitError as e:
            raised, error = e, (type(e).__name__, str(e))
    result, error = broadcast_object((result, error))
    if raised is not None:
        raise raised
    if error is not None:
        cls = getattr(errors, error[0], None)
        raise (cls if isinstance(cls, type) and issubclass(cls, DatakitError) else errors.TrainingError)(error[1])
    return result
