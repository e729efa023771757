"""What the fork server of ``datakit drive`` workers imports: the drive stack and the held-out town, built once.

Every worker is forked from that server (``pipelines.drive.run``), so it starts with torch, the models
and the evaluation town's maps already in memory instead of importing and rasterising them again (≈ 2 s per
worker and driver). Importing this module has that one side effect on purpose; nothing else imports it.
"""

from __future__ import annotations

import cv2
import torch

# both preloaded for the forked workers (one `pipelines` binding: the noqa goes on the last)
import pipelines.drive.rollout
import pipelines.drive.run  # noqa: F401
from datakit.synth import build_eval_town

# One thread before anything runs: a thread pool started here (OpenCV's, torch's OpenMP) would be inherited
# half-alive by every fork and deadlock it on its first parallel call.
cv2.setNumThreads(1)
torch.set_num_threads(1)
EVAL_TOWN = build_eval_town()      # cached by datakit.synth.town for the process and its forks

__all__ = ["EVAL_TOWN"]
