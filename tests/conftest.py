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
