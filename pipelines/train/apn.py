"""``datakit train-apn``: the policy — BRN, merge and APN, with the frozen MPN/DPN — on the training core.

Data (``docs/training.md`` § train-apn): the front camera's last ``brn_frames`` frames (gray, ``--size``,
``frame_skip`` apart; the history rule of the cache, ``pad_history``) for the BRN, and the frozen
networks' vectors joined by sample key from their embedding caches (``pipelines.cache``): the MPN
and DPN are never run here. ``--init-brn RUN`` warm-starts the BRN from a BRN-only run; ``--freeze-brn
RUN`` freezes it and takes η_t from its cache too, so no image is read at all.

Targets: the 5 m and 10 m waypoints with their validity mask, the branch from the command, and the
target speed ``targets.speed_ahead`` (the logged speed 1 s later: waypoints at fixed path distances
carry no speed, and the closed-loop PID needs one). Loss: masked L1 on the waypoints +
``apn.speed_weight`` × masked L1 on the speed (``APN.loss``). Validation: the loss terms and the
open-loop metrics per command branch (``pipelines.common.waypoint_metrics``).

The run directory is self-contained: its checkpoints hold the whole ``Ensemble`` (network
``"ensemble"``), the frozen MPN/DPN (and a frozen BRN) weights included, so
``load_network(RUN)`` gives a policy that drives from images alone; ``config.json`` records in
``config.sources`` every run used, its weights digest, each cache's directory and key, and the inputs the
closed loop must reproduce (``sources.inputs``: the front camera, the frame period and the targets config of
the training episodes), so a run copied without its dataset still drives (``pipelines.policy``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from datakit.errors import CheckpointError, ConfigError, refuse_unknown_options
from datakit.load import LoaderConfig
from datakit.options import Choice, Int, check_options
from datakit.store.index import INDEX_FILE, load_index
from datakit.vectors.key import VECTOR_DTYPES
from datakit.vectors.store import VectorStore
from models import COMBOS, MERGE_KINDS, APNConfig, BRNConfig, Ensemble, EnsembleConfig
from pipelines.cache.components import FIELDS, FrozenNetwork, open_frozen_cache
from pipelines.common.adapter import gray, policy_inputs, policy_loader_config
from pipelines.common.checkpoint import WHICH, load_network, tensor_digest
from pipelines.common.distributed import unwrap
from pipelines.common.waypoint_metrics import flat_metrics, openloop_add, openloop_begin, openloop_end
from pipelines.policy import dataset_inputs
from pipelines.train.config import TrainConfig
from pipelines.train.loop import Stage, TrainSummary, train

__all__ = ["TrainAPNConfig", "APNStage", "run", "policy_apn", "IMAGES"]

IMAGES = "images"                   # the image window's key in the ensemble's input dict (models.ensemble)
_OPTIONS = ("mpn", "dpn", "mpn_cache", "dpn_cache")


def _uses(combo: str) -> dict[str, bool]:
    parts = combo.split("+")
    return {"mpn": "mpn" in parts, "dpn": "dpn" in parts}


def policy_apn(**overrides: Any) -> APNConfig:
    """The APN that train-apn, its command and the study train unless told otherwise: a speed head that reads the
    measured speed (CILRS), stops weighted 5× in its L1 (turning targets unweighted: `turn_weight` 4 measured no
    better in closed loop, docs/models.md)."""
    return APNConfig(**{"speed_head": True, "speed_input": True, "stop_weight": 5.0,
                        **overrides})


@dataclass
class TrainAPNConfig:
    """``datakit train-apn``: the shared training options, the combination, its sources, the network."""

    train: TrainConfig = field(default_factory=TrainConfig)
    combo: str = "mpn+dpn+brn"         # one of models.COMBOS (the BRN always takes part)
    merge: str = "conv"                # one of models.MERGE_KINDS (the identity for "brn")
    mpn: str = ""                      # the MPN's run (train-mpn); "" → the run the MPN cache found records
    dpn: str = ""                      # the DPN's run (train-dpn); "" → the run the DPN cache found records
    mpn_cache: str = ""                # the MPN cache directory; "" → found under DATASET/cache/
    dpn_cache: str = ""                # the DPN cache directory; "" → found under DATASET/cache/
    init_brn: str = ""                 # a BRN-only train-apn run: the BRN starts from its weights
    freeze_brn: str = ""               # a BRN-only train-apn run: its BRN frozen, η from its cache (no images)
    brn_cache: str = ""                # that BRN's cache directory; "" → found under DATASET/cache/
    which: str = "best"                # checkpoint of those runs: best | latest
    cache_dtype: str = "fp16"          # storage dtype of the caches read (part of their key)
    brn_frames: int = 1                # frames the BRN stacks (authors: 1); with --init/--freeze-brn: that run's
    frame_skip: int = 0                # logged frames between the stacked frames; 0 → the MPN's with the MPN
    #                                    (one image window serves both in closed loop), else 1
    brn: BRNConfig | None = None       # the BRN; None → the paper's (BRNConfig(frames=brn_frames)), or the run's
    apn: APNConfig | None = None       # the APN; None → policy_apn()
    # resolved by the stage before the run directory is written (config.json holds them):
    model: EnsembleConfig | None = None               # the whole policy, the frozen networks' configs included
    sources: dict[str, Any] = field(default_factory=dict)   # runs, weight digests, caches and keys used

    def __post_init__(self) -> None:
        if isinstance(self.train, Mapping):
            self.train = TrainConfig.from_dict(self.train)
        check_options(self, combo=Choice(COMBOS), merge=Choice(MERGE_KINDS), which=Choice(WHICH),
                      cache_dtype=Choice(VECTOR_DTYPES), brn_frames=Int(1, 16), frame_skip=Int(0, 1000))
        for name in ("mpn", "dpn", "mpn_cache", "dpn_cache", "init_brn", "freeze_brn", "brn_cache"):
            setattr(self, name, str(getattr(self, name) or ""))
        uses = _uses(self.combo)
        for name in _OPTIONS:
            if getattr(self, name) and not uses[name.split("_")[0]]:
                raise ConfigError(f"--{name.replace('_', '-')}: the combination {self.combo} does not use the "
                                  f"{name.split('_')[0].upper()}")
        if self.init_brn and self.freeze_brn:
            raise ConfigError("--init-brn/--freeze-brn: give one (warm-start the BRN, or freeze it)")
        if self.brn_cache and not self.freeze_brn:
            raise ConfigError("--brn-cache: only with --freeze-brn (a trained BRN reads the images)")
        try:
            if isinstance(self.brn, Mapping):
                self.brn = BRNConfig.from_dict(dict(self.brn))
            if isinstance(self.apn, Mapping):
                self.apn = APNConfig.from_dict(dict(self.apn))
            if isinstance(self.model, Mapping):
                self.model = EnsembleConfig.from_dict(dict(self.model))
        except ValueError as e:
            raise ConfigError(f"train-apn: {e}") from e
        if self.apn is None:
            self.apn = policy_apn()
        if self.brn is not None and self.brn.frames != self.brn_frames:
            raise ConfigError(f"--brn-frames {self.brn_frames}: the BRN config stacks {self.brn.frames} frame(s)")

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["train"] = self.train.to_dict()
        for name in ("brn", "apn", "model"):
            d[name] = None if d[name] is None else d[name].to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainAPNConfig":
        refuse_unknown_options(cls, d, "train-apn")
        return cls(**dict(d))


def _relative(path: Path, dataset: Path) -> str:
    try:
        return Path(path).resolve().relative_to(dataset.resolve()).as_posix()
    except ValueError:
        return str(Path(path).resolve())


class APNStage(Stage):
    """The policy on the training core (:class:`~pipelines.train.loop.Stage`)."""

    name = "train-apn"
    network = "ensemble"
    curve_panels = (("w5_l1", "w10_l1"), ("w5_epe", "w10_epe"), ("speed_mae",))

    def __init__(self, cfg: TrainAPNConfig) -> None:
        super().__init__(cfg)
        self.stores: dict[str, VectorStore] = {}        # model → its cache, opened in check_data
        self.frozen: dict[str, FrozenNetwork] = {}      # model → the network the cache was made with
        self.init: nn.Module | None = None              # the BRN to warm-start from

    # -- resolving the sources (before any loader starts and before config.json is written) --
    def check_data(self) -> None:
        cfg, t = self.cfg, self.train
        dataset = Path(t.dataset)
        if "://" in t.dataset or not (dataset / INDEX_FILE).is_file():
            raise ConfigError(f"{t.dataset}: train-apn reads its caches beside the shards; give a local dataset")
        index = load_index(dataset)
        pre = gray(t.size)
        uses = _uses(cfg.combo)
        sources: dict[str, Any] = {}
        for model in ("mpn", "dpn"):
            if uses[model]:
                store, net = open_frozen_cache(dataset, model, pre, cfg.cache_dtype, index,
                                               run=getattr(cfg, model) or None, which=cfg.which,
                                               cache_dir=getattr(cfg, f"{model}_cache") or None)
                self.stores[model], self.frozen[model] = store, net
                sources[model] = self._source(net, store, dataset)
        brn = self._resolve_brn(dataset, index, sources)
        mpn, frozen_brn = self.frozen.get("mpn"), self.frozen.get("brn")
        natural = mpn.frame_skip if mpn else (frozen_brn.frame_skip if frozen_brn else 1)
        skip = cfg.frame_skip or natural
        if brn.frames > 1:           # stacked frames: their spacing must be the one the other networks read
            for what, net in (("the MPN's window", mpn), ("the frozen BRN's cache", frozen_brn)):
                if net is not None and net.frame_skip != skip:
                    raise ConfigError(f"--frame-skip {skip}: {what} has frames {net.frame_skip} apart (one image "
                                      f"window serves every network in closed loop)")
        if mpn is not None and brn.frames > mpn.history:
            raise ConfigError(f"--brn-frames {brn.frames}: more than the MPN's window of {mpn.history} frames "
                              f"(one image window serves both in closed loop)")
        cfg.frame_skip = skip
        # what the closed loop must present the policy with, so the run drives without its dataset
        sources["inputs"] = {**dataset_inputs(index, dataset / INDEX_FILE), "preprocess": gray(t.size).to_dict()}
        sources["window"] = ({"history": mpn.history, "frame_skip": mpn.frame_skip} if mpn else
                             {"history": brn.frames, "frame_skip": skip})
        try:
            cfg.model = EnsembleConfig.for_combo(
                cfg.combo, cfg.merge, image_size=t.size, brn=brn, apn=cfg.apn, freeze_brn=bool(cfg.freeze_brn),
                **{m: net.module.cfg for m, net in self.frozen.items() if m in ("mpn", "dpn")})
        except ValueError as e:
            raise ConfigError(f"train-apn: {e}") from e
        cfg.sources = sources

    def input_paths(self) -> dict[str, Path | str]:
        """The runs and caches the policy is made from: those given and those the caches' manifests led to."""
        cfg = self.cfg
        paths: dict[str, Path | str] = {f"--{name.replace('_', '-')} {getattr(cfg, name)}": getattr(cfg, name)
                                        for name in (*_OPTIONS, "init_brn", "freeze_brn", "brn_cache")
                                        if getattr(cfg, name)}
        for model, net in self.frozen.items():
            if net.run:
                paths[f"the {model.upper()} run {net.run}"] = net.run
        for model, store in self.stores.items():
            paths[f"the {model.upper()} cache {store.cache_dir}"] = store.cache_dir
        return paths

    def _source(self, net: FrozenNetwork, store: VectorStore | None, dataset: Path) -> dict[str, Any]:
        out: dict[str, Any] = {"run": net.run, "which": net.which, "step": net.step, "weights": net.weights}
        if store is not None:
            out.update(cache=_relative(store.cache_dir, dataset), cache_key=store.key,
                       window={"history": net.history, "frame_skip": net.frame_skip})
        return out

    def _resolve_brn(self, dataset: Path, index: Mapping[str, Any], sources: dict[str, Any]) -> BRNConfig:
        cfg, t = self.cfg, self.train
        if cfg.freeze_brn:
            store, net = open_frozen_cache(dataset, "brn", gray(t.size), cfg.cache_dtype, index, run=cfg.freeze_brn,
                                           which=cfg.which, cache_dir=cfg.brn_cache or None)
            self.stores["brn"], self.frozen["brn"] = store, net
            sources["brn"] = {"mode": "frozen", **self._source(net, store, dataset)}
            theirs = net.module.cfg
        elif cfg.init_brn:
            name, ens, _ = load_network(cfg.init_brn, cfg.which)
            if name != "ensemble":
                raise CheckpointError(f"{cfg.init_brn}: holds a {name} network; --init-brn needs a train-apn run "
                                      f"(a BRN-only policy, --combo brn)")
            self.init = ens.brn
            sources["brn"] = {"mode": "init", "run": str(Path(cfg.init_brn).resolve()), "which": cfg.which,
                              "weights": tensor_digest(ens.brn.state_dict())}
            theirs = ens.brn.cfg
        else:
            sources["brn"] = {"mode": "trained"}
            return cfg.brn or BRNConfig(frames=cfg.brn_frames)
        where = cfg.freeze_brn or cfg.init_brn
        if cfg.brn is not None and cfg.brn.to_dict() != theirs.to_dict():
            raise ConfigError(f"--brn-*: the BRN of {where} is {theirs.to_dict()}, this run asks for "
                              f"{cfg.brn.to_dict()}")
        if cfg.brn_frames not in (1, theirs.frames):          # 1: the default, taken from the run
            raise ConfigError(f"--brn-frames {cfg.brn_frames}: the BRN of {where} stacks {theirs.frames} frame(s)")
        cfg.brn_frames = theirs.frames
        return BRNConfig.from_dict(theirs.to_dict())

    # -- what to build --
    def build_model(self) -> nn.Module:
        ens = Ensemble(self.cfg.model)
        for model, net in self.frozen.items():           # the frozen networks' own weights: a self-contained run
            getattr(ens, model).load_state_dict(net.module.state_dict())
        if self.init is not None:
            ens.brn.load_state_dict(self.init.state_dict())
        return ens

    def model_config(self) -> dict[str, Any]:
        return self.cfg.model.to_dict()

    def side_data(self, split: str) -> dict[str, Any]:
        return {f: store.side(f) for model, store in self.stores.items() for f in FIELDS[model]}

    def loader_config(self, split: str, training: bool) -> LoaderConfig:
        t, cfg = self.train, self.cfg
        images = not cfg.freeze_brn
        return policy_loader_config(t.dataset, split, t.size, history=cfg.brn_frames if images else 1,
                                    frame_skip=cfg.frame_skip, images=images, pad_history=True,
                                    batch_size=t.batch_size, workers=t.workers, seed=t.seed, shuffle=training,
                                    cache_dir=t.cache_dir)

    # -- a step --
    def inputs(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        out = policy_inputs(batch)
        for model in self.stores:
            for f in FIELDS[model]:
                out[f] = batch[f][:, -1]                 # (B, L, D) → the current frame's (B, D)
        return out

    def _forward(self, model: nn.Module, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        given = {k: inputs[k] for k in (IMAGES, *(f for m in self.stores for f in FIELDS[m])) if k in inputs}
        return model(given, None, inputs["command"], inputs["measured_speed"])

    def _terms(self, model: nn.Module, out: Mapping[str, torch.Tensor], inputs: Mapping[str, torch.Tensor]
               ) -> dict[str, torch.Tensor]:
        apn = unwrap(model).apn
        speed = inputs["speed"] if apn.cfg.speed_head else None
        return apn.loss(dict(out), inputs["waypoints"], inputs["valid"], speed, command=inputs["command"],
                        branch_waypoints=inputs.get("branch_waypoints"), branch_valid=inputs.get("branch_valid"))

    def loss(self, model: nn.Module, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self._terms(model, self._forward(model, inputs), inputs)

    def val_begin(self, device: torch.device) -> dict[str, torch.Tensor]:
        return openloop_begin(device)

    def val_step(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], acc: dict[str, torch.Tensor]) -> None:
        out = self._forward(model, inputs)
        terms = self._terms(model, out, inputs)
        n = torch.tensor(float(inputs["command"].shape[0]), device=terms["total"].device)
        for name, value in terms.items():
            acc[f"loss.{name}"] = acc.get(f"loss.{name}", torch.zeros((), device=n.device)) + value.detach().float() * n
        acc["loss.count"] = acc.get("loss.count", torch.zeros((), device=n.device)) + n
        openloop_add(acc, out["waypoints"], inputs["waypoints"], inputs["valid"], inputs["command"],
                     out.get("speed"), inputs["speed"])

    def val_end(self, acc: Mapping[str, torch.Tensor]) -> dict[str, Any]:
        return {**super().val_end(acc), **flat_metrics(openloop_end(acc))}


def run(cfg: TrainAPNConfig, progress: Any = None, on_step: Any = None) -> TrainSummary:
    """Train the policy as ``cfg`` says into ``cfg.train.out`` (see :func:`pipelines.train.loop.train`)."""
    return train(APNStage(cfg), progress=progress, on_step=on_step)
