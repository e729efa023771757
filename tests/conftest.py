"""Suite-wide settings: one intra-op thread per test process.

The suite runs as ``pytest -n 2`` on 2 cores; a second torch/OpenCV thread per worker only
oversubscribes the machine (measured several times slower per training step under load).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
cv2.setNumThreads(1)

from hypothesis import HealthCheck, settings  # noqa: E402

# Property tests: no per-example deadline and no "too slow" health check (2 shared cores, -n 2);
# in CI the examples are derandomized so a landing run is reproducible.
settings.register_profile(
    "datakit",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=os.environ.get("CI") == "true",
)
settings.load_profile("datakit")


# ---- the session's Ray cluster (tests/raysession.py) ------------------------------------------------

import json as _json  # noqa: E402
import shutil as _shutil  # noqa: E402
import subprocess as _subprocess  # noqa: E402
import sys as _sys  # noqa: E402
from pathlib import Path as _Path  # noqa: E402

import pytest  # noqa: E402

_REPO = _Path(__file__).resolve().parent.parent
# the cache's Ray scenarios run in the same cluster (one per test session)
_RAY_SCENARIOS = "tests.pipelines.cache.rayscenarios:cache_scenarios"


def _netns_problem() -> str | None:
    """Why a private network namespace cannot be made here (None when it can)."""
    if _shutil.which("unshare") is None or _shutil.which("ip") is None:
        return "unshare or ip (util-linux, iproute2) is missing"
    probe = _subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True, text=True)
    return None if probe.returncode == 0 else f"unshare -n failed ({probe.stderr.strip()[:120]}): not root?"


@pytest.fixture(scope="session")
def ray_session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Every Ray scenario of the suite, run once in one local Ray cluster confined to loopback (a network
    namespace holding only ``lo``); the results as a dict (``tests/raysession.py``)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip("Ray is not installed (make test installs the scale extra: pip install -e '.[test,scale]')")
    problem = _netns_problem()
    if problem is not None:
        pytest.skip(f"the Ray tests run in a private network namespace (loopback only), and {problem}")
    out = tmp_path_factory.mktemp("ray") / "ray.json"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "DATAKIT_RAY_SCENARIOS": _RAY_SCENARIOS}
    cmd = f"ip link set lo up && exec {_sys.executable} -m tests.raysession {out}"
    run = _subprocess.run(["unshare", "-n", "sh", "-c", cmd], cwd=_REPO, env=env, capture_output=True, text=True,
                          timeout=600)
    if run.returncode != 0 or not out.exists():
        pytest.fail(f"the Ray session failed (exit {run.returncode}):\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}")
    return _json.loads(out.read_text())
