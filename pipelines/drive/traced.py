"""The policy network's closed-loop forward as a TorchScript trace: the same kernels, without Python's cost per module.

At the closed loop's shapes (K rows of 64 px frames) a small policy's forward spends about a third of its CPU
time in Python (``nn.Module.__call__``, the ensemble's dict plumbing, the input checks), not in kernels. A trace
records the aten calls once and replays them: the same operators on the same shapes, so the same numbers to the
bit. It runs without the graph optimiser (``torch.jit.optimized_execution(False)``: no fusion, no rewrites).

What a trace cannot replay it is not used for:

- a forward that does not trace (an output that is not a tensor, an unsupported call) runs eagerly;
- the trace is checked once against the eager forward on the first inputs (every output ``torch.equal``), else
  the eager forward is kept;
- inputs of another shape, dtype or device than the traced ones (or ``ego`` given where it was None) run
  eagerly, since a trace bakes sizes in.

The trace holds the weights as they are at the first call (the closed loop never changes them).

The networks in ``models/`` branch on values only in their input checks (shapes, the command's range), which
the trace evaluates once, at the first step; their forward paths are tensor operations throughout.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import torch
from torch import nn

__all__ = ["TracedForward"]


def _call(network: nn.Module, with_ego: bool) -> Callable[..., dict[str, torch.Tensor]]:
    """The network called as the agent calls it, with tensors only (a trace takes no None): ``ego`` left out when
    the policy does not use it."""
    if with_ego:
        return lambda images, ego, command, speed: network(images, ego, command, speed)
    return lambda images, command, speed: network(images, None, command, speed)


def _signature(args: tuple[torch.Tensor, ...]) -> tuple:
    return tuple((tuple(a.shape), a.dtype, a.device) for a in args)


class TracedForward:
    """``network(images, ego, command, speed)``, replayed from a trace made at the first call (see the module).

    Args:
        network: the policy's ensemble, in eval mode.
    """

    def __init__(self, network: nn.Module) -> None:
        self.network = network
        self._trace: Any = None           # the traced _Call; False: eager for good
        self._signature: tuple = ()       # the inputs it was traced on

    def __call__(self, images: torch.Tensor, ego: torch.Tensor | None, command: torch.Tensor,
                 speed: torch.Tensor) -> dict[str, torch.Tensor]:
        args = (images, command, speed) if ego is None else (images, ego, command, speed)
        if self._trace is None:
            out = self.network(images, ego, command, speed)
            self._trace = self._make(args, ego is not None, out)
            self._signature = _signature(args)
            return out
        if self._trace is False or _signature(args) != self._signature:
            return self.network(images, ego, command, speed)
        with torch.jit.optimized_execution(False):
            return self._trace(*args)

    def _make(self, args: tuple[torch.Tensor, ...], with_ego: bool, eager: dict[str, torch.Tensor]) -> Any:
        """The trace of the call on ``args`` if it gives ``eager`` to the bit, else False."""
        params = list(self.network.parameters())
        grads = [p.requires_grad for p in params]
        try:
            # a function's trace holds the weights as constants, which must not require gradients (tracing the
            # function is 4x quicker than tracing the module, whose every submodule becomes a ScriptModule)
            for p in params:
                p.requires_grad_(False)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")      # TracerWarning: the input checks become constants
                trace = torch.jit.trace(_call(self.network, with_ego), args, strict=False, check_trace=False)
            with torch.jit.optimized_execution(False):
                out = trace(*args)
        except Exception:                            # noqa: BLE001 - any network: the eager forward is always right
            return False
        finally:
            for p, g in zip(params, grads):
                p.requires_grad_(g)
        same = (isinstance(out, dict) and out.keys() == eager.keys()
                and all(torch.equal(out[k], v) for k, v in eager.items()))
        return trace if same else False
