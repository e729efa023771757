"""Fixtures for the network tests: seeded torch and small drawn frames whose content encodes known classes."""

from __future__ import annotations

import pytest
import torch

#: Channel values of the blob colours (RGB): light class 0 is red, 1 is green.
LIGHT_COLOURS = ((1.0, 0.1, 0.1), (0.1, 1.0, 0.1))
#: Semantic tag drawn under the blob in the segmentation target (background is tag 0).
BLOB_TAG = 10


@pytest.fixture(autouse=True)
def _seeded_single_thread():
    # one intra-op thread: on the 2 shared cores (and under pytest -n 2) more threads oversubscribe, measured
    # 16× slower per training step under load; restored afterwards so other packages' tests are unaffected
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def draw_blob_frames(
    lead: list[int], light: list[int], size: int, num_lead: int = 5
) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB frames with one square blob: its row band encodes `lead`, its colour encodes `light`.

    Args:
        lead: lead class per frame (0..num_lead−1): the blob sits in band `lead` of `num_lead` horizontal bands.
        light: light class per frame (0 red, 1 green).
        size: frame side in px.
        num_lead: number of row bands.

    Returns:
        images (N, 3, size, size) in [0, 1] and segmentation (N, size, size) long with `BLOB_TAG` under the blob.
    """
    n = len(lead)
    images = torch.full((n, 3, size, size), 0.2)
    seg = torch.zeros(n, size, size, dtype=torch.long)
    band = size // num_lead
    side = max(2, band - 1)
    for i, (k, c) in enumerate(zip(lead, light)):
        top = k * band
        left = (3 * i) % (size - side)  # the column varies per frame so equal classes are different images
        images[i, :, top : top + side, left : left + side] = torch.tensor(LIGHT_COLOURS[c])[:, None, None]
        seg[i, top : top + side, left : left + side] = BLOB_TAG
    return images, seg


#: (start x, start y, vx, vy) in px and px/step of the square in each sequence (cycled when num > 2).
_MOTIONS = ((2, 2, 6, 2), (42, 2, -4, 5))


def draw_moving_sequences(num: int, steps: int, size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """Grayscale sequences of a bright 20 px square moving at a per-sequence velocity, plus its ego state.

    Args:
        num: number of sequences.
        steps: frames per sequence (at most 6 so the square stays inside a 64 px frame).
        size: frame side in px (≥ 64).

    Returns:
        frames (num, steps, 1, size, size) in [0, 1] and ego (num, steps, 6) = [px, py, vx, vy, cos, sin].
    """
    frames = torch.full((num, steps, 1, size, size), 0.1)
    ego = torch.zeros(num, steps, 6)
    side = 20
    for s in range(num):
        x0, y0, vx, vy = _MOTIONS[s % len(_MOTIONS)]
        for t in range(steps):
            x, y = x0 + vx * t, y0 + vy * t
            frames[s, t, 0, y : y + side, x : x + side] = 0.9
            ego[s, t] = torch.tensor([x, y, vx, vy, 1.0, 0.0])
    return frames, ego


@pytest.fixture
def blob_frames():
    """Factory `draw_blob_frames(lead, light, size)`."""
    return draw_blob_frames


@pytest.fixture
def moving_sequences():
    """Factory `draw_moving_sequences(num, steps, size=64)`."""
    return draw_moving_sequences
