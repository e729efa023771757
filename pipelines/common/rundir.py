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
A run directory never overlaps its dataset (``datakit.outputs.check_apart``); ``--overwrite`` replaces
only a directory whose ``config.json`` carries the ``datakit-run`` marker and which holds nothing but
the names above, and deletes only those.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from datakit.errors import ConfigError, InputNotFoundError, OutputNotWritableError
from datakit.outputs import check_apart, refuse_foreign
from datakit.safejson import read_json, write_json_atomic
from datakit.store.index import INDEX_FILE
from datakit.store.source import DatasetSource

__all__ = ["RUN_FORMAT", "RunDir", "dataset_identity", "package_identity",
           "prepare_run_dir", "config_differences", "flatten", "MetricsLog", "read_metrics", "STEP_DIR", "EVAL_JSON"]

RUN_FORMAT = "datakit-run"                 # config.json marker: this directory is a datakit run
STEP_DIR = re.compile(r"^step-\d{7}$")     # checkpoints/step-NNNNNNN
_SAMPLE_PNG = re.compile(r"^step-\d{7}\.png$")
_TMP = re.compile(r"^\.tmp-.*$|.*\.tmp$|.+\.\d+\.partial$")  # atomic-write leftovers of an interrupted run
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
        """Files and folders here that a run does not write (what ``--overwrite`` refuses to delete)."""
        own = {self.config, self.metrics, self.checkpoints, self.latest, self.best, self.curves, self.samples,
               self.summary}
        found: list[Path] = []
        for p in self.root.iterdir():
            if p not in own and not _TMP.match(p.name) and not (EVAL_JSON.match(p.name) and p.is_file()):
                found.append(p)
        if self.checkpoints.is_dir():
            found += [p for p in self.checkpoints.iterdir()
                      if not (STEP_DIR.match(p.name) or _TMP.match(p.name)) or not p.is_dir()]
        if self.samples.is_dir():
            found += [p for p in self.samples.iterdir() if not _SAMPLE_PNG.match(p.name)]
        return found

    def remove_own(self) -> None:
        """Delete what a run writes here (after :meth:`foreign` found nothing else)."""
        for p in (self.checkpoints, self.samples):
            if p.is_dir():
                shutil.rmtree(p)
        for p in self.root.iterdir():
            if p.is_file() and (p in (self.config, self.metrics, self.latest, self.best, self.curves, self.summary)
                                or _TMP.match(p.name) or EVAL_JSON.match(p.name)):
                p.unlink()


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
        data = index.read_bytes()
    except OSError as e:  # FileNotFoundError locally, ShardCorruptError (an IOError) from a remote fetch
        raise InputNotFoundError(f"{dataset}: no {INDEX_FILE} — not a processed dataset "
                                 f"(make one with `datakit ingest RAW --out DATASET`)") from e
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
                    resume: bool, overwrite: bool, world_size: int, mutable: Iterable[str]) -> dict[str, Any]:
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

    Returns:
        The document written to ``config.json``.

    Raises:
        ConfigError: the run and the dataset overlap; a resume with another stage, config, dataset or world size.
        OutputNotWritableError: ``out`` holds something else and neither resume nor overwrite applies.
        InputNotFoundError: no dataset, or nothing to resume.
    """
    out = Path(out)
    run = RunDir(out)
    config = json.loads(json.dumps(dict(config)))       # as config.json holds it (tuples → lists)
    if "://" not in str(dataset):
        check_apart(out, {"the dataset": Path(dataset)})
    ident = dataset_identity(dataset, cache_dir)
    doc: dict[str, Any] = {"format": RUN_FORMAT, "stage": stage, "run_id": uuid.uuid4().hex,
                           "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "config": dict(config),
                           "dataset": ident, "package": package_identity(), "world_size": world_size}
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
        doc.update(run_id=saved["run_id"], created=saved["created"],
                   resumed=[*saved.get("resumed", []), time.strftime("%Y-%m-%dT%H:%M:%S%z")])
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not out.is_dir():
            raise OutputNotWritableError(f"--out {out}: is a file, expected a run directory")
        if not overwrite:
            raise OutputNotWritableError(f"--out {out}: not empty; pass --resume to continue the run there or "
                                         f"--overwrite to replace it")
        _saved_run(run, None, action="overwrite")
        refuse_foreign(out, run.foreign(), "replace the run")
        run.remove_own()
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run.config, doc)
    return doc


def _saved_run(run: RunDir, stage: str | None, action: str = "resume") -> dict[str, Any]:
    if not run.config.exists():
        if action == "resume":
            raise InputNotFoundError(f"{run.root}: no config.json — nothing to resume (start the run without "
                                     f"--resume)")
        raise OutputNotWritableError(f"--out {run.root}: refusing to overwrite: it is not a datakit run (no "
                                     f"config.json); choose another --out")
    doc = read_json(run.config, "the run's config")
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT or "stage" not in doc:
        raise OutputNotWritableError(f"{run.config}: not a datakit run's config (no {RUN_FORMAT!r} marker); "
                                     f"refusing to {action} {run.root}")
    if stage is not None and doc["stage"] != stage:
        raise ConfigError(f"{run.config}: a {doc['stage']} run; {stage} cannot resume it (choose another --out)")
    return doc


# ---- metrics.jsonl ---------------------------------------------------------------------------------

class MetricsLog:
    """Append-only ``metrics.jsonl``: one JSON object per line, flushed as written; ``mirror`` (an object with
    ``append(record)`` and ``close()``, e.g. :class:`~pipelines.common.tensorboard.TensorBoardLog`) gets every
    record too."""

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
        if not self.path.exists():
            return
        keep = [r for r in read_metrics(self.path) if int(r.get("step", 0)) <= step]
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))
        os.replace(tmp, self.path)

    def append(self, record: Mapping[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(dict(record)) + "\n")
        if self.mirror is not None:
            self.mirror.append(record)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl``; a torn last line (killed while writing) is skipped."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out
