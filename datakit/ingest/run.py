"""`datakit ingest`: raw logs → validated frames, quarantine, derived targets, WebDataset shards and index.

The run, top-down (``docs/dataset-format.md`` describes the output):

1. list the episodes of the raw root with a :class:`~datakit.formats.base.Reader`, assign each to
   train or val (:mod:`datakit.ingest.splits`) — whole episodes, never split;
2. per episode, possibly in a worker process (:func:`process_episode`): read it, validate every
   frame (:func:`datakit.ingest.validation.validate_episode`), quarantine the bad frames (or the whole
   episode), derive targets from the valid frames in order (:func:`datakit.ingest.targets.compute_targets`),
   and lay each sample out as tar bytes (:func:`datakit.store.shards.encode_sample`);
3. in the main process, in episode order: append samples to the split's shard, rolling to a new
   shard at ``shard_samples`` samples or about ``shard_bytes`` bytes, and journal progress;
4. write ``quarantine.jsonl``, ``frames.parquet``, ``episodes.jsonl``, ``stats.json`` and, last, ``index.json``.

Because episodes are consumed in a fixed order and every byte of a sample is a function of the
input, shards are byte-identical whatever ``workers`` is. Shards appear under their final name
only when complete; the journal (``.ingest-journal.jsonl``) records finished episodes and shards,
so ``resume`` keeps every complete shard, restarts from the episode that began the first
incomplete shard of any split, and ends with exactly the output of an uninterrupted run.

The same writer (:mod:`datakit.ingest.writer`) takes the episodes of a merge of parts and of an
append (:mod:`datakit.ingest.partition`, ``docs/scale-out.md``): one ingest is one part and its merge.
"""

from __future__ import annotations

import time
from typing import Callable

from datakit.ingest.config import IngestConfig
from datakit.ingest.output import create_output, prepare_output
from datakit.ingest.partition import (
    PartSummary,
    PlanSummary,
    append,
    config_from_plan,
    episode_order,
    live_items,
    merge,
    plan_ingest,
    run_part,
)
from datakit.ingest.plan import PLAN_FILE, load_plan, parts_dir
from datakit.ingest.splits import assign_splits
from datakit.ingest.writer import DatasetWriter, IngestSummary, ProgressFn, finish, summary_from_index
from datakit.logs import logs_summary
from datakit.outputs import output_lock, write_failures
from datakit.store.index import DatasetPaths, load_index
from datakit.store.shards import ShardInfo

__all__ = ["IngestSummary", "PlanSummary", "PartSummary", "ingest"]


@logs_summary
def ingest(cfg: IngestConfig, progress: ProgressFn | None = None,
           on_shard: Callable[[ShardInfo], None] | None = None) -> IngestSummary | PlanSummary | PartSummary:
    """Run ingest: raw logs in ``cfg.raw`` → a dataset directory in ``cfg.out`` (or one step of a
    partitioned ingest, or an append: ``cfg.plan``, ``cfg.part``, ``cfg.merge``, ``cfg.append``,
    ``cfg.engine``; ``docs/scale-out.md``).

    Args:
        cfg: the run's options.
        progress: called once at the start (with what a resume restored) and after each episode,
            with (frames seen, episodes done, episodes total).
        on_shard: called after each shard is complete under its final name.

    Returns:
        The counts of the run (also stored in ``index.json``); a plan's or a part's summary for those steps.

    Raises:
        InputNotFoundError: ``cfg.raw`` is missing or holds no episode.
        OutputNotWritableError: ``cfg.out`` cannot be written, or already holds a dataset
            (without ``resume``/``overwrite``).
        ConfigError: ``resume`` with options or input different from the interrupted run.
        StrictModeError: ``cfg.strict`` and something was quarantined (the dataset and its
            quarantine file are written first).
    """
    if cfg.engine == "ray":
        from datakit.ingest.rayengine import ingest_on_ray
        return ingest_on_ray(cfg, progress, on_shard)
    if cfg.plan:
        return plan_ingest(cfg)
    if cfg.part is not None:
        return run_part(cfg)
    if cfg.merge:
        return merge(cfg, progress, on_shard)
    if cfg.append:
        return append(cfg, progress, on_shard)
    paths = DatasetPaths(cfg.out)
    if cfg.resume and paths.journal.exists() and (parts_dir(cfg.out) / PLAN_FILE).exists():
        # an interrupted merge (or append): it goes on from its parts, not from the raw input
        plan = load_plan(cfg.out)
        return merge(config_from_plan(plan, cfg.out, workers=cfg.workers, fsync=cfg.fsync, strict=cfg.strict,
                                      resume=True), progress, on_shard)
    t0 = time.perf_counter()
    order = episode_order(cfg)
    if cfg.resume and paths.index.exists() and not paths.journal.exists():   # finished already
        return summary_from_index(cfg.out, load_index(cfg.out), time.perf_counter() - t0)
    create_output(cfg, paths)
    with output_lock(cfg.out, "ingest"):      # a second run of the same --out fails here, naming this one
        with write_failures(cfg.out, "the dataset", "continue with --resume"):   # disk full, quota, permissions
            return _ingest_locked(cfg, paths, order, t0, progress, on_shard)


def _ingest_locked(cfg: IngestConfig, paths: DatasetPaths, order: list[str], t0: float,
                   progress: ProgressFn | None, on_shard: Callable[[ShardInfo], None] | None) -> IngestSummary:
    # open the run: output cleared or resumed, config written, journal restarted
    plan = prepare_output(cfg, paths, order)
    run = DatasetWriter(cfg, paths, plan, on_shard)
    splits = assign_splits(order, cfg.val_fraction, cfg.split_seed, cfg.train_only, cfg.split_by is not None)
    # write the episodes, in order, as the readers (maybe in workers) finish them
    run.write_all(live_items(cfg, order[plan.start:], splits, paths.shards), plan.start, len(order), progress)
    # finalise: frames, quarantine, stats while the last shards close, then the index that marks the dataset complete
    return finish(run, t0, plan.warnings, plan.start if cfg.resume else None)
