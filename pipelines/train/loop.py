"""The training loop every stage shares: the :class:`Stage` interface and :func:`train`.

A stage says what to build and how to score it (network, loader configs through the adapter,
``inputs``, ``loss``, validation accumulators, per-validation pictures); :func:`train` does the rest
the same way for all of them: the run directory, seeding, the device, DDP, the optimiser and
schedule, the step (autocast, clipping, the non-finite check), logging, validation, checkpoints
with exact resume, early stopping, curves and the summary (``docs/training.md``).

Exact resume: the loop's state after step S is (weights, optimiser, scheduler, scaler, every rank's
generator states, every rank's loader position, the loop's own counters); a checkpoint holds all
of it, and validation and checkpoints happen at fixed points of the step sequence (after the step
that completes an epoch, or every N steps), so a run resumed from S performs exactly the steps S+1…
of an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import math
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import torch
from torch import nn

from datakit.errors import CheckpointError, ConfigError, TrainingError
from datakit.load import KEY, Loader, LoaderConfig
from datakit.logs import logs_summary
from datakit.outputs import remove_own
from datakit.safejson import jsonable, write_json_atomic
from pipelines.common.checkpoint import (
    MODEL_FILE,
    TRAINER_FILE,
    load_model_state,
    load_payload,
    prune_checkpoints,
    read_meta,
    read_pointer,
    remove_checkpoints_after,
    save_checkpoint,
    write_pointer,
)
from pipelines.common.curves import draw_curves
from pipelines.common.device import autocast, resolve_device, rng_state, seed_everything, set_rng_state, set_threads
from pipelines.common.distributed import (
    DistContext,
    all_gather_objects,
    all_reduce_sum,
    init_distributed,
    run_on_main,
    shutdown,
    unwrap,
    wrap_model,
)
from pipelines.common.rundir import MetricsLog, RunDir, dataset_identity, prepare_run_dir
from pipelines.train.config import MUTABLE, TrainConfig

__all__ = ["Stage", "TrainSummary", "train", "Progress"]

#: ``progress(step=, total=, epoch=, loss=, samples=)`` — called on rank 0 after every step (``loss``: the
#: last logged mean of ``total``; ``samples``: windows trained on so far, over all ranks).
Progress = Callable[..., None]


# ---- the stage interface ----------------------------------------------------------------------------

class Stage:
    """What a training stage plugs into :func:`train`. Subclass it and fill in the abstract methods.

    Attributes:
        name: the stage marker written to ``config.json`` (``"train-mpn"``); a resume checks it.
        network: the network's name in ``models.NETWORKS``; checkpoints record it.
        curve_panels: groups of validation metric names, one ``curves.png`` panel each.
        cfg: the stage config: a dataclass with a ``train`` field (:class:`TrainConfig`) and ``to_dict()``.
    """

    name: str = ""
    network: str = ""
    curve_panels: tuple[tuple[str, ...], ...] = ()

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg

    @property
    def train(self) -> TrainConfig:
        return self.cfg.train

    # -- what to build --
    def build_model(self) -> nn.Module:
        """The network to train, freshly initialised (from the global torch generator, seeded by the loop)."""
        raise NotImplementedError

    def model_config(self) -> dict[str, Any]:
        """The network's ``cfg.to_dict()`` (stored in every checkpoint: later stages rebuild it from that)."""
        raise NotImplementedError

    def loader_config(self, split: str, training: bool) -> LoaderConfig:
        """The loader of ``split`` (through ``pipelines.common.adapter``); ``training`` shuffles."""
        raise NotImplementedError

    def check_data(self) -> None:
        """Refuse a dataset the stage cannot train on, before any loader starts (default: nothing to check)."""

    def input_paths(self) -> dict[str, Path | str]:
        """Every path besides the dataset the stage reads, by how the user named it (called after
        :meth:`check_data`); the run directory may not be, hold or lie inside any of them (default: none)."""
        return {}

    def side_data(self, split: str) -> dict[str, Any]:
        """Named ``SideData`` stores joined into the batches of ``split`` by sample key (the embedding cache;
        called after :meth:`check_data`); default: none."""
        return {}

    # -- a step --
    def inputs(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """The network's inputs and targets from a loader batch whose tensors are already on the device."""
        raise NotImplementedError

    def loss(self, model: nn.Module, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Forward ``model`` (maybe DDP-wrapped: call it, use ``unwrap(model)`` for other methods) and return the
        loss terms by name, scalars, with the optimised one as ``"total"``."""
        raise NotImplementedError

    # -- validation: sums per rank, added over ranks by the loop, then turned into metrics --
    def val_begin(self, device: torch.device) -> dict[str, torch.Tensor]:
        """Fresh accumulators (tensors of sums on ``device``); the default sums the loss terms."""
        return {}

    def val_step(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], acc: dict[str, torch.Tensor]) -> None:
        """Add one batch to ``acc`` (``model`` is unwrapped, in eval mode, under no_grad); default: loss terms."""
        terms = self.loss(model, inputs)
        n = torch.tensor(float(_batch_size(inputs)), device=terms["total"].device)
        for name, value in terms.items():
            key = f"loss.{name}"
            acc[key] = acc.get(key, torch.zeros((), device=n.device)) + value.detach().float() * n
        acc["loss.count"] = acc.get("loss.count", torch.zeros((), device=n.device)) + n

    def val_end(self, acc: Mapping[str, torch.Tensor]) -> dict[str, Any]:
        """Metrics from the summed accumulators; must hold ``"total"`` (the validation loss)."""
        count = float(acc["loss.count"])
        return {k[5:]: float(v) / max(count, 1.0) for k, v in acc.items()
                if k.startswith("loss.") and k != "loss.count"}

    def artifacts(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], run: RunDir, step: int) -> None:
        """Per-validation pictures from the first validation batch (rank 0; default: none)."""


_SAMPLE_ROWS = 16          # validation batches whose first window may appear in the stage's pictures


def _batch_size(inputs: Mapping[str, torch.Tensor]) -> int:
    return next(int(v.shape[0]) for v in inputs.values() if isinstance(v, torch.Tensor) and v.dim())


# ---- the summary ----------------------------------------------------------------------------------

@dataclass
class TrainSummary:
    """What ``summary.json`` holds; ``line()`` is the command's last line."""

    stage: str
    network: str
    out: str
    steps: int
    epochs: float
    stopped: str
    samples_per_s: float               # over the training loop of this session (validation excluded)
    steady_samples_per_s: float        # the same without the first step (loader start-up, first allocations)
    seconds: float
    final: dict[str, Any] = field(default_factory=dict)
    best: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, Any] = field(default_factory=dict)
    world_size: int = 1
    device: str = "cpu"
    parameters: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def line(self) -> str:
        val = ""
        if self.final.get("val"):
            val = f"; val loss {self.final['val']['total']:.4g} at step {self.final['step']}"
        if self.best.get("val_loss") is not None:
            val += f", best {self.best['val_loss']:.4g} at step {self.best['step']}"
        return (f"{self.stage}: {self.steps:,} steps ({self.epochs:.3g} epochs, {self.stopped}) in "
                f"{self.seconds:,.0f} s, {self.samples_per_s:,.1f} samples/s{val} → {self.out}")


# ---- the loop ---------------------------------------------------------------------------------------

@dataclass
class _State:
    """The loop's own counters (checkpointed with the modules)."""

    step: int = 0
    best_val: float = math.inf
    best_step: int = -1
    scheduled_best: float = math.inf
    bad_validations: int = 0
    last_val_step: int = -1
    last_val: dict[str, Any] = field(default_factory=dict)
    samples: int = 0


class _Schedule:
    """The learning-rate schedule: per step (constant, cosine to 0 at the last step) or per validation (plateau)."""

    def __init__(self, opt: torch.optim.Optimizer, cfg: TrainConfig, total: int) -> None:
        self.kind = cfg.schedule
        self.total = max(total, 1)
        if self.kind == "plateau":
            self.sched: Any = torch.optim.lr_scheduler.ReduceLROnPlateau(
                opt, mode="min", factor=cfg.plateau_factor, patience=cfg.plateau_patience, threshold=0.0)
        elif self.kind == "cosine":
            self.sched = torch.optim.lr_scheduler.LambdaLR(
                opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, self.total) / self.total)))
        else:
            self.sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
        self.opt = opt

    def after_step(self) -> None:
        if self.kind != "plateau":
            self.sched.step()

    def after_validation(self, loss: float) -> None:
        if self.kind == "plateau":
            self.sched.step(loss)

    @property
    def lr(self) -> float:
        return float(self.opt.param_groups[0]["lr"])


def _optimizer(cfg: TrainConfig, params: Iterator[nn.Parameter]) -> torch.optim.Optimizer:
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    return cls(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Every tensor of a loader batch on ``device`` (non-blocking: batches are pinned on CUDA)."""
    if device.type == "cpu":
        return dict(batch)
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


class _Trainer:
    """One training run of one stage on this process (one rank of DDP): :meth:`setup` builds the device, the
    loaders, the run directory, the model, the optimiser and schedule (and restores them on ``--resume``);
    :meth:`fit` runs the steps, validations and checkpoints to the end and returns the summary.

    Attributes set by :meth:`setup` (declared here, so the class reads in one place): ``device``, the
    ``train_loader`` (one endless stream over the epochs) and ``val_loader``, ``doc`` (the run's config.json),
    ``parameters`` (count), ``model`` (DDP-wrapped on several ranks) and ``net`` (the bare network),
    ``trainable``, ``opt``, ``total`` (steps of the whole run), ``schedule`` and ``scaler``. The ``_``
    counters are :meth:`fit`'s: time and samples since the run (re)started, the loss terms accumulated since
    the last metrics line.
    """

    def __init__(self, stage: Stage, ctx: DistContext, progress: Progress | None,
                 on_step: Callable[[int, nn.Module], None] | None) -> None:
        self.stage, self.cfg, self.ctx = stage, stage.train, ctx
        self.progress, self.on_step = progress, on_step
        self.run = RunDir(Path(self.cfg.out))
        self.metrics = MetricsLog(self.run.metrics)
        self.state = _State()
        self.lock = ExitStack()          # rank 0 holds the run directory's output lock until close()
        self.timings: dict[str, Any] = {"train_s": 0.0, "val_s": 0.0, "checkpoint_s": [], "setup_s": 0.0,
                                        "val_cpu_s": 0.0}
        # set by setup()
        self.device: torch.device
        self.train_loader: Loader
        self.val_loader: Loader
        self.doc: dict[str, Any]
        self.parameters: int
        self.model: nn.Module
        self.net: nn.Module
        self.trainable: list[nn.Parameter]
        self.opt: torch.optim.Optimizer
        self.total: int
        self.schedule: _Schedule
        self.scaler: torch.amp.GradScaler
        # fit()'s counters
        self._t_start = self._cpu_start = 0.0                    # s, perf_counter / process_time at the start
        self._first_step_s: float | None = None                  # s to the first step (setup, first batch)
        self._first_step_cpu_s = 0.0
        self._first_samples = 0
        self._acc: dict[str, torch.Tensor] = {}                  # loss terms summed since the last log line
        self._acc_steps, self._log_t, self._log_samples = 0, 0.0, 0
        self._session_samples = 0                                # samples trained since this process started
        self._last_loss, self._last_rate = math.nan, 0.0

    # -- setup: run dir, data, model, optimiser, resume --
    def setup(self) -> None:
        """Device, data and model checks first (they write nothing), then the run directory, then the rest."""
        t0 = time.perf_counter()
        cfg, stage = self.cfg, self.stage
        self.device = resolve_device(cfg.device, self.ctx.local_rank)
        dataset_identity(cfg.dataset, cfg.cache_dir)          # a missing dataset is named before anything else
        seed_everything(cfg.seed)
        stage.check_data()
        # One endless stream over the epochs (the workers prefetch across epoch ends instead of stalling
        # there); the loop finds each epoch's end from the loader's position.
        train_cfg = dataclasses.replace(stage.loader_config("train", training=True), infinite=True)
        self.train_loader = Loader(self._loader_cfg(train_cfg), side=stage.side_data("train"))
        self.val_loader = Loader(self._loader_cfg(stage.loader_config(cfg.val_split, training=False)),
                                 side=stage.side_data(cfg.val_split))
        self.doc = run_on_main(lambda: prepare_run_dir(
            Path(cfg.out), stage=stage.name, config=stage.cfg.to_dict(), dataset=cfg.dataset,
            cache_dir=cfg.cache_dir, resume=cfg.resume, overwrite=cfg.overwrite, world_size=self.ctx.world_size,
            mutable=MUTABLE, inputs=stage.input_paths(), lock=self.lock))
        model = stage.build_model().to(self.device)
        self.parameters = sum(p.numel() for p in model.parameters())
        self.model = wrap_model(model, self.ctx, self.device)
        self.net = unwrap(self.model)
        # frozen parts (the policy's MPN/DPN, a frozen BRN) have requires_grad False: not the optimiser's
        self.trainable = [p for p in self.net.parameters() if p.requires_grad]
        self.opt = _optimizer(cfg, iter(self.trainable))
        self.total = cfg.epochs * len(self.train_loader)
        if cfg.max_steps:
            self.total = min(self.total, cfg.max_steps)
        self.schedule = _Schedule(self.opt, cfg, self.total)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=False)   # bf16 needs no loss scaling
        if cfg.resume:
            self._resume()
        if cfg.tensorboard and self.ctx.main:
            from pipelines.common.tensorboard import TensorBoardLog

            self.metrics.mirror = TensorBoardLog(self.run.root, purge_step=self.state.step + 1 if cfg.resume else None)
        self.timings["setup_s"] = time.perf_counter() - t0

    def _loader_cfg(self, lc: LoaderConfig) -> LoaderConfig:
        return dataclasses.replace(lc, pin_memory=self.device.type == "cuda") if self.device.type == "cuda" else lc

    def _resume(self) -> None:
        step_dir = read_pointer(self.run, "latest")
        assert step_dir is not None
        meta = read_meta(step_dir)
        if meta.get("network") != self.stage.network:
            raise CheckpointError(f"{step_dir / MODEL_FILE}: a checkpoint of a {meta.get('network')}, this stage "
                                  f"trains a {self.stage.network}")
        if meta.get("world_size") != self.ctx.world_size:
            raise ConfigError(f"{step_dir}: written by {meta.get('world_size')} process(es), this run has "
                              f"{self.ctx.world_size}; resume with the same number of processes")
        load_model_state(self.net, load_payload(step_dir, MODEL_FILE, meta), step_dir / MODEL_FILE,
                         network=self.stage.network, config=self.stage.model_config())
        tr = load_payload(step_dir, TRAINER_FILE, meta)
        where = step_dir / TRAINER_FILE
        try:
            self.opt.load_state_dict(tr["optimizer"])
            self.schedule.sched.load_state_dict(tr["scheduler"])
            self.scaler.load_state_dict(tr["scaler"])
            self.state = _State(**tr["trainer"])
            self.train_loader.load_state_dict(tr["loader"][self.ctx.rank])
            rng = tr["rng"][self.ctx.rank]
        except (KeyError, IndexError, TypeError, ValueError) as e:
            raise CheckpointError(f"{where}: does not fit this run ({type(e).__name__}: {e})") from e
        if int(tr["step"]) != self.state.step:
            raise CheckpointError(f"{where}: step {tr['step']} disagrees with the loop state {self.state.step}")

        def tidy() -> None:          # what an interrupted pass wrote after this checkpoint is replayed
            self.metrics.truncate_after(self.state.step)
            remove_checkpoints_after(self.run, self.state.step, self.doc["run_id"])
            if self.run.samples.is_dir():
                for p in self.run.samples.iterdir():
                    if p.suffix == ".png" and p.stem[:5] == "step-" and p.stem[5:].isdigit() \
                            and int(p.stem[5:]) > self.state.step:
                        remove_own(p)
            best = self.run.step_dir(self.state.best_step)
            if self.state.best_step >= 0 and best.is_dir():
                write_pointer(self.run.best, best, step=self.state.best_step, val_loss=self.state.best_val)
            else:        # pruned by the interrupted pass after a later best: back when the replay reaches it
                remove_own(self.run.best)

        run_on_main(tidy)
        set_rng_state(rng)

    # -- the loop --
    def fit(self) -> TrainSummary:
        stopped = "epochs" if self.total == self.cfg.epochs * len(self.train_loader) else "max_steps"
        t_start = self._t_start = time.perf_counter()
        cpu_start = self._cpu_start = time.process_time()
        self._first_step_s: float | None = None
        self._first_step_cpu_s = 0.0
        self._first_samples = 0
        self._acc: dict[str, torch.Tensor] = {}
        self._acc_steps, self._log_t, self._log_samples = 0, time.perf_counter(), 0
        self._session_samples = 0
        self._last_loss, self._last_rate = math.nan, 0.0
        early = False
        epoch = self.train_loader.epoch
        if self.state.step < self.total:
            for batch in self.train_loader:                 # endless: stops here, at the last step
                self._step(batch, epoch)
                done = self.train_loader.epoch != epoch
                early = self._after_step(epoch, epoch_done=done)
                if early or self.state.step >= self.total:
                    break
                epoch = self.train_loader.epoch
        if early:
            stopped = f"early stop: {self.cfg.early_stop} validations without improvement"
        self.timings["train_s"] = time.perf_counter() - t_start - self.timings["val_s"]
        self.timings["train_cpu_s"] = time.process_time() - cpu_start - self.timings["val_cpu_s"]
        return self._finish(stopped, time.perf_counter() - t_start)

    def _after_step(self, epoch: int, epoch_done: bool) -> bool:
        """Log, validate and checkpoint at the fixed points of the step sequence; True when early stopping."""
        cfg, step = self.cfg, self.state.step
        last = step >= self.total
        scheduled = (step % cfg.val_every == 0) if cfg.val_every else epoch_done
        # A checkpoint at the step that ends an epoch waits for that epoch's validation: a resume from
        # it must find the validation (and the plateau schedule's step) done.
        save = scheduled or last or bool(cfg.checkpoint_every and step % cfg.checkpoint_every == 0
                                         and not (epoch_done and not cfg.val_every))
        if save or step % cfg.log_every == 0:      # log lines end where checkpoints are: resumed logs match too
            self._log(epoch)
        early = self._validate(epoch, scheduled) if (scheduled or last) else False
        if save:
            self._checkpoint(epoch)
            self._log_t = time.perf_counter()
        return early

    def _step(self, batch: Mapping[str, Any], epoch: int) -> None:
        self.model.train()
        inputs = self.stage.inputs(_to_device(batch, self.device))
        with autocast(self.device):
            terms = self.stage.loss(self.model, inputs)
        total = terms["total"]
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        self.scaler.unscale_(self.opt)
        clip = self.cfg.grad_clip if self.cfg.grad_clip > 0 else math.inf
        gnorm = torch.nn.utils.clip_grad_norm_(self.trainable, clip)
        if not bool(torch.isfinite(total.detach()) & torch.isfinite(gnorm)):
            self._non_finite(terms, gnorm, batch, epoch)
        self.scaler.step(self.opt)
        self.scaler.update()
        self.schedule.after_step()
        self.state.step += 1
        n = len(batch[KEY]) * self.ctx.world_size
        self.state.samples += n
        self._session_samples += n
        if self._first_step_s is None:          # loader start-up and first-step allocations, for steady rates
            self._first_step_s, self._first_samples = time.perf_counter() - self._t_start, n
            self._first_step_cpu_s = time.process_time() - self._cpu_start
        self._log_samples += n
        for name, value in terms.items():
            self._acc[name] = self._acc.get(name, 0.0) + value.detach().float()
        self._acc_steps += 1
        if self.on_step is not None:
            self.on_step(self.state.step, self.net)
        if self.progress is not None and self.ctx.main:
            self.progress(step=self.state.step, total=self.total, epoch=epoch, loss=self._last_loss,
                          samples=self.state.samples)

    def _non_finite(self, terms: Mapping[str, torch.Tensor], gnorm: torch.Tensor, batch: Mapping[str, Any],
                    epoch: int) -> None:
        """Stop on a non-finite loss or gradient, naming the step, the terms and the windows of the batch."""
        mine = (bool(torch.isfinite(terms["total"].detach())), list(batch[KEY]))
        ranks = all_gather_objects(mine)          # every rank is here: the gradient norm is global
        bad = [keys for finite, keys in ranks if not finite] or [keys for _, keys in ranks]
        keys = [k for ks in bad for k in ks]
        shown = ", ".join(keys[:8]) + (f", … ({len(keys)} windows)" if len(keys) > 8 else "")
        values = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in terms.items())
        prev = read_pointer(self.run, "latest", missing_ok=True)
        kept = f"the last good checkpoint is {prev.relative_to(self.run.root)}" if prev else "no checkpoint was written"
        what = "the loss" if not all(f for f, _ in ranks) else "the gradient"
        raise TrainingError(f"step {self.state.step + 1} (epoch {epoch}): {what} is not finite ({values}; gradient "
                            f"norm {float(gnorm):.4g}); batch windows {shown}; {kept} — lower --lr or set "
                            f"--grad-clip")

    def _log(self, epoch: int) -> None:
        if not self._acc_steps:
            return
        names = sorted(self._acc)
        means = torch.stack([torch.as_tensor(self._acc[k]) for k in names]) / self._acc_steps
        means = (all_reduce_sum(means.cpu()) / self.ctx.world_size).tolist()
        now = time.perf_counter()
        rate = self._log_samples / max(now - self._log_t, 1e-9)
        record = {"split": "train", "step": self.state.step, "epoch": epoch, **dict(zip(names, means)),
                  "lr": self.schedule.lr, "samples_per_s": round(rate, 2)}
        self._last_loss, self._last_rate = record["total"], rate
        if self.ctx.main:
            self.metrics.append(jsonable(record))
        self._acc, self._acc_steps, self._log_t, self._log_samples = {}, 0, now, 0

    def _validate(self, epoch: int, scheduled: bool) -> bool:
        """Validate on the whole split, log, draw; returns True when early stopping says stop.

        Only ``scheduled`` validations (every epoch / every N steps) step the plateau schedule and the
        early-stopping count; the extra one at a ``--max-steps`` stop only logs and may become the best,
        so a run stopped there and resumed trains exactly as one that never stopped.
        """
        t0, c0 = time.perf_counter(), time.process_time()
        self.net.eval()
        acc = self.stage.val_begin(self.device)
        first, rows = None, []
        with torch.no_grad(), autocast(self.device):
            for batch in self.val_loader:
                inputs = self.stage.inputs(_to_device(batch, self.device))
                self.stage.val_step(self.net, inputs, acc)
                first = inputs if first is None else first
                if len(rows) < _SAMPLE_ROWS:      # fixed pictures spread over the split: row 0 of each batch
                    rows.append({k: v[:1] for k, v in inputs.items() if isinstance(v, torch.Tensor)})
        if len(rows) >= 4:
            first = {k: torch.cat([r[k] for r in rows]) for k in rows[0]}
        names = sorted(acc)
        for k in names:                     # sums over every rank's share of the split
            acc[k] = all_reduce_sum(acc[k].double().cpu())     # float64: pixel counts stay exact
        metrics = self.stage.val_end(acc)
        loss = float(metrics["total"])
        s = self.state
        improved = loss < s.best_val - self.cfg.min_delta
        if improved:
            s.best_val, s.best_step = loss, s.step
        if scheduled:               # early stopping counts against scheduled validations only
            if loss < s.scheduled_best - self.cfg.min_delta:
                s.scheduled_best, s.bad_validations = loss, 0
            else:
                s.bad_validations += 1
            self.schedule.after_validation(loss)
        s.last_val_step, s.last_val = s.step, jsonable(metrics)
        if self.ctx.main:
            self.metrics.append(jsonable({"split": "val", "step": s.step, "epoch": epoch, **metrics}))
            if first is not None:
                self.run.samples.mkdir(exist_ok=True)
                self.stage.artifacts(self.net, first, self.run, s.step)
            draw_curves(self.run.metrics, self.run.curves, self.stage.curve_panels,
                        title=f"{self.stage.name} — {self.run.root.name}")
        self.net.train()
        self.timings["val_s"] += time.perf_counter() - t0
        self.timings["val_cpu_s"] += time.process_time() - c0
        return bool(scheduled and self.cfg.early_stop and s.bad_validations >= self.cfg.early_stop)

    def _checkpoint(self, epoch: int) -> None:
        t0 = time.perf_counter()
        rng = all_gather_objects(rng_state())
        loaders = all_gather_objects(self.train_loader.state_dict())
        s = self.state

        def save() -> None:
            trainer = {"step": s.step, "epoch": self.train_loader.epoch, "optimizer": self.opt.state_dict(),
                       "scheduler": self.schedule.sched.state_dict(), "scaler": self.scaler.state_dict(),
                       "rng": rng, "loader": loaders, "trainer": dataclasses.asdict(s)}
            model = {"network": self.stage.network, "config": self.stage.model_config(),
                     "state_dict": self.net.state_dict()}
            meta = {"run_id": self.doc["run_id"], "stage": self.stage.name, "network": self.stage.network,
                    "epoch": self.train_loader.epoch, "world_size": self.ctx.world_size}
            if s.last_val_step == s.step:
                meta["val_loss"] = s.last_val.get("total")
            folder = save_checkpoint(self.run, step=s.step, model=model, trainer=trainer, meta=meta)
            if s.best_step == s.step:
                write_pointer(self.run.best, folder, step=s.step, val_loss=s.best_val)
            best = read_pointer(self.run, "best", missing_ok=True)
            prune_checkpoints(self.run, self.cfg.keep, self.doc["run_id"], protect=(best, folder))

        run_on_main(save)
        self.timings["checkpoint_s"].append(time.perf_counter() - t0)

    def _finish(self, stopped: str, seconds: float) -> TrainSummary:
        s, t = self.state, self.timings
        ck = t["checkpoint_s"]
        timings = {"setup_s": round(t["setup_s"], 3), "train_s": round(t["train_s"], 3), "val_s": round(t["val_s"], 3),
                   "first_step_s": round(self._first_step_s, 3) if self._first_step_s is not None else None,
                   # CPU seconds of this process (not its loader workers): a rate that other jobs disturb less
                   "train_cpu_s": round(t["train_cpu_s"], 3), "first_step_cpu_s": round(self._first_step_cpu_s, 3),
                   "checkpoints": len(ck), "checkpoint_mean_s": round(sum(ck) / len(ck), 4) if ck else None,
                   "checkpoint_max_s": round(max(ck), 4) if ck else None}
        best = {"step": s.best_step, "val_loss": s.best_val if math.isfinite(s.best_val) else None}
        if s.best_step >= 0:
            best["checkpoint"] = f"checkpoints/step-{s.best_step:07d}"
        summary = TrainSummary(
            stage=self.stage.name, network=self.stage.network, out=str(self.run.root), steps=s.step,
            epochs=round(s.step / max(len(self.train_loader), 1), 3), stopped=stopped,
            samples_per_s=round(self._session_samples / max(t["train_s"], 1e-9), 2),
            steady_samples_per_s=round((self._session_samples - self._first_samples)
                                       / max(t["train_s"] - (self._first_step_s or 0.0), 1e-9), 2),
            seconds=round(seconds, 2),
            final={"step": s.last_val_step, "val": s.last_val}, best=best, timings=timings,
            world_size=self.ctx.world_size, device=str(self.device), parameters=self.parameters)
        if self.ctx.main:
            write_json_atomic(self.run.summary, summary.to_dict())
        return summary

    def close(self) -> None:
        self.metrics.close()
        for name in ("train_loader", "val_loader"):
            loader = getattr(self, name, None)
            if loader is not None:
                loader.close()
        self.lock.close()


@logs_summary
def train(stage: Stage, progress: Progress | None = None,
          on_step: Callable[[int, nn.Module], None] | None = None) -> TrainSummary:
    """Train ``stage`` into its run directory (``stage.train.out``), resuming if asked; the whole run.

    Launched by ``torchrun`` (or inside an initialised ``torch.distributed`` group) it trains with DDP:
    every rank reads its own batches, gradients are averaged, rank 0 writes.

    Args:
        stage: the stage (its config carries the :class:`TrainConfig` as ``train``).
        progress: called on rank 0 after each step with ``step, total, epoch, loss, samples`` (keywords).
        on_step: called on every rank after each optimiser step with ``(step, unwrapped network)``.

    Returns:
        The summary also written to ``summary.json``.

    Raises:
        ConfigError, InputNotFoundError, OutputNotWritableError: bad options, dataset or run directory.
        CheckpointError: a resume from a missing, corrupt or foreign checkpoint; a checkpoint that cannot be saved.
        TrainingError: a non-finite loss or gradient (the last good checkpoint stays).
    """
    set_threads(stage.train.threads)
    ctx = init_distributed(stage.train.device)
    trainer = _Trainer(stage, ctx, progress, on_step)
    try:
        trainer.setup()
        return trainer.fit()
    finally:
        trainer.close()
        shutdown(ctx)
