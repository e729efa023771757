"""Checkpoints of a training run: written atomically, read with ``torch.load(weights_only=True)``, checked.

```
RUN/checkpoints/step-NNNNNNN/
  model.pt      {"format": "datakit-checkpoint", "network": name in models.NETWORKS, "config": the network's
                 cfg.to_dict(), "state_dict": the unwrapped module's tensors}
  trainer.pt    {"step", "epoch", "optimizer", "scheduler", "scaler", "rng": [per rank: python/numpy/torch
                 states as tensors and ints], "loader": [per rank: loader.state_dict()], "trainer": {...}}
  meta.json     {"format", "version", "run_id", "stage", "network", "step", "epoch", "world_size", "time",
                 "files": {"model.pt": {"bytes", "sha256"}, "trainer.pt": {...}}}
RUN/latest, RUN/best   {"checkpoint": "checkpoints/step-NNNNNNN", "step", ...}
```
A checkpoint is written into ``checkpoints/.tmp-step-NNNNNNN-<pid>/`` (each file fsynced), renamed to its
final name, and only then is ``latest`` replaced (write + rename): a kill at any moment leaves the
previous checkpoint and pointer usable. Nothing in these files is a pickled object (no code runs on
load); ``meta.json`` records each file's size and sha256, so a truncated or altered file is named as such.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import shutil
import time
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from datakit.errors import CheckpointError, InputNotFoundError
from datakit.outputs import fsync_dir
from datakit.safejson import read_json, write_json_atomic
from pipelines.common.rundir import RUN_FORMAT, STEP_DIR, RunDir

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "MODEL_FILE", "TRAINER_FILE", "META_FILE", "tensor_digest",
           "save_checkpoint", "write_pointer", "read_pointer", "read_meta", "load_payload", "load_model_state",
           "prune_checkpoints", "remove_checkpoints_after", "load_network", "WHICH"]

CHECKPOINT_FORMAT = "datakit-checkpoint"
CHECKPOINT_VERSION = 1
MODEL_FILE = "model.pt"
TRAINER_FILE = "trainer.pt"
META_FILE = "meta.json"
WHICH = ("best", "latest")          # the pointers of a run directory


def tensor_digest(state_dict: Mapping[str, torch.Tensor]) -> str:
    """sha256 (hex) of a state dict's names, dtypes, shapes and bytes, in name order; device and layout free.

    Equal weights give equal digests on any machine and after any save/load; any change of a value,
    a name, a dtype or a shape changes it. The embedding cache keys its vectors with it.
    """
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"tensor_digest: {name} is a {type(t).__name__}, not a tensor")
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# ---- writing ------------------------------------------------------------------------------------

def _serialise(payload: Mapping[str, Any]) -> bytes:
    buf = io.BytesIO()
    torch.save(dict(payload), buf)
    return buf.getvalue()


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(run: RunDir, *, step: int, model: Mapping[str, Any], trainer: Mapping[str, Any],
                    meta: Mapping[str, Any]) -> Path:
    """Write ``checkpoints/step-NNNNNNN/`` atomically, then point ``latest`` at it.

    Args:
        run: the run directory.
        step: optimiser steps done.
        model: the ``model.pt`` payload (``network``, ``config``, ``state_dict``).
        trainer: the ``trainer.pt`` payload.
        meta: extra ``meta.json`` fields (run_id, stage, network, epoch, world_size).

    Returns:
        The checkpoint folder.

    Raises:
        CheckpointError: the checkpoint could not be written (disk full, …); the previous one is untouched.
    """
    final = run.step_dir(step)
    tmp = run.checkpoints / f".tmp-{final.name}-{os.getpid()}"
    try:
        run.checkpoints.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        files = {}
        for name, payload in ((MODEL_FILE, {"format": CHECKPOINT_FORMAT, **model}), (TRAINER_FILE, trainer)):
            data = _serialise(payload)
            _write_file(tmp / name, data)
            files[name] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        doc = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **meta, "step": step,
               "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "files": files}
        write_json_atomic(tmp / META_FILE, doc)
        fsync_dir(tmp)
        old = None
        if final.exists():        # the same step of an earlier, interrupted pass over this run: replace it
            old = run.checkpoints / f".tmp-old-{final.name}-{os.getpid()}"
            os.replace(final, old)
        os.replace(tmp, final)
        fsync_dir(run.checkpoints)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        write_pointer(run.latest, final, step=step)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        prev = read_pointer(run, "latest", missing_ok=True)
        kept = f"the previous checkpoint {prev.name} is intact" if prev else "no earlier checkpoint exists"
        why = "no space left on device" if e.errno == errno.ENOSPC else (e.strerror or str(e))
        raise CheckpointError(f"{final}: cannot save the checkpoint of step {step}: {why}; {kept}") from e
    return final


def write_pointer(path: Path, step_dir: Path, **extra: Any) -> None:
    """Replace the pointer file ``path`` (``latest``/``best``) atomically with one naming ``step_dir``."""
    rel = step_dir.relative_to(path.parent).as_posix()
    write_json_atomic(path, {"checkpoint": rel, **extra}, indent=None)


def read_pointer(run: RunDir, which: str, missing_ok: bool = False) -> Path | None:
    """The checkpoint folder ``latest`` or ``best`` points at.

    Raises:
        CheckpointError: the pointer is missing (unless ``missing_ok``), unreadable, or names no folder.
    """
    if which not in WHICH:
        raise CheckpointError(f"{run.root}: which checkpoint? expected one of {', '.join(WHICH)}, got {which!r}")
    path = run.latest if which == "latest" else run.best
    if not path.exists():
        if missing_ok:
            return None
        hint = " (no validation has run yet)" if which == "best" else ""
        raise CheckpointError(f"{path}: missing — the run has no {which} checkpoint{hint}")
    try:
        doc = read_json(path, f"the {which} pointer")
        target = run.root / doc["checkpoint"]
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: not a checkpoint pointer ({e})") from e
    if not STEP_DIR.match(target.name) or not target.is_dir():
        raise CheckpointError(f"{path}: points at {doc['checkpoint']}, which is not a checkpoint folder of the run")
    return target


# ---- reading --------------------------------------------------------------------------------------

def read_meta(step_dir: Path) -> dict[str, Any]:
    """``meta.json`` of a checkpoint folder, checked for the format marker."""
    path = Path(step_dir) / META_FILE
    if not path.exists():
        raise CheckpointError(f"{path}: missing — {step_dir} is not a complete checkpoint")
    try:
        doc = read_json(path, "checkpoint metadata")
    except Exception as e:
        raise CheckpointError(f"{path}: unreadable checkpoint metadata ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT or not isinstance(doc.get("files"), dict):
        raise CheckpointError(f"{path}: not a datakit checkpoint (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    return doc


def load_payload(step_dir: Path, name: str, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One file of a checkpoint, checked against ``meta.json`` (size, sha256) and loaded with ``weights_only=True``.

    Raises:
        CheckpointError: the file is missing, truncated, altered, or not a torch checkpoint.
    """
    meta = read_meta(step_dir) if meta is None else meta
    path = Path(step_dir) / name
    if not path.exists():
        raise CheckpointError(f"{path}: missing from the checkpoint")
    data = path.read_bytes()
    want = meta["files"].get(name)
    if want is not None:
        if len(data) != want.get("bytes"):
            raise CheckpointError(f"{path}: {len(data):,} bytes, the checkpoint wrote {want.get('bytes'):,} "
                                  f"(truncated or replaced)")
        if hashlib.sha256(data).hexdigest() != want.get("sha256"):
            raise CheckpointError(f"{path}: sha256 differs from the one recorded in {META_FILE} (corrupt)")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickled code refused by weights_only, …
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a loadable checkpoint (truncated or corrupt?): {first}") from e
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a dict, found a {type(payload).__name__}")
    return payload


def _describe(network: str, config: Mapping[str, Any]) -> str:
    enc = config.get("encoder") if isinstance(config, Mapping) else None
    if isinstance(enc, Mapping):
        h = enc.get("height") or enc.get("image_size")
        w = enc.get("width") or enc.get("image_size")
        return f"a {network} for {h}×{w} px images"
    return f"a {network}"


def load_model_state(module: nn.Module, payload: Mapping[str, Any], where: Path, *, network: str,
                     config: Mapping[str, Any] | None = None) -> None:
    """Strictly load ``payload["state_dict"]`` into ``module``, naming what does not fit.

    Args:
        module: the (unwrapped) network to fill.
        payload: a ``model.pt`` payload.
        where: the file, for messages.
        network: the network name ``module`` is (``models.NETWORKS``).
        config: ``module``'s config dict, to say which size each side is for.

    Raises:
        CheckpointError: another network, another size or shape, missing or unexpected tensors.
    """
    theirs = payload.get("network")
    if theirs != network:
        raise CheckpointError(f"{where}: holds {_describe(str(theirs), payload.get('config') or {})}, "
                              f"expected a {network}")
    state = payload.get("state_dict")
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{where}: no state_dict in the checkpoint")
    mine = module.state_dict()
    shapes = [k for k in mine if k in state and tuple(state[k].shape) != tuple(mine[k].shape)]
    if shapes:
        k = shapes[0]
        size = ""
        if config is not None and payload.get("config") is not None:
            size = (f": it holds {_describe(network, payload['config'])}, this run builds "
                    f"{_describe(network, config)}")
        raise CheckpointError(f"{where}: {len(shapes)} tensor(s) of another shape{size} (first {k}: "
                              f"{tuple(state[k].shape)} in the file, {tuple(mine[k].shape)} here)")
    missing = sorted(set(mine) - set(state))
    unexpected = sorted(set(state) - set(mine))
    if missing or unexpected:
        parts = [f"{len(missing)} missing (first {missing[0]})"] if missing else []
        parts += [f"{len(unexpected)} unexpected (first {unexpected[0]})"] if unexpected else []
        raise CheckpointError(f"{where}: the tensors do not match a {network}: {', '.join(parts)}")
    module.load_state_dict(state, strict=True)


# ---- pruning --------------------------------------------------------------------------------------

def _own_steps(run: RunDir, run_id: str) -> list[tuple[int, Path]]:
    """(step, folder) of the checkpoints this run wrote (its run_id in meta.json), oldest first."""
    out = []
    if not run.checkpoints.is_dir():
        return out
    for p in run.checkpoints.iterdir():
        if not (p.is_dir() and STEP_DIR.match(p.name)):
            continue
        try:
            meta = read_meta(p)
        except CheckpointError:
            continue
        if meta.get("run_id") == run_id:
            out.append((int(p.name[5:]), p))
    return sorted(out)


def prune_checkpoints(run: RunDir, keep: int, run_id: str, protect: tuple[Path | None, ...] = ()) -> list[Path]:
    """Delete this run's checkpoints but the newest ``keep`` and those in ``protect`` (best, latest).

    Only ``step-NNNNNNN`` folders whose ``meta.json`` carries this run's id are candidates: anything
    else in ``checkpoints/`` is left alone. Returns the folders removed.
    """
    own = _own_steps(run, run_id)
    keepers = {p for _, p in own[-keep:]} if keep > 0 else set()
    keepers |= {Path(p) for p in protect if p is not None}
    removed = []
    for _, p in own:
        if p not in keepers:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def remove_checkpoints_after(run: RunDir, step: int, run_id: str) -> list[Path]:
    """Delete this run's checkpoints after ``step`` (left by an interrupted pass; a resume recreates them)."""
    removed = []
    for s, p in _own_steps(run, run_id):
        if s > step:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


# ---- the network of a run, for later stages -------------------------------------------------------

def load_network(run_dir: Path | str, which: str = "best") -> tuple[str, nn.Module, dict[str, Any]]:
    """Rebuild the trained network of a run directory from its files alone.

    Args:
        run_dir: a training run (``datakit train-…  --out RUN``).
        which: ``"best"`` (lowest validation loss) or ``"latest"``.

    Returns:
        ``(network name, module in eval mode with the checkpoint's weights, the stage config dict)`` —
        the stage config is ``config.json["config"]`` (e.g. ``train.size``, ``history``).

    Raises:
        InputNotFoundError: no run directory there.
        CheckpointError: no such checkpoint; a truncated, corrupt or foreign file; a network that is
            not in ``models.NETWORKS`` or whose tensors do not fit its config.
    """
    import models

    run = RunDir(Path(run_dir))
    if not run.root.is_dir():
        raise InputNotFoundError(f"{run.root}: no run directory there")
    if not run.config.exists():
        raise CheckpointError(f"{run.config}: missing — {run.root} is not a datakit run")
    doc = read_json(run.config, "the run's config")
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT:
        raise CheckpointError(f"{run.config}: not a datakit run's config (no {RUN_FORMAT!r} marker)")
    step_dir = read_pointer(run, which)
    assert step_dir is not None
    meta = read_meta(step_dir)
    payload = load_payload(step_dir, MODEL_FILE, meta)
    where = step_dir / MODEL_FILE
    name, config = payload.get("network"), payload.get("config")
    if name not in models.NETWORKS:
        raise CheckpointError(f"{where}: network {name!r} is not one of {', '.join(models.NETWORKS)}")
    try:
        module = models.build(name, dict(config or {}))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: its {name} config does not build: {e}") from e
    load_model_state(module, payload, where, network=name, config=config)
    module.eval()
    return name, module, dict(doc.get("config") or {})
