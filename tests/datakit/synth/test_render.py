"""Renderer: segmentation ids, and the learnable signal (light state, lead vehicle) visible in the images."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.schema import CAMERAS, NUM_SEG_CLASSES, SEG_MEMBER
from datakit.synth import NPC, TAG, WEATHERS, Renderer, World, default_cameras

from .conftest import quiet, straight_route

SIZE = 96


def _world(town, npcs=None, back_from_stop: float = 14.0) -> World:
    route = straight_route(town)
    start = route.crossings[0].s_entry - back_from_stop - 2.3
    return World(town, route, quiet(), np.random.default_rng(0), npcs=npcs or [], start_s=start)


@pytest.fixture(scope="module")
def renderer(town) -> Renderer:
    return Renderer(town, default_cameras(SIZE), WEATHERS[0])


def test_outputs_shapes_and_segmentation_ids(town, renderer) -> None:
    out = renderer.render(_world(town, [NPC(s=0.0, cruise=0.0)]))
    for cam in CAMERAS:
        assert out[cam].shape == (SIZE, SIZE, 3) and out[cam].dtype == np.uint8
    seg = out[SEG_MEMBER]
    assert seg.shape == (SIZE, SIZE) and seg.dtype == np.uint8
    ids = set(np.unique(seg).tolist())
    assert ids <= set(range(NUM_SEG_CLASSES)) and ids <= set(TAG.values())
    assert {TAG["road"], TAG["sky"], TAG["road_line"]} <= ids
    assert (seg[0] == TAG["sky"]).all() and (seg[-1] == TAG["road"]).sum() > SIZE // 2


def _lamp_pixels(img: np.ndarray, seg: np.ndarray, colour: str) -> int:
    """Pixels of a lit ``colour`` lamp on a traffic-light head (segmentation says traffic light)."""
    b, g, r = (img[..., i].astype(int) for i in range(3))
    lit = (r > 180) & (g < 90) & (b < 90) if colour == "red" else (g > 170) & (r < 140) & (b < 120)
    return int((lit & (seg == TAG["traffic_light"])).sum())


def test_light_state_is_visible_in_the_front_camera(town, renderer) -> None:
    counts = {}
    for state in ("red", "green"):
        world = _world(town)
        world.lights.fix(world.route.crossings[0].node, state)
        out = renderer.render(world)
        img, seg = out[CAMERAS[0]], out[SEG_MEMBER]
        counts[state] = (_lamp_pixels(img, seg, "red"), _lamp_pixels(img, seg, "green"))
    assert counts["red"][0] >= 5 and counts["green"][0] == 0
    assert counts["green"][1] >= 5 and counts["red"][1] == 0


def test_lead_vehicle_size_tracks_its_distance(town, renderer) -> None:
    def vehicle_pixels(gap: float | None) -> int:
        world = _world(town, back_from_stop=40.0)
        if gap is not None:
            s = world.route_s + world.params.length / 2 + gap + 2.25
            world = _world(town, [NPC(s=s, cruise=0.0)], back_from_stop=40.0)
            assert world.observation.lead_distance == pytest.approx(gap, abs=0.3)
        return int((renderer.render(world)[SEG_MEMBER] == TAG["vehicle"]).sum())

    near, far, none = vehicle_pixels(6.0), vehicle_pixels(25.0), vehicle_pixels(None)
    assert none == 0 and near > 3 * far > 0


def test_vehicle_mask_is_solid(town, renderer) -> None:
    """Overlapping faces of one box must not cancel out (fill rule) in the segmentation."""
    world = _world(town, back_from_stop=40.0)
    world = _world(town, [NPC(s=world.route_s + 10.0, cruise=0.0)], back_from_stop=40.0)
    mask = renderer.render(world)[SEG_MEMBER] == TAG["vehicle"]
    ys, xs = np.nonzero(mask)
    box = mask[ys.min(): ys.max() + 1, xs.min(): xs.max() + 1]
    assert box.mean() > 0.8
