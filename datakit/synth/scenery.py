"""The town's static quads: buildings and their windows, traffic lights (pole, arm, head, lamps, stop bar) and signs.

They are built once per town and sun direction (the sides are shaded by the sun) and kept with the town,
so every renderer of that town and weather shares them; the lamps' and stop bars' colours follow the lights
per frame (the renderer's business), their quads are here black.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from datakit.synth.quads import QuadArrays, QuadList
from datakit.synth.town import DIRS, JUNCTION_HALF, LANE_WIDTH, TAG, Town, light_pole_xy, sign_post_xy

__all__ = ["Scenery", "scenery", "half_maps"]

_GLASS = (88, 74, 62)


@dataclass(frozen=True)
class Scenery:
    """A town's static quads for one sun direction, shared by every renderer of that town and weather."""

    quads: QuadArrays         # buildings (and windows), traffic-light structures, signs, stop bars
    light: np.ndarray         # (N,) index into ``lights``, -1 = not part of a light
    lamp: np.ndarray          # (N,) -1, or 0/1/2 red/yellow/green lamp, 3 = stop bar
    centre: np.ndarray        # (2, N) m, quad centres on the ground (range selection)
    lights: tuple[tuple[int, int], ...]   # (junction node, approach direction) per light


def scenery(town: Town, sun: np.ndarray) -> Scenery:
    """The static scene of ``town`` lit from ``sun``, built on first use and kept with the town."""
    key = ("scenery", *sun.tolist())
    if key not in town._scenes:
        town._scenes[key] = _build_scenery(town, sun)
    return town._scenes[key]


def half_maps(town: Town) -> tuple[np.ndarray, np.ndarray]:
    """The colour and label maps at half resolution (the far ground), kept with the town."""
    if "half" not in town._scenes:
        town._scenes["half"] = (cv2.resize(town.colors, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA),
                                np.ascontiguousarray(town.labels[::2, ::2]))
    return town._scenes["half"]


def _build_scenery(town: Town, sun: np.ndarray) -> Scenery:
    q = QuadList(sun)
    for i, b in enumerate(town.buildings):
        q.box((b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2, 0.0, b.x1 - b.x0, b.y1 - b.y0, 0.0, b.height,
              b.color, TAG["building"], i, top_color=(95, 95, 100))
        _windows(q, b, i)
    obj, lights = len(town.buildings), []
    for node in town.junctions:
        for k in sorted(town.neighbors[node]):
            approach = (k + 2) % 4  # traffic entering from neighbour k travels in direction k + 2
            _light(q, town.nodes[node], approach, len(lights), obj)
            lights.append((node, approach))
            _sign(q, town.nodes[node], approach, obj + 1)
            obj += 2
    quads, light, lamp = q.arrays()
    for a in (*(getattr(quads, f) for f in ("v", "color", "tag", "obj", "ground", "decal", "sphere")), light, lamp):
        a.setflags(write=False)       # shared by every renderer of the town
    return Scenery(quads, light, lamp, np.add.reduce(quads.v[:2], axis=1) / 4, tuple(lights))


def _windows(q: QuadList, b, obj: int) -> None:
    """A dark window band per 3.2 m floor on each facade (texture for motion and scale)."""
    corners = np.array([[b.x1, b.y1], [b.x0, b.y1], [b.x0, b.y0], [b.x1, b.y0]])  # CCW
    for i in range(4):
        a, c = corners[i], corners[(i + 1) % 4]
        edge = c - a
        length = float(np.hypot(*edge))
        if length < 4.0:
            continue
        normal = np.array([edge[1], -edge[0]]) / length
        shade = 0.62 + 0.38 * max(0.0, float(normal @ q.sun))
        u = edge / length
        p0, p1 = a + u * 1.0 + normal * 0.04, c - u * 1.0 + normal * 0.04
        for z in np.arange(1.2, b.height - 1.5, 3.2):
            q.add([[*p0, z], [*p1, z], [*p1, z + 1.4], [*p0, z + 1.4]],
                  tuple(np.array(_GLASS) * shade), TAG["building"], obj, decal=True)


def _light(q: QuadList, p: np.ndarray, k: int, light: int, obj: int) -> None:
    """Pole on the far-right corner, arm over the lane, head with three lamps facing the approach,
    and a stop bar before the stop line lit in the light's colour (RGB only: the ground stays road)."""
    d, right = DIRS[k], -DIRS[(k + 1) % 4]
    grey = (70, 70, 70)
    pole = np.array(light_pole_xy(p, k))
    q.box(pole[0], pole[1], 0.0, 0.25, 0.25, 0.0, 6.0, grey, TAG["pole"], obj, light=light)
    lane = p + d * (JUNCTION_HALF + 1.0) + right * (LANE_WIDTH / 2)
    mid = (pole + lane) / 2
    q.box(mid[0], mid[1], math.atan2(right[1], right[0]), float(np.linalg.norm(pole - lane)) + 0.4, 0.2,
          5.6, 5.8, grey, TAG["pole"], obj, light=light)
    q.box(lane[0], lane[1], math.atan2(d[1], d[0]), 0.5, 1.3, 2.2, 5.6, (35, 35, 35), TAG["traffic_light"],
          obj, light=light)
    face = lane - d * 0.27
    a, b = face - right * 0.5, face + right * 0.5   # winding: the lamp's front faces the approach
    for i in range(3):  # red on top, then yellow, green
        zc = 5.0 - i * 1.1
        q.add([[a[0], a[1], zc - 0.5], [b[0], b[1], zc - 0.5], [b[0], b[1], zc + 0.5], [a[0], a[1], zc + 0.5]],
              (0, 0, 0), TAG["traffic_light"], obj, light=light, lamp=i, decal=True)
    stop = p - d * JUNCTION_HALF
    a0, a1 = stop - d * 2.5, stop - d * 0.6
    r0, r1 = right * 0.25, right * (LANE_WIDTH - 0.25)
    q.add([[*(a0 + r0), 0.02], [*(a1 + r0), 0.02], [*(a1 + r1), 0.02], [*(a0 + r1), 0.02]],
          (0, 0, 0), -1, obj, ground=True, light=light, lamp=3)


def _sign(q: QuadList, p: np.ndarray, k: int, obj: int) -> None:
    """A sign on the near-right corner of a junction approach, its panel facing the traffic."""
    d, right = DIRS[k], -DIRS[(k + 1) % 4]
    post = np.array(sign_post_xy(p, k))
    q.box(post[0], post[1], 0.0, 0.12, 0.12, 0.0, 2.9, (90, 90, 90), TAG["pole"], obj)
    face = post - d * 0.08
    a, b = face - right * 0.4, face + right * 0.4
    q.add([[a[0], a[1], 2.1], [b[0], b[1], 2.1], [b[0], b[1], 2.9], [a[0], a[1], 2.9]],
          (160, 90, 30), TAG["traffic_sign"], obj)
