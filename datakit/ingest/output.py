"""The output folder of an ingest run: created apart from the input, what in it datakit wrote, cleared or resumed."""

from __future__ import annotations

import json
from pathlib import Path

from datakit.errors import ConfigError, OutputNotWritableError
from datakit.formats.detect import build_reader
from datakit.ingest.config import IngestConfig
from datakit.ingest.episode import DIGEST_PREFIX, content_digest
from datakit.ingest.journal import ResumePlan, clean_shards_dir, journal_files, plan_resume
from datakit.limits import Limits
from datakit.outputs import check_apart, refuse_foreign, temporaries
from datakit.safejson import JSONDecodeProblem, read_json_file
from datakit.store.index import DatasetPaths
from datakit.store.shards import PARTIAL_SUFFIX

__all__ = ["owned_files", "create_output", "prepare_output", "discard_output"]


def owned_files(paths: DatasetPaths) -> set[Path] | None:
    """The files at ``paths`` datakit can prove it wrote, or None when nothing marks the folder as
    one of its datasets (delete only what is listed in our own index or journal, under
    our own names)."""
    marked, owned = False, set()
    if paths.index.exists():
        try:   # the raw document, not load_index: an edited index still marks the folder, its names are checked below
            index = read_json_file(paths.index, str(paths.index))
            listed = [rel for s in index["shards"] for rel in (s.get("path"), s.get("offsets"))]
        except (JSONDecodeProblem, OSError, AttributeError, TypeError, KeyError):
            listed = []      # an unreadable index proves nothing about the shards
        else:
            marked = True
        for rel in listed:
            own = paths.own_shard_file(rel) if isinstance(rel, str) else None
            if own is not None:
                owned |= {own, own.with_name(own.name + PARTIAL_SUFFIX)}
    if paths.journal.exists():
        marked = True
        owned |= journal_files(paths)
    if not marked:
        return None
    owned |= {q for p in paths.fixed for q in (p, *temporaries(p))}
    if paths.shards.is_dir():    # a worker's spill file of a killed run (episode.py, `.spill-<pid>-<episode>`)
        owned |= {p for p in paths.shards.glob(".spill-*" + PARTIAL_SUFFIX)}
    return owned


def create_output(cfg: IngestConfig, paths: DatasetPaths) -> None:
    """Check the output against the input and create it (before anything else touches it)."""
    out = cfg.out
    check_apart(out, {"the raw input": cfg.raw})
    if out.exists() and not out.is_dir():
        raise OutputNotWritableError(f"{out}: exists and is not a directory; choose another --out")
    try:
        paths.shards.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test{PARTIAL_SUFFIX}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OutputNotWritableError(f"{out}: cannot write the dataset here ({e.strerror or e}); "
                                     f"choose a writable --out") from e


def prepare_output(cfg: IngestConfig, paths: DatasetPaths, order: list[str], merging: bool = False) -> ResumePlan:
    """Clear or resume what datakit wrote in the (created, locked) output.

    ``merging``: a merge of parts resumes (its options are the plan's, and it reads no raw input: the
    kept episodes' digests are not compared; the journal's episodes must still be the plan's order).

    Returns:
        The resume plan (empty for a fresh run).
    """
    out = cfg.out
    present, owned = paths.present(), owned_files(paths)
    if owned is None:       # not one of our datasets: anything where we would write is the user's
        refuse_foreign(out, present, "write a dataset there")
        return ResumePlan()
    action = "resume the run there" if cfg.resume else "replace the dataset there"
    refuse_foreign(out, [p for p in present if p not in owned], action)
    if cfg.overwrite:
        for p in present:
            p.unlink()
        return ResumePlan()
    if merging and cfg.resume and paths.journal.exists():
        plan = plan_resume(paths, order)
        clean_shards_dir([p for p in present if p.parent == paths.shards],
                         [s for v in plan.shards.values() for s in v], paths.root)
        return plan
    if cfg.resume and paths.journal.exists():
        try:
            stored = json.loads(paths.config.read_text()) if paths.config.exists() else None
        except (OSError, ValueError, RecursionError) as e:
            raise ConfigError(f"cannot resume {out}: {paths.config.name} is unreadable ({e}); use --overwrite") from e
        now = cfg.to_dict(runtime=False)
        if isinstance(stored, dict) and "limits" not in stored:      # written before limits existed: the defaults
            stored = {**stored, "limits": Limits().to_dict()}
        if not isinstance(stored, dict) or {k: stored.get(k) for k in now} != now:
            changed = sorted(k for k in now if not isinstance(stored, dict) or stored.get(k) != now[k])
            raise ConfigError(f"cannot resume {out}: options differ from the interrupted run "
                              f"({', '.join(changed)}); rerun with the same options or use --overwrite")
        plan = plan_resume(paths, order)
        _check_unchanged(cfg, plan)
        clean_shards_dir([p for p in present if p.parent == paths.shards],
                         [s for v in plan.shards.values() for s in v], paths.root)
        return plan
    what = "an unfinished ingest run" if paths.journal.exists() else "a dataset"
    raise OutputNotWritableError(f"{out}: already holds {what}; pass --resume to continue it "
                                 f"or --overwrite to replace it")


def _check_unchanged(cfg: IngestConfig, plan: ResumePlan) -> None:
    """Refuse a resume whose kept episodes' raw input changed since the interrupted run (their
    content digests differ from the journal's): the kept shards would be stale."""
    reader = build_reader(cfg.format, cfg.reader_options, cfg.limits)
    changed = []
    for rec in plan.episodes:
        if not str(rec.get("digest") or "").startswith(DIGEST_PREFIX):
            continue                      # no digest, or one of a datakit before DIGEST_PREFIX: nothing to compare
        try:
            now = content_digest(reader.read_episode(cfg.raw, rec["episode"]), None, cfg.limits)
        except Exception:  # noqa: BLE001 - unreadable now: it changed (it was read before)
            now = ""
        if now != rec["digest"]:
            changed.append(rec["episode"])
    if changed:
        shown = ", ".join(changed[:5]) + (f" … ({len(changed)} in all)" if len(changed) > 5 else "")
        raise ConfigError(f"cannot resume {cfg.out}: the raw input of {len(changed)} episode(s) already written "
                          f"changed since the interrupted run ({shown}: content digest differs); "
                          f"rerun with --overwrite to ingest the input as it is now")


def discard_output(paths: DatasetPaths) -> None:
    """Remove what an unfinished run wrote in a folder it started empty (the journal marks it as ours; the
    journal goes last): the folder is as before the run, and the same command starts clean."""
    owned = owned_files(paths)
    if owned is None:
        return
    present = [p for p in paths.present() if p in owned]
    for p in sorted(present, key=lambda p: p == paths.journal):
        p.unlink()
