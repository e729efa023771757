"""bench/gpu.sh on a machine without CUDA: it says so in its JSON and exits 0 (the stages themselves are run on
the CPU by `bash bench/gpu.sh --tiny`, by hand: about a minute)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_without_cuda_it_says_so_and_exits_0() -> None:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHON": sys.executable}
    done = subprocess.run(["bash", str(ROOT / "bench" / "gpu.sh")], capture_output=True, text=True, env=env,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["cuda"] is False and "sees no CUDA device" in doc["reason"]
