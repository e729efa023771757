"""The run directory of a stage: its files, its ``config.json`` (with the stage marker), metrics, pointers, summary.

```
RUN/
  config.json          {"format": "datakit-run", "stage", "run_id", "config" (the resolved stage config),
                        "dataset": {"path", "index_sha256"}, "package": {"version", "git"}, "world_size", ...}
  metrics.jsonl        one JSON line per logged step and per validation (``split`` = "train" | "val")
  checkpoints/step-NNNNNNN/{model.pt, trainer.pt, meta.json}      (pipelines.common.checkpoint)
  latest               {"checkpoint": "checkpoints/step-NNNNNNN", "step"}: the newest complete checkpoint
  best                 the same for the checkpoint with the lowest validation loss (+ "val_loss")
  curves.png           losses and the stage's metrics against step (pipelines.common.curves)
  samples/step-NNNNNNN.png  the stage's per-validation pictures (if it draws any)
  summary.json         written at the end: final and best validation with their steps, timings
  eval-<split>.json    `datakit evaluate RUN`: open-loop metrics of the run's policy on a split
```
A run directory never overlaps its inputs — the dataset, and every run, checkpoint and cache the stage reads
(``datakit.outputs.check_apart``); one process writes it at a time (``datakit.outputs.output_lock``);
``--overwrite`` replaces only a directory whose ``config.json`` carries the ``datakit-run`` marker and which
holds nothing but the names above — regular files and folders, never a symbolic link — and deletes only
those. Every file here is read back through :mod:`datakit.runfiles` (bounded, checked field by field).
"""

from __future__ import annotations

import json
import math
import re
import stat
import subprocess
import time
import uuid
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from datakit.errors import CheckpointError, ConfigError, InputNotFoundError, OutputNotWritableError
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, read_bytes_limited
from datakit.outputs import (
    LOCK_FILE,
    append_bytes,
    check_apart,
    is_link,
    output_lock,
    refuse_foreign,
    remove_own,
    write_atomic,
)
from datakit.runfiles import Enum, Int, List, Num, Obj, Opt, Str, check, read_lines, read_record
from datakit.safejson import write_json_atomic
from datakit.store.index import INDEX_FILE
from datakit.store.source import DatasetSource

__all__ = ["RUN_FORMAT", "RunDir", "dataset_identity", "package_identity", "read_run_config", "RUN_CONFIG",
           "prepare_run_dir", "config_differences", "flatten", "MetricsLog", "read_metrics", "STEP_DIR", "EVAL_JSON",
           "MODEL_FILE", "TRAINER_FILE", "META_FILE", "METRICS_LINE", "SUMMARY", "MAX_SIDE_PX", "MAX_WINDOW"]

RUN_FORMAT = "datakit-run"                 # config.json marker: this directory is a datakit run
STEP_DIR = re.compile(r"^step-\d{7}$")     # checkpoints/step-NNNNNNN
MODEL_FILE = "model.pt"                    # the files of a checkpoint folder (pipelines.common.checkpoint)
TRAINER_FILE = "trainer.pt"
META_FILE = "meta.json"
_SAMPLE_PNG = re.compile(r"^step-\d{7}\.png$")
_TMP = re.compile(r"^\.tmp-.*$|.*\.tmp$|.+\.\d+\.partial$")  # atomic-write leftovers of an interrupted run
#: Largest image side (px) and window (frames) a saved stage config may ask a later stage to build: the image
#: bound is the ingest's (``Limits.max_image_pixels``), so an edited ``train.size`` cannot make a reader
#: allocate gigabytes per frame (issue 20 §3).
MAX_SIDE_PX = math.isqrt(DEFAULT_LIMITS.max_image_pixels)
MAX_WINDOW = 1024
_WINDOW = Obj(optional={"history": Int(1, MAX_WINDOW), "frame_skip": Int(1, MAX_WINDOW)})
#: What the readers of ``config.json`` rely on (``datakit.runfiles``), the sizes later stages build from bounded.
RUN_CONFIG = Obj({"format": Enum((RUN_FORMAT,)), "stage": Str(nonempty=True),
                  "config": Obj(optional={"train": Obj(optional={"size": Int(8, MAX_SIDE_PX)}),
                                          "history": Int(1, MAX_WINDOW), "frame_skip": Int(0, MAX_WINDOW),
                                          "brn_frames": Int(1, MAX_WINDOW),
                                          "sources": Obj(optional={"window": _WINDOW,
                                                                   **{m: Obj(optional={"window": _WINDOW})
                                                                      for m in ("mpn", "dpn", "brn")}})}),
                  }, {"dataset": Obj(optional={"index_sha256": Str(), "path": Str()}), "world_size": Int(1),
                      "created": Str(), "resumed": List(Str())})
#: What a resume or an overwrite also relies on.
_RESUMABLE = Obj({"run_id": Str(nonempty=True), "world_size": Int(1), "dataset": Obj({"index_sha256": Str()})})
#: What every ``metrics.jsonl`` line must be: the readers select by split and step.
METRICS_LINE = Obj({"split": Enum(("train", "val")), "step": Int(0)})
#: What the readers of a run's ``summary.json`` rely on (the grid, the report).
SUMMARY = Obj({"steps": Int(0), "epochs": Num(0), "stopped": Str(), "seconds": Num(0),
               "final": Obj(optional={"step": Int(-1), "val": Opt(Obj())}),
               "best": Obj(optional={"step": Int(-1), "val_loss": Opt(Num())})})
# what the analysis commands write into a run: evaluate RUN --split S → eval-S.json; ablate → ablation-S.{json,txt,png}
EVAL_JSON = re.compile(r"^(eval-[A-Za-z0-9_-]+\.json|ablation-[A-Za-z0-9_-]+\.(json|txt|png))$")


@dataclass(frozen=True)
class RunDir:
    """The paths of one run directory."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def latest(self) -> Path:
        return self.root / "latest"

    @property
    def best(self) -> Path:
        return self.root / "best"

    @property
    def curves(self) -> Path:
        return self.root / "curves.png"

    @property
    def samples(self) -> Path:
        return self.root / "samples"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    def step_dir(self, step: int) -> Path:
        return self.checkpoints / f"step-{step:07d}"

    def sample_png(self, step: int) -> Path:
        return self.samples / f"step-{step:07d}.png"

    def foreign(self) -> list[Path]:
        """Files and folders here that a run does not write (what ``--overwrite`` refuses to delete): anything
        not under a run's names, anything of the wrong kind under them, and every symbolic link."""
        files = {self.config, self.metrics, self.latest, self.best, self.curves, self.summary}
        found: list[Path] = []
        for p in self.root.iterdir():
            if p.name == LOCK_FILE and _regular(p):
                continue
            if p in (self.checkpoints, self.samples):
                ok = _real_dir(p)
            else:
                ok = (p in files or bool(_TMP.match(p.name)) or bool(EVAL_JSON.match(p.name))) and _regular(p)
            if not ok:
                found.append(p)
        if _real_dir(self.checkpoints):
            for p in self.checkpoints.iterdir():
                if not ((STEP_DIR.match(p.name) or _TMP.match(p.name)) and _real_dir(p)):
                    found.append(p)
                    continue
                found += [f for f in p.iterdir() if not ((f.name in _STEP_FILES or _TMP.match(f.name))
                                                         and _regular(f))]
        if _real_dir(self.samples):
            found += [p for p in self.samples.iterdir() if not ((_SAMPLE_PNG.match(p.name) or _TMP.match(p.name))
                                                                and _regular(p))]
        return found

    def remove_own(self) -> None:
        """Delete what a run writes here (after :meth:`foreign` found nothing else), never following a link."""
        for p in self.root.iterdir():
            if p.name != LOCK_FILE:
                remove_own(p)


_STEP_FILES = (MODEL_FILE, TRAINER_FILE, META_FILE)


def _regular(p: Path) -> bool:
    try:
        return stat.S_ISREG(p.lstat().st_mode)
    except OSError:
        return False


def _real_dir(p: Path) -> bool:
    try:
        return stat.S_ISDIR(p.lstat().st_mode)
    except OSError:
        return False


# ---- small JSON files -----------------------------------------------------------------------------

# ---- where the inputs and the code come from ------------------------------------------------------

def dataset_identity(dataset: str, cache_dir: str = "") -> dict[str, str]:
    """``{"path", "index_sha256"}`` of a processed dataset (a directory or an fsspec URL).

    Raises:
        InputNotFoundError: no ``index.json`` there (not a processed dataset).
    """
    import hashlib

    source = DatasetSource(str(dataset), cache_dir)
    try:
        index = source.fetch(INDEX_FILE)
        data = read_bytes_limited(index, DEFAULT_LIMITS.max_json_bytes, str(index), "max_json_bytes")
    except LimitExceeded as e:
        raise ConfigError(f"{e}: not a datakit {INDEX_FILE}") from e
    except FileNotFoundError as e:  # locally; ShardCorruptError (an IOError) from a remote fetch
        raise InputNotFoundError(f"{dataset}: no {INDEX_FILE} — not a processed dataset "
                                 f"(make one with `datakit ingest RAW --out DATASET`)") from e
    except OSError as e:          # a FIFO or a folder at the name, an unreadable file, a failed fetch
        raise InputNotFoundError(f"{dataset}: {INDEX_FILE} cannot be read ({e.strerror or e}) — not a processed "
                                 f"dataset (make one with `datakit ingest RAW --out DATASET`)") from e
    return {"path": str(dataset), "index_sha256": hashlib.sha256(data).hexdigest()}


def package_identity() -> dict[str, str | None]:
    """The datakit package version and, when the source is a git checkout, its revision (``+dirty`` if modified)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver: str | None = version("datakit")
    except PackageNotFoundError:
        ver = None
    git = None
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
        if rev.returncode == 0:
            git = rev.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5)
            if dirty.returncode == 0 and dirty.stdout.strip():
                git += "+dirty"
    except (OSError, subprocess.SubprocessError):
        pass
    return {"version": ver, "git": git}


# ---- creating, replacing and resuming a run ------------------------------------------------------

def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"train": {"lr": 1e-3}}`` → ``{"train.lr": 1e-3}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(saved: Mapping[str, Any], now: Mapping[str, Any], mutable: Iterable[str]) -> list[str]:
    """``name: saved X, now Y`` for every option of two stage configs that differs and may not change."""
    a, b, free = flatten(saved), flatten(now), set(mutable)
    return [f"{k}: saved {a.get(k)!r}, now {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if k not in free and a.get(k) != b.get(k)]


def prepare_run_dir(out: Path, *, stage: str, config: Mapping[str, Any], dataset: str, cache_dir: str = "",
                    resume: bool, overwrite: bool, world_size: int, mutable: Iterable[str],
                    inputs: Mapping[str, Path | str] | None = None, lock: ExitStack | None = None) -> dict[str, Any]:
    """Create (or check, on ``resume``) the run directory and write its ``config.json``; rank 0 only.

    Args:
        out: the run directory.
        stage: the stage marker, e.g. ``"train-mpn"``.
        config: the resolved stage config (``cfg.to_dict()``).
        dataset: the dataset it reads (directory or URL).
        cache_dir: local mirror of a remote dataset.
        resume: continue the run in ``out``; its config must match except for the ``mutable`` options.
        overwrite: replace a previous datakit run in ``out``.
        world_size: processes of this run (a resume must use as many).
        mutable: flattened option names that may differ on resume (``train.epochs``, …).
        inputs: every other path the stage reads, by its option (``{"--mpn": run, "the MPN cache": dir}``):
            ``out`` may not be, contain or lie inside any of them.
        lock: the run's lifetime: ``out``'s output lock is entered into it before anything in ``out`` is
            replaced, and held until the caller closes it (a second writer is refused).

    Returns:
        The document written to ``config.json``.

    Raises:
        ConfigError: the run and an input overlap; a resume with another stage, config, dataset or world size.
        OutputNotWritableError: ``out`` holds something else and neither resume nor overwrite applies.
        InputNotFoundError: no dataset, or nothing to resume.
        RunLockedError: another process writes ``out``.
        CheckpointError: a damaged ``config.json``.
    """
    out = Path(out)
    run = RunDir(out)
    config = json.loads(json.dumps(dict(config)))       # as config.json holds it (tuples → lists)
    apart: dict[str, Path] = {} if "://" in str(dataset) else {"the dataset": Path(dataset)}
    apart.update({what: Path(p) for what, p in (inputs or {}).items() if p and "://" not in str(p)})
    check_apart(out, apart)
    ident = dataset_identity(dataset, cache_dir)
    doc: dict[str, Any] = {"format": RUN_FORMAT, "stage": stage, "run_id": uuid.uuid4().hex,
                           "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "config": dict(config),
                           "dataset": ident, "package": package_identity(), "world_size": world_size}
    if out.exists() and not out.is_dir():
        raise OutputNotWritableError(f"--out {out}: is a file, expected a run directory")
    if resume and not out.is_dir():
        raise InputNotFoundError(f"{out}: no config.json — nothing to resume (start the run without --resume)")
    out.mkdir(parents=True, exist_ok=True)
    if lock is not None:                 # before anything here is read for a decision or replaced
        lock.enter_context(output_lock(out, stage))
    if resume:
        saved = _saved_run(run, stage)
        if saved["world_size"] != world_size:
            raise ConfigError(f"{run.config}: the run was trained with {saved['world_size']} process(es), this "
                              f"resume has {world_size}; resume with --nproc-per-node {saved['world_size']}")
        diff = config_differences(saved["config"], config, mutable)
        if saved["dataset"]["index_sha256"] != ident["index_sha256"]:
            diff.append(f"dataset: {INDEX_FILE} sha256 saved {saved['dataset']['index_sha256'][:16]}…, now "
                        f"{ident['index_sha256'][:16]}… ({dataset})")
        if diff:
            raise ConfigError(f"{out}: cannot resume with a changed config (only "
                              f"{', '.join(sorted(set(mutable) - {'train.resume', 'train.overwrite'}))} may change): "
                              + "; ".join(diff))
        doc.update(run_id=saved["run_id"], created=saved.get("created", doc["created"]),
                   resumed=[*saved.get("resumed", []), time.strftime("%Y-%m-%dT%H:%M:%S%z")])
    elif any(p.name != LOCK_FILE for p in out.iterdir()):
        if not overwrite:
            raise OutputNotWritableError(f"--out {out}: not empty; pass --resume to continue the run there or "
                                         f"--overwrite to replace it")
        _saved_run(run, None, action="overwrite")
        refuse_foreign(out, run.foreign(), "replace the run")
        run.remove_own()
    write_json_atomic(run.config, doc)
    return doc


def read_run_config(run: RunDir, error: type[Exception] = CheckpointError) -> dict[str, Any]:
    """A run's ``config.json``, bounded and checked (:data:`RUN_CONFIG`); the marker is checked first.

    Raises:
        InputNotFoundError: no ``config.json``.
        CheckpointError (or ``error``): not a datakit run's config, or a damaged one (naming the field).
    """
    doc = read_record(run.config, "the run's config", error=CheckpointError)
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT:
        raise error(f"{run.config}: not a datakit run's config (no {RUN_FORMAT!r} marker)")
    return read_record(run.config, "the run's config", RUN_CONFIG, error=CheckpointError)


def _saved_run(run: RunDir, stage: str | None, action: str = "resume") -> dict[str, Any]:
    if not run.config.exists() and not is_link(run.config):
        if action == "resume":
            raise InputNotFoundError(f"{run.root}: no config.json — nothing to resume (start the run without "
                                     f"--resume)")
        raise OutputNotWritableError(f"--out {run.root}: refusing to overwrite: it is not a datakit run (no "
                                     f"config.json); choose another --out")
    doc = read_record(run.config, "the run's config", error=CheckpointError)
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT or "stage" not in doc:
        raise OutputNotWritableError(f"{run.config}: not a datakit run's config (no {RUN_FORMAT!r} marker); "
                                     f"refusing to {action} {run.root}")
    doc = read_record(run.config, "the run's config", RUN_CONFIG, error=CheckpointError)
    check(doc, _RESUMABLE, str(run.config), CheckpointError)
    if stage is not None and doc["stage"] != stage:
        raise ConfigError(f"{run.config}: a {doc['stage']} run; {stage} cannot resume it (choose another --out)")
    return doc


# ---- metrics.jsonl ---------------------------------------------------------------------------------

class MetricsLog:
    """Append-only ``metrics.jsonl``: one JSON object per line, appended as written (never through a link);
    ``mirror`` (an object with ``append(record)`` and ``close()``, e.g.
    :class:`~pipelines.common.tensorboard.TensorBoardLog`) gets every record too."""

    def __init__(self, path: Path, mirror: Any = None) -> None:
        self.path = Path(path)
        self.mirror = mirror

    def close(self) -> None:
        """Close the mirror (metrics.jsonl itself is closed after every line)."""
        if self.mirror is not None:
            self.mirror.close()
            self.mirror = None

    def truncate_after(self, step: int) -> None:
        """Drop the lines of steps after ``step`` (written after the checkpoint a resume continues from)."""
        if not self.path.exists() and not is_link(self.path):
            return
        keep = [r for r in read_metrics(self.path) if r["step"] <= step]
        write_atomic(self.path, "".join(json.dumps(r) + "\n" for r in keep).encode())

    def append(self, record: Mapping[str, Any]) -> None:
        append_bytes(self.path, (json.dumps(dict(record)) + "\n").encode())
        if self.mirror is not None:
            self.mirror.append(record)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl`` (:data:`METRICS_LINE` each); a torn last line (killed while writing)
    is skipped.

    Raises:
        InputNotFoundError: no such file.
        CheckpointError: a damaged line (not JSON, not an object, no split or step), naming the file and line.
    """
    return [r for _, r in read_lines(path, "the run's metrics log", METRICS_LINE, error=CheckpointError)]
