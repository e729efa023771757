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
A pointer names a folder of the run's own ``checkpoints/`` or nothing (:func:`datakit.runfiles.inside`); a
checkpoint's network config is checked against its tensors on the ``meta`` device before anything is allocated
(:func:`load_network`), so an edited config cannot make a reader build a network of gigabytes.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import shutil
import stat
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch
from torch import nn

from datakit.errors import CheckpointError, InputNotFoundError
from datakit.limits import LimitExceeded, read_bytes_limited
from datakit.outputs import fsync_dir, remove_own
from datakit.runfiles import Enum, Int, Map, Obj, Str, inside, read_record
from datakit.safejson import write_json_atomic
from pipelines.common.rundir import META_FILE, MODEL_FILE, STEP_DIR, TRAINER_FILE, RunDir, read_run_config

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "MODEL_FILE", "TRAINER_FILE", "META_FILE", "tensor_digest",
           "save_checkpoint", "write_pointer", "read_pointer", "read_meta", "load_payload", "load_model_state",
           "prune_checkpoints", "remove_checkpoints_after", "load_network", "WHICH"]

CHECKPOINT_FORMAT = "datakit-checkpoint"
CHECKPOINT_VERSION = 1
WHICH = ("best", "latest")          # the pointers of a run directory
_POINTER = Obj({"checkpoint": Str(nonempty=True)}, {"step": Int(0)})
_META = Obj({"format": Enum((CHECKPOINT_FORMAT,)),
             "files": Map(Obj({"bytes": Int(0), "sha256": Str(nonempty=True)}))},
            {"step": Int(0), "world_size": Int(1), "run_id": Str(), "network": Str(), "stage": Str()})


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
        remove_own(tmp)                  # a leftover of this pid's killed writer (a link there stays, and fails)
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
    """The checkpoint folder ``latest`` or ``best`` points at: a ``step-NNNNNNN`` folder of the run's own
    ``checkpoints/``, never anything outside it (the pointer's path is data, not an order).

    Raises:
        CheckpointError: the pointer is missing (unless ``missing_ok``), unreadable, damaged, or names
            anything but a checkpoint folder of this run.
    """
    if which not in WHICH:
        raise CheckpointError(f"{run.root}: which checkpoint? expected one of {', '.join(WHICH)}, got {which!r}")
    path = run.latest if which == "latest" else run.best
    if not path.exists() and not os.path.islink(path):
        if missing_ok:
            return None
        hint = " (no validation has run yet)" if which == "best" else ""
        raise CheckpointError(f"{path}: missing — the run has no {which} checkpoint{hint}")
    doc = read_record(path, f"the {which} pointer", _POINTER, error=CheckpointError)
    target = inside(run.root, doc["checkpoint"], f"{path}: checkpoint", CheckpointError)
    rel = target.relative_to(run.root).parts
    if len(rel) != 2 or rel[0] != run.checkpoints.name or not STEP_DIR.match(rel[1]) or not _real_dir(target):
        raise CheckpointError(f"{path}: points at {doc['checkpoint']!r}, which is not a checkpoint folder of the run "
                              f"(checkpoints/step-NNNNNNN)")
    return target


def _real_dir(p: Path) -> bool:
    try:
        return stat.S_ISDIR(os.lstat(p).st_mode)
    except OSError:
        return False


# ---- reading --------------------------------------------------------------------------------------

def read_meta(step_dir: Path) -> dict[str, Any]:
    """``meta.json`` of a checkpoint folder, bounded and checked (format marker, every file's bytes and sha256)."""
    path = Path(step_dir) / META_FILE
    if not path.exists() and not os.path.islink(path):
        raise CheckpointError(f"{path}: missing — {step_dir} is not a complete checkpoint")
    doc = read_record(path, "checkpoint metadata", error=CheckpointError)
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT or not isinstance(doc.get("files"), dict):
        found = doc.get("format") if isinstance(doc, dict) else None
        raise CheckpointError(f"{path}: not a datakit checkpoint (format {found!r})")
    return read_record(path, "checkpoint metadata", _META, error=CheckpointError)


def load_payload(step_dir: Path, name: str, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One file of a checkpoint, checked against ``meta.json`` (size, sha256) and loaded with ``weights_only=True``.

    The file is read only as far as the size ``meta.json`` records (a regular file only: a FIFO is refused).

    Raises:
        CheckpointError: the file is missing, not listed, truncated, longer, altered, or not a torch checkpoint.
    """
    meta = read_meta(step_dir) if meta is None else meta
    path = Path(step_dir) / name
    want = meta["files"].get(name)
    if want is None:
        raise CheckpointError(f"{path}: not listed in {META_FILE} (a checkpoint lists each of its files)")
    try:
        data = read_bytes_limited(path, want["bytes"], str(path), f"the {want['bytes']:,} bytes {META_FILE} lists")
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing from the checkpoint") from None
    except LimitExceeded as e:
        raise CheckpointError(f"{e} (replaced?)") from e
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read the checkpoint file ({e.strerror or e})") from e
    if len(data) != want["bytes"]:
        raise CheckpointError(f"{path}: {len(data):,} bytes, the checkpoint wrote {want['bytes']:,} "
                              f"(truncated or replaced)")
    if hashlib.sha256(data).hexdigest() != want["sha256"]:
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
    if not _real_dir(run.checkpoints):
        return out
    for p in run.checkpoints.iterdir():
        if not (STEP_DIR.match(p.name) and _real_dir(p)):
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
            remove_own(p)
            removed.append(p)
    return removed


def remove_checkpoints_after(run: RunDir, step: int, run_id: str) -> list[Path]:
    """Delete this run's checkpoints after ``step`` (left by an interrupted pass; a resume recreates them)."""
    removed = []
    for s, p in _own_steps(run, run_id):
        if s > step:
            remove_own(p)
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
    if not run.config.exists() and not os.path.islink(run.config):
        raise CheckpointError(f"{run.config}: missing — {run.root} is not a datakit run")
    doc = read_run_config(run)
    step_dir = read_pointer(run, which)
    assert step_dir is not None
    meta = read_meta(step_dir)
    payload = load_payload(step_dir, MODEL_FILE, meta)
    where = step_dir / MODEL_FILE
    name, config = payload.get("network"), payload.get("config")
    if name not in models.NETWORKS:
        raise CheckpointError(f"{where}: network {name!r} is not one of {', '.join(models.NETWORKS)}")
    if config is not None and not isinstance(config, Mapping):
        raise CheckpointError(f"{where}: its config is a {type(config).__name__}, not a mapping")
    state = payload.get("state_dict")
    if not isinstance(state, Mapping) or not all(isinstance(t, torch.Tensor) for t in state.values()):
        raise CheckpointError(f"{where}: no state_dict of tensors in the checkpoint")
    _check_sizes(name, dict(config or {}), state, where)
    try:
        module = models.build(name, dict(config or {}))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: its {name} config does not build: {e}") from e
    load_model_state(module, payload, where, network=name, config=config)
    module.eval()
    return name, module, dict(doc["config"])


def _int_leaves(value: Any, path: str = "") -> Iterator[tuple[str, int]]:
    if isinstance(value, Mapping):
        for k, v in value.items():
            yield from _int_leaves(v, f"{path}.{k}" if path else str(k))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _int_leaves(v, f"{path}[{i}]")
    elif isinstance(value, int) and not isinstance(value, bool):
        yield path, value


def _check_sizes(name: str, config: dict[str, Any], state: Mapping[str, torch.Tensor], where: Path) -> None:
    """Refuse a network config its checkpoint's tensors do not fit, before anything is allocated (issue 20 §3).

    No size in a network's config (a width, a channel count, a number of layers, an image side) exceeds
    the number of values its tensors hold, so a larger integer is an edit and is refused outright; the
    network is then built on the ``meta`` device (shapes, no memory) and its tensors compared with the file's.
    """
    import models

    total = sum(t.numel() for t in state.values())
    big = next(((k, v) for k, v in _int_leaves(config) if abs(v) > max(total, 1)), None)
    if big is not None:
        raise CheckpointError(f"{where}: config {big[0]} = {big[1]:,} is more than the {total:,} values its "
                              f"tensors hold: not the config these weights were trained with (edited?)")
    try:
        with torch.device("meta"):
            shell = models.build(name, config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: its {name} config does not build: {e}") from e
    if not isinstance(shell, nn.Module):
        raise CheckpointError(f"{where}: network {name!r} has no weights to load")
    mine = shell.state_dict()
    for k, t in mine.items():
        if k in state and tuple(state[k].shape) != tuple(t.shape):
            raise CheckpointError(f"{where}: its config builds {k} as {tuple(t.shape)}, the file holds "
                                  f"{tuple(state[k].shape)}: config and weights disagree (edited?)")
    if set(mine) != set(state):
        missing, unexpected = sorted(set(mine) - set(state)), sorted(set(state) - set(mine))
        parts = [f"{len(missing)} missing (first {missing[0]})"] if missing else []
        parts += [f"{len(unexpected)} unexpected (first {unexpected[0]})"] if unexpected else []
        raise CheckpointError(f"{where}: the tensors do not match a {name} of its config: {', '.join(parts)}")
