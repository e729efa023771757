"""Options of one ingest run (``datakit ingest RAW --out DATASET``) and the byte-size parser of its flags."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from datakit.errors import ConfigError
from datakit.formats import READERS
from datakit.formats.detect import AUTO, reader_config
from datakit.ingest.splits import SPLIT_FIELDS
from datakit.ingest.targets import TargetsConfig
from datakit.ingest.validation import ValidationConfig
from datakit.limits import Limits
from datakit.options import PROCESSES, SEED, Flag, Int, Real, check_options

__all__ = ["IngestConfig", "parse_bytes", "parse_part", "ENGINES"]

# Options that change how a run goes, not what it writes: left out of index.json's config.
_RUNTIME_FIELDS = ("workers", "prefetch", "fsync", "strict", "resume", "overwrite")
# not even recorded in config.json: what the run does, not how its output is made (docs/scale-out.md)
_ACTION_FIELDS = ("resume", "overwrite", "plan", "part", "merge", "append", "allow_mixed_platforms", "engine",
                  "parts")
ENGINES: tuple[str, ...] = ("local", "ray")


@dataclass
class IngestConfig:
    """Options of one ingest run (``datakit ingest RAW --out DATASET``)."""

    raw: Path                            # raw-log root (a folder of episode folders, or one episode)
    out: Path                            # dataset directory to write
    format: str = "native"               # raw layout, a key of datakit.formats.READERS, or "auto" (detect)
    workers: int = 1                     # processes reading/validating episodes (1 = in-process)
    prefetch: int = 2                    # episodes in flight per worker (bounds memory)
    shard_samples: int = 1000            # samples per shard, at most
    shard_bytes: int = 512 * 2**20       # bytes per shard, about (a sample never straddles shards)
    val_fraction: float = 0.1            # share of episodes in val (seeded hash rank), in [0, 1)
    split_seed: int = 0                  # seed of the fraction split
    split_by: str | None = None          # "town" | "weather": hold out episodes by this episode.json field
    holdout: tuple[str, ...] = ()        # values of split_by that go to val
    train_only: tuple[str, ...] = ()     # glob patterns of episode ids that always go to train and take no part
    #                                      in the fraction split (on-policy rounds: "*_r[0-9]*_e*"), so adding
    #                                      them leaves every other episode's split as it was
    strict: bool = False                 # any quarantine makes the run fail (after writing everything)
    resume: bool = False                 # continue an interrupted run in `out`
    overwrite: bool = False              # replace an existing dataset in `out`
    fsync: bool = True                   # fsync each shard before renaming it (crash safety)
    # partitioned ingest and appends (docs/scale-out.md): at most one of plan/part/merge/append/engine ray
    plan: int = 0                        # > 0: only write OUT/.parts/plan.json for this many parts
    part: tuple[int, int] | None = None  # (i, N): run part i of the plan's N (a pure, idempotent job)
    merge: bool = False                  # merge the plan's committed parts into OUT (RAW is the plan's)
    append: bool = False                 # add RAW's episodes that OUT lacks to the dataset in OUT
    allow_mixed_platforms: bool = False  # merge parts whose platform fingerprints differ
    engine: str = "local"                # "ray": plan, run the parts as Ray tasks, merge
    parts: int = 0                       # parts of --engine ray (0: 4 per CPU of the cluster)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    # options of the raw reader by format, e.g. {"collector": {"rotate_images": 90}} (docs/formats.md)
    reader_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    # what one input may cost to read (bytes, px, nesting levels; docs/dataset-format.md § Limits)
    limits: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        self.raw, self.out = Path(self.raw), Path(self.out)
        if isinstance(self.validation, dict):
            self.validation = ValidationConfig(**self.validation)
        if isinstance(self.targets, dict):
            self.targets = TargetsConfig(**self.targets)
        if isinstance(self.limits, dict):
            self.limits = Limits.from_dict(self.limits)
        if not isinstance(self.limits, Limits):
            raise ConfigError(f"limits must be a Limits, got {type(self.limits).__name__}")
        if isinstance(self.holdout, str):
            self.holdout = tuple(v.strip() for v in self.holdout.split(",") if v.strip())
        self.holdout = tuple(str(v) for v in self.holdout)
        if self.format != AUTO and self.format not in READERS:
            raise ConfigError(f"format must be one of {AUTO}, {', '.join(sorted(READERS))}, got {self.format!r}")
        for name, options in self.reader_options.items():
            reader_config(name, options)   # raises ConfigError naming a bad option
        check_options(self, workers=PROCESSES, prefetch=Int(1, 1024), shard_samples=Int(1, 10_000_000),
                      shard_bytes=Int(1, 1 << 40), val_fraction=Real(0, 1, high_open=True), split_seed=SEED,
                      strict=Flag(), resume=Flag(), overwrite=Flag(), fsync=Flag())
        if self.split_by is not None and self.split_by not in SPLIT_FIELDS:
            raise ConfigError(f"split_by must be one of {', '.join(SPLIT_FIELDS)}, got {self.split_by!r}")
        if self.split_by is not None and not self.holdout:
            raise ConfigError(f"split_by={self.split_by!r} needs holdout values (e.g. --holdout Town02)")
        self.train_only = (self.train_only,) if isinstance(self.train_only, str) else tuple(self.train_only)
        if not all(isinstance(p, str) and p for p in self.train_only):
            raise ConfigError(f"train_only must be glob patterns of episode ids, got {self.train_only!r}")
        if self.holdout and self.split_by is None:
            raise ConfigError("holdout needs split_by (town or weather) to say which field it names")
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite exclude each other: continue a run, or replace it")
        check_options(self, plan=Int(0, 1_000_000), parts=Int(0, 1_000_000), merge=Flag(), append=Flag(),
                      allow_mixed_platforms=Flag())
        if self.engine not in ENGINES:
            raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if isinstance(self.part, str):
            self.part = parse_part(self.part)
        if self.part is not None:
            i, n = self.part
            if not (isinstance(i, int) and isinstance(n, int) and 0 <= i < n):
                raise ConfigError(f"part must be i/N with 0 <= i < N, got {i}/{n}")
            self.part = (i, n)
        modes = [name for name, on in (("plan", self.plan > 0), ("part", self.part is not None),
                                       ("merge", self.merge), ("append", self.append),
                                       ("engine ray", self.engine == "ray")) if on]
        if len(modes) > 1:
            raise ConfigError(f"{' and '.join(modes)} exclude each other: plan, run a part, merge, append or "
                              f"run on Ray, one at a time")
        if self.parts and self.engine != "ray":
            raise ConfigError("parts is the number of parts of --engine ray; with the local engine use --plan N")
        if self.overwrite and (self.part is not None or self.append):
            raise ConfigError(f"overwrite does not go with {'part' if self.part is not None else 'append'}: "
                              f"a part never replaces a dataset, an append adds to one")

    def to_dict(self, runtime: bool = True) -> dict[str, Any]:
        """The resolved config as JSON-ready data; ``runtime=False`` keeps only what shapes the output."""
        d: dict[str, Any] = {}
        for f in fields(self):
            if f.name in _ACTION_FIELDS or (not runtime and f.name in _RUNTIME_FIELDS) or f.name == "out":
                continue
            value = getattr(self, f.name)
            if f.name == "raw":
                value = str(value.resolve())
            elif f.name == "validation":
                value = {k: v for k, v in asdict(value).items() if k not in ("keep_bytes", "keep_segmentation",
                                                                            "limits")}
            elif f.name == "limits":
                value = value.to_dict()
            elif f.name == "targets":
                value = value.to_dict()
            d[f.name] = value
        return json.loads(json.dumps(d))   # tuples → lists, exactly as it reads back


def parse_part(text: str) -> tuple[int, int]:
    """``"3/8"`` → ``(3, 8)`` (``--part i/N``; SLURM's ``$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT``).

    Raises:
        ConfigError: not two integers with ``0 <= i < N``.
    """
    i, sep, n = str(text).strip().partition("/")
    if not (sep and i.strip().isdigit() and n.strip().isdigit() and int(i) < int(n)):
        raise ConfigError(f"part must be i/N with 0 <= i < N (e.g. 0/8), got {text!r}")
    return int(i), int(n)


_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def parse_bytes(text: str | int) -> int:
    """A byte count from ``"512M"``, ``"1G"``, ``"300K"`` or a plain integer (binary units).

    Raises:
        ConfigError: the text is not a positive size.
    """
    if isinstance(text, int):
        return text
    s = str(text).strip().upper().removesuffix("IB").removesuffix("B")
    unit = s[-1:] if s[-1:] in _UNITS and s[-1:] else ""
    number = s[: len(s) - len(unit)]
    try:
        value = float(number) * _UNITS[unit]
    except ValueError:
        value = -1.0
    if not 1 <= value < float("inf"):   # also refuses NaN and "inf", which int() cannot hold
        raise ConfigError(f"shard_bytes must be a positive size like 512M, 1G or 300000, got {text!r}")
    return int(value)
