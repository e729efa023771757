"""The one reader of a ``datakit train-apn`` run: the trained ensemble with every rule its inputs were made by.

:func:`load_policy` is the **only** place that reads the run format of ``datakit train-apn``
(``docs/training.md`` § The run directory); open-loop evaluation, the ablation, the closed-loop drive and
the CARLA agent all get a :class:`Policy` from it. Everything the agent must do to an observation so that
it equals what training did — image size and preprocessing, the window (``history`` frames ``frame_skip``
apart), the ego-state scales and EKF noise, the camera the frames were logged with, the frame period — is
resolved here, so no caller looks at a run directory or a dataset index.

What it reads:

- ``RUN/best`` (or ``latest``) → ``checkpoints/step-NNNNNNN/model.pt``, through
  :func:`pipelines.common.checkpoint.load_network`: must hold an ``ensemble`` (a policy with its APN);
- ``RUN/config.json``: ``config.train.size`` (px); ``config.sources.window`` = ``{"history", "frame_skip"}``, the
  one image window every network of the policy read in training (the MPN cache's window when the MPN takes
  part, else the BRN's stack; ``pipelines/train/apn.py``); ``config.sources.inputs`` = the front camera (its
  mount and where the mount came from), the frame period, the targets config of the training episodes (ego-state
  scales, EKF noise: :func:`dataset_inputs`) and the image preprocessing, written by train-apn, so a run copied
  without its dataset still drives; ``dataset.path`` and ``dataset.index_sha256``;
- only for a run that records no ``sources.inputs`` (older runs): the training dataset's ``index.json``,
  which must be the one trained on (its sha256 is checked).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from datakit.errors import CheckpointError, ConfigError, InputNotFoundError
from datakit.ingest.targets import TargetsConfig
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, read_bytes_limited
from datakit.load import Preprocess
from datakit.runfiles import Int, Num, Obj, check
from datakit.store.index import INDEX_FILE, load_index
from pipelines.common.adapter import gray
from pipelines.common.checkpoint import load_network, read_pointer
from pipelines.common.device import resolve_device
from pipelines.common.rundir import MAX_SIDE_PX, RunDir, read_run_config
from pipelines.policy.camera import FRONT, FrontCamera
from pipelines.scoring.routelog import BASELINE_POLICIES

__all__ = ["POLICY_NETWORK", "Policy", "load_policy", "dataset_inputs"]

POLICY_NETWORK = "ensemble"   # models.NETWORKS name of a trained policy (train-apn's checkpoints)
#: The recorded inputs the closed loop renders and steps by, bounded (issue 20 §3): a camera of at most the
#: ingest's pixels, a frame period the simulation can step (s).
INPUTS = Obj({"camera": Obj({"width": Int(1, MAX_SIDE_PX), "height": Int(1, MAX_SIDE_PX)},
                            {"fov": Num(1.0, 179.0), "mount": Obj(optional={k: Num(-1e3, 1e3) for k in
                                                                           ("x", "y", "z", "roll", "pitch", "yaw")})}),
               "dt": Num(1e-3, 10.0), "targets": Obj()})


@dataclass
class Policy:
    """A trained ensemble and the rules its inputs were made by (see the module docstring for the sources)."""

    name: str                       # the policy's name in route logs (the run directory's name by default)
    run: Path                       # the run directory
    which: str                      # best | latest
    checkpoint: str                 # the checkpoint folder, relative to the run
    step: int                       # its optimiser step
    network: nn.Module              # models.Ensemble in eval mode, on ``device``
    stage_cfg: dict[str, Any]       # config.json["config"]: the train-apn stage config
    size: int                       # px, side of the gray square frames the network reads
    history: int                    # frames T of the window (MPN window, BRN stack), oldest first
    frame_skip: int                 # logged frames between two window frames
    preprocess: Preprocess          # the loader's image preprocessing of training (decode → gray → resize)
    camera: FrontCamera             # the logged front camera (the closed loop renders exactly this)
    targets: TargetsConfig          # ego-state normalisation and EKF noise of the dataset
    dt: float                       # s, frame period of the training data
    speed_head: bool                # the APN predicts a target speed
    uses_ego: bool                  # the network reads the ego state (the MPN takes part)
    dataset: str                    # the training dataset
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def combo(self) -> str:
        """The ensemble's combination name (``models.COMBOS``)."""
        return self.network.cfg.combo

    def read_window(self, inputs: str) -> tuple[bool, int, int]:
        """``(images read?, history frames, frame_skip)`` of a loader feeding the policy ``inputs`` images | caches."""
        if inputs != "caches":
            return True, self.history, self.frame_skip
        images = not self.network.cfg.freeze_brn                 # the BRN still reads its frame stack
        return images, (self.network.cfg.brn_frames if images else 1), int(self.stage_cfg.get("frame_skip") or 1)

    def describe(self) -> dict[str, Any]:
        """What was driven, as JSON (``drive.json``, ``results.json``)."""
        return {"name": self.name, "run": str(Path(self.run).resolve()), "checkpoint": self.checkpoint,
                "step": self.step,
                "combo": self.combo, "merge": self.network.cfg.merge_kind, "size": self.size,
                "history": self.history, "frame_skip": self.frame_skip, "preprocess": self.preprocess.to_dict(),
                "camera": self.camera.to_dict(), "dt": self.dt, "speed_head": self.speed_head,
                "dataset": self.dataset if "://" in self.dataset else str(Path(self.dataset).resolve()),
                "camera_episodes": self.extra.get("camera_episodes"),
                "train_episodes": self.extra.get("train_episodes")}


# ---- what the policy's inputs were made by ----------------------------------------------------------

def _most_common(values: list[Any], what: str, where: Path | str) -> Any:
    if not values:
        raise ConfigError(f"{where}: no training episode records its {what}; the closed loop needs it to "
                          f"present frames as training saw them (re-ingest from raw logs whose episode.json has it)")
    counts = Counter(json.dumps(v, sort_keys=True) for v in values)
    return json.loads(counts.most_common(1)[0][0])


def dataset_inputs(index: Mapping[str, Any], where: Path | str) -> dict[str, Any]:
    """What a policy trained on a dataset needs to present its inputs: the front camera, the frame period and
    the targets config of the training episodes (the most common camera and period; how many share them).

    train-apn records this in its run (``config.sources.inputs``); :func:`load_policy` reads it back.

    Args:
        index: the dataset's parsed ``index.json``.
        where: the index's path, for messages.

    Raises:
        ConfigError: no training episode records a front camera or a frame period.
    """
    episodes = [e for e in (index.get("episodes") or {}).values() if isinstance(e, Mapping)
                and not e.get("quarantined")]
    train = [e for e in episodes if e.get("split") == "train"] or episodes
    cams = [(e.get("cameras") or {}).get(FRONT) for e in train]
    camera = _most_common([c for c in cams if c], f"front camera ({FRONT} in episodes[*].cameras)", where)
    dts = [e.get("dt") for e in train if isinstance(e.get("dt"), (int, float)) and e.get("dt") > 0]
    dt = float(_most_common(dts, "frame period (episodes[*].dt)", where))
    return {"camera": camera, "dt": dt, "targets": dict((index.get("config") or {}).get("targets") or {}),
            "camera_episodes": sum(1 for c in cams if c == camera), "train_episodes": len(train)}


def _find_dataset(dataset: Path, run: Path, want_sha: str | None) -> Path:
    """Where the dataset is: as recorded, or — a relative path recorded from another working directory — the
    first folder of that name beside the run or one of its parents whose ``index.json`` has the recorded sha256."""
    if dataset.is_absolute() or (dataset / INDEX_FILE).exists() or not want_sha:
        return dataset
    for base in list(run.resolve().parents)[:4]:
        candidate = base / dataset
        index = candidate / INDEX_FILE
        if index.is_file() and _sha256(index) == want_sha:
            return candidate
    return dataset


def _sha256(index: Path) -> str:
    """sha256 of a dataset's ``index.json`` read within the JSON bound (a FIFO is refused, not waited on)."""
    try:
        return hashlib.sha256(read_bytes_limited(index, DEFAULT_LIMITS.max_json_bytes, str(index),
                                                 "max_json_bytes")).hexdigest()
    except (OSError, LimitExceeded) as e:
        raise InputNotFoundError(f"{index}: cannot be read ({getattr(e, 'strerror', None) or e}); not a processed "
                                 f"dataset") from e


def _inputs_from_dataset(dataset: str, want_sha: str | None, run: Path) -> tuple[dict[str, Any], str]:
    """:func:`dataset_inputs` of the training dataset (a run that does not record them), and where it is."""
    root = _find_dataset(Path(dataset), run, want_sha)
    path = root / INDEX_FILE
    if not path.exists():
        raise InputNotFoundError(f"{path}: the run's training dataset is not there ({run}/config.json names it); "
                                 f"pass --dataset DIR where it lives now")
    if want_sha and _sha256(path) != want_sha:
        raise ConfigError(f"{path}: not the dataset the run was trained on (index.json sha256 differs from "
                          f"{run}/config.json's {want_sha[:16]}…); point --dataset at that dataset")
    return dataset_inputs(load_index(root), path), str(root)


def _read_inputs(doc: Mapping[str, Any], where: Path | str) -> tuple[FrontCamera, TargetsConfig, float]:
    check(doc, INPUTS, f"{where}: config.sources.inputs", ConfigError)
    try:
        camera = FrontCamera.from_dict(doc["camera"])
        targets = TargetsConfig(**doc["targets"])
        dt = float(doc["dt"])
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{where}: the policy's inputs (camera, targets, dt) do not read back: "
                          f"{type(e).__name__}: {e}") from e
    if not math.isfinite(dt) or dt <= 0:
        raise ConfigError(f"{where}: frame period {dt!r} s is not positive")
    return camera, targets, dt


# ---- the run ----------------------------------------------------------------------------------------

def _stage_int(cfg: Mapping[str, Any], name: str, default: int, where: Path) -> int:
    value = cfg.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise CheckpointError(f"{where}: config.sources.window.{name} must be an integer ≥ 1, got {value!r}")
    return value


def _network_size(net: nn.Module) -> tuple[int, int] | None:
    """(H, W) px the ensemble's encoders read, or None when it has none (the BRN reads any size)."""
    cfg = net.cfg
    for use, sub in ((cfg.use_mpn, cfg.mpn), (cfg.use_dpn, cfg.dpn)):
        if use:
            return tuple(sub.encoder.image_hw)  # type: ignore[return-value]
    return None


def _window(stage: Mapping[str, Any], net: nn.Module, where: Path) -> tuple[int, int]:
    window = (stage.get("sources") or {}).get("window") or {}
    if not isinstance(window, Mapping):
        raise CheckpointError(f"{where}: config.sources.window must be {{history, frame_skip}}, got {window!r}")
    history = _stage_int(window, "history", net.cfg.brn_frames, where)
    frame_skip = _stage_int(window, "frame_skip", int(stage.get("frame_skip") or 1), where)
    if history < net.cfg.brn_frames:
        raise CheckpointError(f"{where}: the window of {history} frame(s) is shorter than the BRN's stack of "
                              f"{net.cfg.brn_frames}")
    return history, frame_skip


def load_policy(run_dir: Path | str, which: str = "best", dataset: str | None = None,
                name: str | None = None, device: str = "cpu") -> Policy:
    """The trained policy of a ``datakit train-apn`` run directory, with every rule its inputs follow.

    Args:
        run_dir: the run directory.
        which: ``"best"`` or ``"latest"`` checkpoint.
        dataset: the training dataset, when it no longer lives where the run's ``config.json`` says
            (it must be the same dataset: its ``index.json`` sha256 is checked).
        name: the policy's name in the route logs (default: the run directory's name).
        device: where the network runs (``auto``, ``cpu``, ``cuda``).

    Returns:
        The :class:`Policy` (network in eval mode on ``device``).

    Raises:
        InputNotFoundError: no run directory, or (for a run that records no inputs) its dataset is not found.
        CheckpointError: no checkpoint, a truncated or foreign one, a network that is not an ensemble (a
            train-mpn/train-dpn run, which has no APN), a checkpoint for another image size than the run's
            ``--size``, or a window that does not fit the network.
        ConfigError: the dataset is another one, lacks its camera or frame period, or the name is a baseline's.
    """
    run = Path(run_dir)
    net_name, net, stage = load_network(run, which)
    where = RunDir(run).config
    doc = read_run_config(RunDir(run))
    if net_name != POLICY_NETWORK:
        raise CheckpointError(f"{run}: a {doc.get('stage', '?')} run holding a trained {net_name}, not a policy: "
                              f"give a train-apn run (an {POLICY_NETWORK} with its trained APN)")
    step_dir = read_pointer(RunDir(run), which)
    assert step_dir is not None
    size = (stage.get("train") or {}).get("size")
    if isinstance(size, bool) or not isinstance(size, int) or size < 8:
        raise CheckpointError(f"{where}: config.train.size must be the image side in px, got {size!r}")
    hw = _network_size(net)
    if hw is not None and hw != (size, size):
        raise CheckpointError(f"{step_dir / 'model.pt'}: holds an {POLICY_NETWORK} for {hw[0]}×{hw[1]} px images, "
                              f"but the run trains at --size {size} ({where}): a checkpoint of another run?")
    history, frame_skip = _window(stage, net, where)
    ident = doc.get("dataset") if isinstance(doc.get("dataset"), Mapping) else {}
    data = str(dataset or ident.get("path") or "")
    recorded = (stage.get("sources") or {}).get("inputs")
    if isinstance(recorded, Mapping) and not dataset:
        inputs = dict(recorded)
    elif not data:
        raise CheckpointError(f"{where}: names no dataset (dataset.path); pass --dataset")
    else:
        inputs, data = _inputs_from_dataset(data, ident.get("index_sha256"), run)
    camera, targets, dt = _read_inputs(inputs, where)
    preprocess = gray(size)
    if "preprocess" in inputs and inputs["preprocess"] != preprocess.to_dict():
        raise CheckpointError(f"{where}: the run's frames were preprocessed as {inputs['preprocess']}, but this "
                              f"datakit prepares {preprocess.to_dict()}: drive it with the datakit that trained it")
    policy_name = name or run.resolve().name
    if policy_name in BASELINE_POLICIES:
        raise ConfigError(f"policy name {policy_name!r} is a baseline's ({', '.join(BASELINE_POLICIES)}); "
                          f"pass --name")
    dev = resolve_device(device)
    return Policy(name=policy_name, run=run, which=which, checkpoint=step_dir.relative_to(run).as_posix(),
                  step=int(step_dir.name.split("-")[1]), network=net.to(dev).eval(), stage_cfg=dict(stage),
                  size=size, history=history, frame_skip=frame_skip, preprocess=preprocess, camera=camera,
                  targets=targets, dt=dt, speed_head=bool(net.cfg.apn.speed_head), uses_ego=bool(net.cfg.use_mpn),
                  dataset=data, device=dev,
                  extra={"stage": doc.get("stage"), "run_id": doc.get("run_id"),
                         "camera_episodes": inputs.get("camera_episodes"),
                         "train_episodes": inputs.get("train_episodes")})
