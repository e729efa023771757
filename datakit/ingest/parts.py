"""Parts of a partitioned ingest: one contiguous range of the plan's episodes, encoded, committed by ``part.json``.

A part (``datakit ingest RAW --out DS --part i/N``) is a pure job: it reads its episodes, validates,
labels and encodes them exactly as a one-shot ingest does, and leaves in ``DS/.parts/``::

    part-000003.<attempt>.samples         every sample's tar bytes, in episode order
    part-000003.<attempt>.records.jsonl   per episode: {"record": <journal episode record, rows without
                                          shard/position>, "blobs": [[key, offset, size, members], ...]}
    part-000003.json                      written last, exclusively: the commit (plan digest, range, each
                                          file's name, bytes and sha256, counts, platform)

``<attempt>`` is random per attempt, so attempts never write the same file; a part is committed by the
first attempt whose ``part-NNNNNN.json`` is created (a hard link: exactly one wins). A later attempt whose
files are the same is a no-op; one whose files differ is an error naming the part ("raw input changed or
platform differs"). The merge (:mod:`datakit.ingest.merge`) reads each ``part-NNNNNN.json`` by exact name,
never by listing, so leftovers of killed attempts are ignored (and removed after the merge).
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import re
import secrets
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from datakit import __version__
from datakit.errors import ConfigError, IndexMismatchError, InputNotFoundError
from datakit.ingest.plan import canonical_digest, create_exclusive, parts_dir, platform_fingerprint
from datakit.limits import Limits
from datakit.runfiles import ANY, Int, List, Map, Obj, Str, read_record
from datakit.safejson import JSONDecodeProblem, parse_json
from datakit.store.shards import EncodedSample, ThreadHasher, write_all

__all__ = ["PART_FORMAT", "part_file", "commit_part", "committed_part", "check_parts", "check_part", "part_items",
           "PartItem", "own_part_files", "ATTEMPT_RE"]

PART_FORMAT = "datakit-ingest-part"
ATTEMPT_RE = re.compile(r"part-(\d{6})\.([0-9a-f]{16})\.(samples|records\.jsonl)")   # one attempt's data files
_LINE_LIMITS = Limits(max_json_bytes=1 << 30, max_json_depth=16)
_FILE_SPEC = Obj({"name": Str(ATTEMPT_RE, what="a part data file name"), "bytes": Int(0), "sha256": Str()})
_PART_SPEC = Obj({"format": Str(), "plan_digest": Str(), "part": Int(0), "parts": Int(1), "range": List(Int(0)),
                  "files": Obj({"samples": _FILE_SPEC, "records": _FILE_SPEC}), "counts": Map(Int(0)),
                  "platform": Map(ANY), "datakit": Str()})

# (record, samples, joined): one episode as the dataset writer takes it
PartItem = tuple[dict[str, Any], list[EncodedSample], memoryview | None]


def part_file(out: Path, i: int) -> Path:
    """``DS/.parts/part-NNNNNN.json``, the commit of part ``i``."""
    return parts_dir(out) / f"part-{i:06d}.json"


def _same(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Two commits of one part hold the same content (file names differ per attempt)."""
    def content(d: Mapping[str, Any]) -> Any:
        return (d["plan_digest"], d["range"], d["counts"], d["platform"],
                {k: (f["bytes"], f["sha256"]) for k, f in d["files"].items()})
    return content(a) == content(b)


def commit_part(out: Path, plan: Mapping[str, Any], i: int, items: Iterable[tuple[dict[str, Any],
                list[EncodedSample] | None]], fsync: bool = True) -> tuple[dict[str, Any], bool]:
    """Write part ``i`` of ``plan`` from its episodes' records and samples, then commit it.

    Args:
        out: the dataset folder.
        plan: the loaded plan.
        i: the part's number.
        items: ``(record, samples)`` of each episode of the part's range, in order.
        fsync: flush the data files before committing.

    Returns:
        The part document, and whether this attempt committed it (False: an equal commit was there).

    Raises:
        ConfigError: another attempt committed other content ("raw input changed or platform differs").
    """
    folder = parts_dir(out)
    folder.mkdir(parents=True, exist_ok=True)
    attempt = secrets.token_hex(8)
    names = {"samples": f"part-{i:06d}.{attempt}.samples", "records": f"part-{i:06d}.{attempt}.records.jsonl"}
    shas = {k: hashlib.sha256() for k in names}
    sizes = {k: 0 for k in names}
    counts = {"episodes": 0, "frames_seen": 0, "samples": 0, "quarantine_records": 0}
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    fds = {k: os.open(folder / n, flags, 0o644) for k, n in names.items()}
    try:
        def put(kind: str, chunks: list[bytes | memoryview]) -> None:
            sizes[kind] += write_all(fds[kind], chunks)
            for c in chunks:
                shas[kind].update(c)

        for rec, samples in items:
            samples = samples or []
            blobs, offset = [], sizes["samples"]
            for s in samples:
                blobs.append([s.key, offset, len(s.blob), {k: list(v) for k, v in s.members.items()}])
                offset += len(s.blob)
            put("samples", [s.blob for s in samples])
            line = json.dumps({"record": rec, "blobs": blobs}, separators=(",", ":"), allow_nan=False) + "\n"
            put("records", [line.encode("utf-8")])
            counts["episodes"] += 1
            counts["frames_seen"] += rec["entry"]["frames_seen"]
            counts["samples"] += len(samples)
            counts["quarantine_records"] += len(rec["quarantine"])
        if fsync:
            for fd in fds.values():
                os.fsync(fd)
    except BaseException:
        for k, fd in fds.items():
            os.close(fd)
            (folder / names[k]).unlink(missing_ok=True)
        raise
    for fd in fds.values():
        os.close(fd)
    start, end = plan["parts"][i]
    doc = {"format": PART_FORMAT, "plan_digest": plan["digest"], "part": i, "parts": len(plan["parts"]),
           "range": [start, end], "files": {k: {"name": names[k], "bytes": sizes[k], "sha256": shas[k].hexdigest()}
                                            for k in names},
           "counts": counts, "platform": platform_fingerprint(), "datakit": __version__}
    if create_exclusive(part_file(out, i), (json.dumps(doc, indent=1) + "\n").encode("utf-8")):
        return doc, True
    for n in names.values():          # another attempt won: ours is a duplicate
        (folder / n).unlink(missing_ok=True)
    there = committed_part(out, plan, i)
    if there is not None and _same(there, doc):
        return there, False
    raise ConfigError(f"{part_file(out, i)}: part {i} of {len(plan['parts'])} was committed by another attempt "
                      f"with other content (raw input changed or platform differs); remove {folder} (rm -r) "
                      f"and run the plan again")


def committed_part(out: Path, plan: Mapping[str, Any], i: int) -> dict[str, Any] | None:
    """Part ``i``'s commit when it exists, checked against the plan (None when not committed).

    Raises:
        IndexMismatchError: the commit is damaged, of another plan or of another range (named).
    """
    path = part_file(out, i)
    if not path.exists() and not path.is_symlink():
        return None
    doc = read_record(path, f"the commit of part {i}", _PART_SPEC, error=IndexMismatchError)
    if doc["format"] != PART_FORMAT or doc["part"] != i:
        raise IndexMismatchError(f"{path}: not the commit of part {i}; remove it and run the part again")
    if doc["plan_digest"] != plan["digest"]:
        raise IndexMismatchError(f"{path}: committed for another plan (plan digest {doc['plan_digest'][:12]}…, "
                                 f"the plan's {plan['digest'][:12]}…); remove it and run the part again")
    if doc["range"] != list(plan["parts"][i]) or doc["parts"] != len(plan["parts"]):
        raise IndexMismatchError(f"{path}: range {doc['range']} of {doc['parts']} parts, the plan's is "
                                 f"{plan['parts'][i]} of {len(plan['parts'])}; remove it and run the part again")
    for kind, f in doc["files"].items():
        m = ATTEMPT_RE.fullmatch(f["name"])
        if m is None or int(m.group(1)) != i or (m.group(3) == "samples") != (kind == "samples"):
            raise IndexMismatchError(f"{path}: files.{kind}.name {f['name']!r} is not a file of part {i}")
    return doc


def check_parts(out: Path, plan: Mapping[str, Any], allow_mixed_platforms: bool = False,
                hash_samples: bool = True) -> list[dict[str, Any]]:
    """Every part of the plan is committed, for this plan, tiling its episodes, its files intact
    (:func:`check_part` of each, against part 0's platform).

    Raises:
        InputNotFoundError: a part is not committed (named, with the command that runs it).
        IndexMismatchError: see :func:`check_part`.
    """
    docs: list[dict[str, Any]] = []
    for i in range(len(plan["parts"])):
        docs.append(check_part(out, plan, i, docs[0]["platform"] if docs else None, allow_mixed_platforms,
                               hash_samples))
    return docs


def check_part(out: Path, plan: Mapping[str, Any], i: int, platform: Mapping[str, Any] | None = None,
               allow_mixed_platforms: bool = False, hash_samples: bool = True) -> dict[str, Any]:
    """Part ``i`` is committed, for this plan and its range, made on ``platform`` (part 0's; None: part 0
    itself), its files intact: sizes, the sha256 of the records file and, with ``hash_samples``, of the
    samples file (a merge hashes that as it copies it, :func:`part_items` with ``verify``).

    Raises:
        InputNotFoundError: the part is not committed (named, with the command that runs it).
        IndexMismatchError: the commit is damaged or of another plan, a data file is missing, of another size
            or sha256 (tampered), or the part's platform differs from part 0's without ``allow_mixed_platforms``.
    """
    n = len(plan["parts"])
    doc = committed_part(out, plan, i)
    if doc is None:
        raise InputNotFoundError(f"{part_file(out, i)}: part {i} of {n} is not committed; run "
                                 f"`datakit ingest RAW --out {out} --part {i}/{n}` first")
    if platform is not None and doc["platform"] != platform and not allow_mixed_platforms:
        raise IndexMismatchError(f"{part_file(out, i)}: made on another platform than part 0 "
                                 f"({canonical_digest(doc['platform'])[:12]} vs {canonical_digest(platform)[:12]}: "
                                 f"numpy, its CPU kernels or libc differ), so the bytes may differ from a one-shot "
                                 f"ingest; pass --allow-mixed-platforms to merge anyway")
    folder = parts_dir(out)
    for kind, f in doc["files"].items():
        path = folder / f["name"]
        where = f"{part_file(out, i)}: its {kind} file {f['name']}"
        if path.is_symlink() or not path.is_file():
            raise IndexMismatchError(f"{where} is missing; run part {i} again (remove its part.json)")
        if path.stat().st_size != f["bytes"]:
            raise IndexMismatchError(f"{where} holds {path.stat().st_size} bytes, committed {f['bytes']} "
                                     f"(tampered or damaged); remove the part's json and run it again")
        if hash_samples or kind != "samples":
            with open(path, "rb") as fh:
                if hashlib.file_digest(fh, "sha256").hexdigest() != f["sha256"]:
                    raise IndexMismatchError(f"{where}: sha256 differs from the commit (tampered or damaged); "
                                             f"remove the part's json and run it again")
    return doc


def part_items(out: Path, doc: Mapping[str, Any], skip: int = 0, verify: bool = False) -> Iterator[PartItem]:
    """The episodes of a committed part, in order, from its ``skip``-th on: record, samples (views of the
    mapped samples file, nothing copied) and their bytes as one buffer.

    ``verify`` (with ``skip`` 0): hash the samples file as it is handed out and, after its last episode, raise
    IndexMismatchError naming the part if it is not the committed sha256 (a merge copies and hashes in one pass;
    it fails before its index is written).
    """
    folder = parts_dir(out)
    samples_path = folder / doc["files"]["samples"]["name"]
    records_path = folder / doc["files"]["records"]["name"]
    data: memoryview | None = None
    if doc["files"]["samples"]["bytes"]:
        with open(samples_path, "rb") as f:
            data = memoryview(mmap.mmap(f.fileno(), 0, flags=mmap.MAP_SHARED, prot=mmap.PROT_READ))
    sha = ThreadHasher() if verify and not skip else None      # beside the copying: a merge is a serial phase
    try:
        yield from _part_episodes(records_path, data, skip, sha)
    finally:
        digest = sha.hexdigest() if sha is not None else None      # also drains the hashing thread on a failure
    if digest is not None and digest != doc["files"]["samples"]["sha256"]:
        raise IndexMismatchError(f"{part_file(out, doc['part'])}: its samples file {doc['files']['samples']['name']}: "
                                 f"sha256 differs from the commit (tampered or damaged); remove the part's json and "
                                 f"run it again, then --merge --resume")


def _part_episodes(records_path: Path, data: memoryview | None, skip: int,
                   sha: ThreadHasher | None) -> Iterator[PartItem]:
    """:func:`part_items`'s episodes from the records file, their bytes queued to ``sha`` as handed out."""
    with open(records_path, "rb") as f:
        for n, line in enumerate(f, 1):
            if n <= skip:
                continue
            try:
                doc_line = parse_json(line, f"{records_path}:{n}", _LINE_LIMITS)
                rec, blobs = doc_line["record"], doc_line["blobs"]
            except (JSONDecodeProblem, TypeError, KeyError) as e:
                raise IndexMismatchError(f"{records_path}:{n}: not a part record ({e}); run the part again") from e
            if not blobs:
                yield rec, [], None
                continue
            assert data is not None
            first, last = blobs[0][1], blobs[-1][1] + blobs[-1][2]
            samples = [EncodedSample(key, data[o:o + size], {k: (a, b) for k, (a, b) in members.items()})
                       for key, o, size, members in blobs]
            if sha is not None:
                sha.update_all([data[first:last]])
            yield rec, samples, data[first:last]


def own_part_files(out: Path, docs: Iterable[Mapping[str, Any]] = ()) -> list[Path]:
    """The files in ``DS/.parts`` that datakit wrote: the plan, part commits, attempts' data files (committed
    or left by a killed attempt), their temporaries and workers' spill files."""
    folder = parts_dir(out)
    if not folder.is_dir():
        return []
    own = re.compile(r"(plan|part-\d{6})\.json(\.\d+\.partial)?|" + ATTEMPT_RE.pattern + r"|\.spill-.*\.partial")
    return sorted(p for p in folder.iterdir() if own.fullmatch(p.name) and (p.is_file() or p.is_symlink()))

