"""Benchmark of `datakit ingest`; prints one JSON object.

On synthetic data (default 4 episodes × 250 frames, four 256×256 cameras + front segmentation):

- ``decode_limit_s``: one process reading and decoding every image once in full with OpenCV
  (``cv2.imdecode(IMREAD_UNCHANGED)``) — the machine's decode limit;
- ``ingest_1_worker_s`` / ``ingest_2_workers_s`` and frames/s: the whole ingest (validation,
  targets, shards, index files), in-process call, warm page cache;
- ``ratio_to_decode_limit`` = ingest with 1 worker / decode limit (target ≤ 1.0);
- ``speedup_2_workers`` = 1-worker time / 2-worker time (target ≥ 0.9 × ``decode_speedup_2_processes``);
- ``decode_speedup_2_processes``: the decode loop of the limit split over 2 processes (a pool forked
  before timing) vs 1 — what the machine gives two processes (≈ 2 when idle; lower when other jobs
  share the cores), the ceiling for ``speedup_2_workers``;
- ``rss_growth`` = peak RSS of the ingest process tree (a ``datakit ingest`` subprocess and its
  workers, sampled every 20 ms) at ~8× the frames / at ~1× (target ≤ 1.2). The larger input
  repeats the episodes under new ids (hard links), so the work per frame is the same.

The decode limit, the 2-process decode, the 1-worker and the 2-worker ingest are interleaved in
each repeat and the best of each is taken (other jobs on the machine hit all alike); ``runs`` has
every repeat, so one run shows its own spread. CPU seconds (user + system, workers included) are
reported beside wall time because wall time on a shared machine depends on the other jobs.
``--quick`` (< 1 min) uses 4 episodes × 60 frames and prints only the target keys, their ceiling
and verdicts. Usage: ``.venv/bin/python bench/ingest.py [--quick] [--episodes N --frames M --size PX]``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet  # noqa: F401  (imported up front: import time is not ingest time)
from _rss import peak_rss

from datakit.ingest import IngestConfig, ingest
from datakit.schema import EPISODE_FILE

_ROOT = Path(__file__).resolve().parent.parent
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _synth(out: Path, episodes: int, frames: int, size: int) -> str:
    """Write the raw logs with `datakit synth`; falls back to the test factory if synth is absent."""
    cmd = [sys.executable, "-m", "pipelines.cli", "synth", "--out", str(out), "--episodes", str(episodes),
           "--frames", str(frames), "--size", str(size), "--seed", "0"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=_ROOT)
    if done.returncode == 0:
        return "datakit synth"
    sys.path.insert(0, str(_ROOT))
    from tests.datakit.factories import write_native_episode

    for i in range(episodes):
        write_native_episode(out, f"ep{i:04d}", frames=frames, size=size, seed=i)
    return f"tests.datakit.factories (datakit synth failed: {done.stderr.strip().splitlines()[-1:]})"


def _replicate(raw: Path, out: Path, copies: int) -> None:
    """``copies`` copies of every episode under new ids (hard links; episode.json rewritten)."""
    for ep in sorted(p for p in raw.iterdir() if p.is_dir()):
        for k in range(copies):
            dst = out / f"{ep.name}r{k}"
            shutil.copytree(ep, dst, copy_function=os.link)
            meta = json.loads((ep / EPISODE_FILE).read_text())
            meta["episode_id"] = dst.name
            (dst / EPISODE_FILE).unlink()
            (dst / EPISODE_FILE).write_text(json.dumps(meta))


def _cpu() -> float:
    """CPU seconds of this process and its reaped children (pool workers), user + system."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _decode_limit(files: list[Path]) -> tuple[float, float]:
    """Wall and CPU seconds of one process reading + decoding every image once."""
    t0, c0 = time.perf_counter(), _cpu()
    for p in files:
        img = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None, p
    return time.perf_counter() - t0, _cpu() - c0


def _decode_part(args: tuple[list[str], int]) -> None:
    files, part = args
    for p in files[part::2]:
        cv2.imdecode(np.frombuffer(Path(p).read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)


def _decode_2_processes(files: list[Path]) -> float:
    """Wall seconds of the decode-limit loop split in halves over 2 processes (forked and started before timing)."""
    names = [str(p) for p in files]
    with mp.get_context("fork").Pool(2) as pool:
        pool.map(_decode_part, [([], 0), ([], 1)])     # both processes up before the clock starts
        t0 = time.perf_counter()
        pool.map(_decode_part, [(names, 0), (names, 1)])
        return time.perf_counter() - t0


def _ingest_time(raw: Path, out: Path, workers: int) -> tuple[float, float, int]:
    """Wall and CPU seconds (all processes) of an in-process ingest run, and its frame count."""
    shutil.rmtree(out, ignore_errors=True)
    c0 = _cpu()
    summary = ingest(IngestConfig(raw=raw, out=out, workers=workers))
    return summary.seconds, _cpu() - c0, summary.frames_ingested


def _peak_rss(raw: Path, out: Path, workers: int) -> int:
    """Peak summed RSS (bytes) of a `datakit ingest` subprocess and its children."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "pipelines.cli", "ingest", str(raw), "--out", str(out),
           "--workers", str(workers), "--no-progress"]
    return peak_rss(cmd, cwd=_ROOT)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="< 1 min; print only the three target keys")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--copies", type=int, default=8, help="replication factor of the large RSS run")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (best of)")
    args = ap.parse_args()
    episodes = args.episodes or 4
    frames = args.frames or (60 if args.quick else 250)
    repeats = args.repeats or (3 if args.quick else 5)

    work = Path(tempfile.mkdtemp(prefix="bench_ingest_"))
    try:
        raw, big = work / "raw", work / "raw_big"
        t0 = time.perf_counter()
        source = _synth(raw, episodes, frames, args.size)
        synth_s = time.perf_counter() - t0
        files = sorted(p for p in raw.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES)
        for p in files:                # warm the page cache, as every run below sees it
            p.read_bytes()
        load_start = os.getloadavg()[0]
        runs: dict[str, list[tuple[float, float]]] = {"decode": [], "w1": [], "w2": []}
        decode_2: list[float] = []
        for _ in range(repeats):       # interleaved, best of each: other jobs on the machine hit all alike
            runs["decode"].append(_decode_limit(files))
            decode_2.append(_decode_2_processes(files))
            *w1, n = _ingest_time(raw, work / "out1", 1)
            runs["w1"].append(tuple(w1))
            runs["w2"].append(tuple(_ingest_time(raw, work / "out2", 2)[:2]))
        (decode_s, decode_cpu), (t1, c1), (t2, c2) = (
            (min(w for w, _ in runs[k]), min(c for _, c in runs[k])) for k in ("decode", "w1", "w2"))
        images = len(files)
        ceiling = decode_s / min(decode_2)
        _replicate(raw, big, args.copies)
        rss_small = _peak_rss(raw, work / "rss1", 2)
        rss_big = _peak_rss(big, work / "rss8", 2)
        result: dict[str, Any] = {
            "ratio_to_decode_limit": round(t1 / decode_s, 3),
            "speedup_2_workers": round(t1 / t2, 3),
            "rss_growth": round(rss_big / rss_small, 3),
            "decode_speedup_2_processes": round(ceiling, 3),
        }
        result["targets_met"] = {"ratio_to_decode_limit": t1 / decode_s <= 1.0,
                                 "speedup_2_workers": t1 / t2 >= 0.9 * ceiling,
                                 "rss_growth": rss_big / rss_small <= 1.2}
        result["load_avg_1min"] = [round(load_start, 2), round(os.getloadavg()[0], 2)]   # start, end
        if not args.quick:
            result.update({
                "data": source, "episodes": episodes, "frames": n, "size_px": args.size,
                "images": images, "synth_s": round(synth_s, 2), "repeats": repeats,
                "decode_limit_s": round(decode_s, 3), "decode_limit_frames_per_s": round(n / decode_s, 1),
                "decode_2_processes_s": round(min(decode_2), 3),
                "ingest_1_worker_s": round(t1, 3), "frames_per_s_1_worker": round(n / t1, 1),
                "ingest_2_workers_s": round(t2, 3), "frames_per_s_2_workers": round(n / t2, 1),
                # CPU seconds are far less sensitive than wall time to other jobs on the machine
                "decode_limit_cpu_s": round(decode_cpu, 3), "ingest_1_worker_cpu_s": round(c1, 3),
                "ingest_2_workers_cpu_s": round(c2, 3), "cpu_ratio_to_decode_limit": round(c1 / decode_cpu, 3),
                "runs": {"decode_limit_s": [round(w, 3) for w, _ in runs["decode"]],
                         "decode_2_processes_s": [round(w, 3) for w in decode_2],
                         "ingest_1_worker_s": [round(w, 3) for w, _ in runs["w1"]],
                         "ingest_2_workers_s": [round(w, 3) for w, _ in runs["w2"]]},
                "rss_frames_small": n, "rss_frames_large": n * args.copies,
                "peak_rss_small_mb": round(rss_small / 2**20, 1),
                "peak_rss_large_mb": round(rss_big / 2**20, 1),
                "cpus": os.cpu_count(),
            })
        print(json.dumps(result))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
