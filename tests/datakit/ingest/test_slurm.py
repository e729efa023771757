"""docs/scale-out.md's SLURM recipe on a real single-node SLURM cluster (Debian's slurm-wlm) on 127.0.0.1, ports
of this test worker's own (tests/slurmsession.py); skipped, saying why, where slurm-wlm is not installed or this
is not root (the daemons run as root)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]


def test_the_slurm_array_recipe_equals_a_one_shot_ingest(tmp_path: Path) -> None:
    missing = [d for d in ("munged", "slurmctld", "slurmd", "sbatch") if shutil.which(d) is None]
    if missing:
        pytest.skip(f"Debian's slurm-wlm is not installed ({', '.join(missing)} missing; make test installs it "
                    f"where it runs as root with apt-get)")
    if os.geteuid() != 0:
        pytest.skip("the single-node SLURM cluster runs its daemons as root; this is not root")
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw")
    port = 16800 + 10 * int(worker or 0)          # explicit, per test worker
    out = tmp_path / "slurm.json"
    run = subprocess.run([sys.executable, "-m", "tests.slurmsession", str(tmp_path), str(port), str(out)], cwd=REPO,
                         capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0 and out.exists(), run.stdout[-2000:] + run.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["merge_exit"] == 0, result["logs"]
    assert result["identical"], result["logs"]
