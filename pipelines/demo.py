"""The one-command demo: synthesise a small town, ingest it, verify it, render a frame.

Run as ``python -m pipelines.demo --out demo_out`` (``make demo``). Each step is the CLI command a
user would type, printed before it runs, so the demo doubles as a walkthrough.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from pipelines.cli import app

__all__ = ["run_demo"]


def _run(args: list[str]) -> None:
    print(f"\n$ datakit {shlex.join(args)}", flush=True)
    # standalone_mode=False: click returns a command's exit code instead of exiting; user errors
    # were already printed as one line by the command
    if app(args, standalone_mode=False):
        raise SystemExit(f"demo step failed: datakit {shlex.join(args)}")


def run_demo(out: Path, episodes: int = 4, frames: int = 100, size: int = 256, seed: int = 0) -> Path:
    """Run the pipeline end to end on the synthetic town.

    Args:
        out: folder for everything the demo writes (raw logs, dataset, rendered frame).
        episodes: synthetic episodes.
        frames: frames per episode.
        size: camera image size, px.
        seed: synthetic town seed.

    Returns:
        The path of the rendered frame.
    """
    out = Path(out)
    raw, dataset, png = out / "raw_logs", out / "dataset", out / "frame.png"
    _run(["synth", "--out", str(raw), "--episodes", str(episodes), "--frames", str(frames),
          "--size", str(size), "--seed", str(seed), "--overwrite"])
    _run(["ingest", str(raw), "--out", str(dataset), "--overwrite", "--val-fraction", "0.25"])
    _run(["verify", str(dataset)])
    _run(["stats", str(dataset)])
    index = json.loads((dataset / "index.json").read_text())
    first = sorted(index["episodes"])[0]
    key = f"{first}_{frames // 2:06d}"
    _run(["show", str(dataset), "--key", key, "--out", str(png)])
    _run(["models", "summary", "--size", "64"])
    print("\nresults:")
    print(f"  raw logs      {raw}/")
    print(f"  dataset       {dataset}/  (shards/, index.json, frames.parquet, stats.json, quarantine.jsonl)")
    print(f"  rendered      {png}")
    return png


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    run_demo(a.out, a.episodes, a.frames, a.size, a.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
