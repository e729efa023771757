"""Where a stage computes: the device (``auto|cpu|cuda``), its autocast precision, torch threads and seeding."""

from __future__ import annotations

import contextlib
import os
import random
from typing import Any, ContextManager

import numpy as np
import torch

from datakit.errors import ConfigError

__all__ = ["DEVICES", "resolve_device", "autocast", "set_threads", "seed_everything", "rng_state",
           "set_rng_state"]

#: Choices of ``--device``: ``auto`` takes CUDA when torch sees a GPU, else the CPU.
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device for ``--device name`` (``cuda`` → this process's GPU ``local_rank``).

    Raises:
        ConfigError: an unknown name, or ``cuda`` asked for where torch sees no GPU.
    """
    if name not in DEVICES:
        raise ConfigError(f"device: expected one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("device: cuda asked for, but torch sees no GPU (torch "
                          f"{torch.__version__}, CUDA build: {torch.version.cuda or 'no'}); use --device cpu or auto")
    count = torch.cuda.device_count()
    if local_rank >= count:
        raise ConfigError(f"device: process {local_rank} needs GPU {local_rank}, but torch sees {count} GPU(s)")
    torch.cuda.set_device(local_rank)
    return torch.device("cuda", local_rank)


def autocast(device: torch.device) -> ContextManager[Any]:
    """bf16 autocast on CUDA (no grad scaler needed: bf16 has fp32's range); plain fp32 on the CPU."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def set_threads(threads: int) -> None:
    """Intra-op threads of this process (0 keeps torch's default, one per core)."""
    if threads > 0:
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)     # loader workers forked later inherit it


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's (CPU and every GPU) global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ---- generator states as plain data (checkpoints load with torch.load(weights_only=True)) ----------

def rng_state() -> dict[str, Any]:
    """This process's python, numpy and torch generator states as tensors, ints and lists (no pickled objects)."""
    version, words, gauss = random.getstate()
    npstate = np.random.get_state(legacy=False)
    state: dict[str, Any] = {
        "python": {"version": version, "state": torch.tensor(words, dtype=torch.int64), "gauss": gauss},
        "numpy": {"key": torch.from_numpy(npstate["state"]["key"].astype(np.int64)),
                  "pos": int(npstate["state"]["pos"]), "has_gauss": int(npstate["has_gauss"]),
                  "gauss": float(npstate["gauss"])},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    py = state["python"]
    random.setstate((int(py["version"]), tuple(int(w) for w in py["state"].tolist()), py["gauss"]))
    npstate = state["numpy"]
    np.random.set_state({"bit_generator": "MT19937",
                         "state": {"key": npstate["key"].numpy().astype(np.uint32), "pos": int(npstate["pos"])},
                         "has_gauss": int(npstate["has_gauss"]), "gauss": float(npstate["gauss"])})
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
