"""The moving actors' quads: the other vehicles and the pedestrians near each ego, built for many views at once.

A vehicle is one box up to its roof when far, else tyres, body and cabin boxes, a shadow on the ground and
two tail lights (bright while braking, the lead's cue); a pedestrian is a body and a head. Which actors a
renderer draws is a coarse horizontal test against its cameras (:func:`_in_view`), so that a front camera
does not build what is behind the car. :func:`actor_quads` builds the actors of K worlds together (the
closed loop's routes): every box of every world goes through one :func:`~datakit.synth.quads.box_quads`
per sun direction, and the bounding spheres of all of them are one computation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from datakit.synth.quads import QuadArrays, box_quads
from datakit.synth.town import TAG
from datakit.synth.world import World

__all__ = ["Eye", "OBJECT_RANGE", "actor_quads"]

OBJECT_RANGE = 90.0                       # m, actors farther from the ego are not drawn
_TYRES = (28, 28, 30)
_CABIN = (70, 60, 55)
_SKIN = (120.0, 150.0, 190.0)
_PED_COLORS = ((40, 40, 170), (150, 90, 30), (60, 140, 60), (180, 180, 180), (30, 120, 200), (110, 40, 110))
_VEHICLE_OBJ, _PEDESTRIAN_OBJ = 1_000_000, 2_000_000   # object ids: stable per actor across frames


@dataclass(frozen=True)
class Eye:
    """What a renderer needs to choose and light the actors."""

    cameras: tuple            # its CameraSpecs (x, y mount, yaw, fov)
    car_detail: float         # m: farther vehicles are one box
    sun: np.ndarray           # (2,) unit vector towards the sun on the ground plane


@dataclass
class _Boxes:
    """One world's actors as boxes (vehicles first, then pedestrians) and the near vehicles' extra quads."""

    geo: np.ndarray           # (B, 7) cx, cy, yaw, length, width, z0, z1
    sides: np.ndarray         # (B, 3) BGR
    tops: np.ndarray          # (B, 3) BGR
    objs: np.ndarray          # (B,) object id
    vehicle_boxes: int        # the first this many boxes are vehicles
    detail: dict | None       # near vehicles' shadows and tail lights (_car_details), or None


def _in_view(cameras: tuple, world: World, xy: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(N,) True where a sphere of ``radius`` (N,) m at world ``xy`` may show in some camera.

    A coarse horizontal test (half the field of view + 15°, the pitch widens the image corners),
    so that a front camera alone does not build the quads of everything behind the car.
    """
    e = world.ego
    c, s = math.cos(e.yaw), math.sin(e.yaw)
    rel = xy - (e.x, e.y)
    fwd, left = rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c     # vehicle frame
    out = np.zeros(len(xy), bool)
    for sp in cameras:
        dx, dy = fwd - sp.x, left - sp.y
        dist = np.hypot(dx, dy)
        off = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - math.radians(sp.yaw)))))
        slack = np.arcsin(np.minimum(1.0, radius / np.maximum(dist, 1e-6)))
        out |= (dist < radius + 1.0) | (off < math.radians(sp.fov / 2 + 15.0) + slack)
    return out


def _boxes(eye: Eye, world: World) -> _Boxes | None:
    """The actors one renderer draws around the world's ego, as boxes; None if none."""
    ego = world.ego
    near = [(v, d) for v in world.npcs if (d := math.hypot(v.x - ego.x, v.y - ego.y)) <= OBJECT_RANGE]
    vs = [v for v, _ in near]
    poses = world.pedestrian_poses()
    walkers = np.hypot(poses[:, 0] - ego.x, poses[:, 1] - ego.y) < OBJECT_RANGE * 0.6
    # one view test for everyone: vehicles within range, every pedestrian
    xy = np.concatenate([np.array([(v.x, v.y) for v in vs]).reshape(-1, 2), poses[:, :2]])
    seen = _in_view(eye.cameras, world, xy, np.concatenate([np.full(len(vs), 3.5), np.full(len(poses), 1.2)]))
    peds = np.nonzero(walkers & seen[len(vs):])[0]
    near = [vd for vd, ok in zip(near, seen[: len(vs)].tolist()) if ok]
    far = [v for v, d in near if d > eye.car_detail]
    vs = [v for v, d in near if d <= eye.car_detail]
    if not far and not vs and not len(peds):
        return None
    # far vehicles: one box each, the body's colour up to the roof
    geo = [np.array([(v.x, v.y, v.yaw, v.length, v.width, 0.0, v.height) for v in far], np.float64).reshape(-1, 7)]
    sides = [np.array([v.color for v in far], np.float64).reshape(-1, 3)]
    tops, objs = [sides[0]], [_VEHICLE_OBJ + np.array([v.id for v in far], np.int64)]
    detail = _car_details(vs) if vs else None
    if detail is not None:
        geo.append(detail["geo"])
        sides.append(detail["sides"])
        tops.append(detail["tops"])
        objs.append(np.repeat(detail["objs"], 3))
    vehicle_boxes = sum(len(g) for g in geo)
    if len(peds):
        x, y, yaw = poses[peds].T
        one = np.ones(len(peds))
        shirts = np.array(_PED_COLORS, np.float64)[peds % len(_PED_COLORS)]
        skin = np.tile(np.array([_SKIN]), (len(peds), 1))
        geo += [np.column_stack([x, y, yaw, 0.3 * one, 0.48 * one, 0 * one, 1.5 * one]),
                np.column_stack([x, y, yaw, 0.22 * one, 0.22 * one, 1.5 * one, 1.75 * one])]
        sides += [shirts, skin]
        tops += [shirts, skin]
        objs += [_PEDESTRIAN_OBJ + peds] * 2
    return _Boxes(np.concatenate(geo), np.concatenate(sides), np.concatenate(tops), np.concatenate(objs),
                  vehicle_boxes, detail)


def _car_details(vs: list) -> dict[str, np.ndarray]:
    """Near vehicles in detail: boxes of tyres, body and cabin, a shadow, two tail lights (bright braking)."""
    rows = [(v.x, v.y, v.yaw, v.length, v.width, v.height) for v in vs]
    x, y, yaw, ln, wd, ht = np.array(rows, np.float64).T
    body = np.array([v.color for v in vs], np.float64)
    c, s, n, zero = np.cos(yaw), np.sin(yaw), len(vs), np.zeros(len(vs))
    geo = np.stack([np.column_stack([x, y, yaw, ln - 0.3, wd - 0.1, zero, zero + 0.35]),
                    np.column_stack([x, y, yaw, ln, wd, zero + 0.35, zero + 1.0]),
                    np.column_stack([x - c * 0.35, y - s * 0.35, yaw, ln * 0.5, wd * 0.86, zero + 1.0, ht])],
                   axis=1).reshape(-1, 7)                  # per vehicle: tyres, body, cabin
    tyres = np.broadcast_to(np.array(_TYRES, np.float64), (n, 3))
    cabin = np.broadcast_to(np.array(_CABIN, np.float64), (n, 3))
    fwd, left = np.column_stack([c, s]), np.column_stack([-s, c])              # (n, 2)
    centre = np.column_stack([x, y])
    corners = [(ln / 2 + 0.2, wd / 2 + 0.15), (-ln / 2 - 0.3, wd / 2 + 0.15), (-ln / 2 - 0.3, -wd / 2 - 0.15),
               (ln / 2 + 0.2, -wd / 2 - 0.15)]
    shadow = np.stack([centre + fwd * a[:, None] + left * b[:, None] for a, b in corners], axis=1)  # (n, 4, 2)
    # tail lights on the rear face, bright while braking (the lead's brake lights are a cue)
    tail = np.where(np.array([v.braking for v in vs])[:, None], [[40.0, 40.0, 255.0]], [[30.0, 30.0, 120.0]])
    rear = centre - fwd * (ln / 2 + 0.02)[:, None]
    lamps = []
    for side in (1.0, -1.0):
        o = rear + left * (side * wd * 0.36)[:, None]
        a, b = o + left * 0.18, o - left * 0.18            # winding: faces backwards
        lamps.append(np.stack([np.column_stack([a, zero + 0.65]), np.column_stack([b, zero + 0.65]),
                               np.column_stack([b, zero + 0.9]), np.column_stack([a, zero + 0.9])], axis=1))
    return {"geo": geo, "sides": np.stack([tyres, body, cabin], 1).reshape(-1, 3),
            "tops": np.stack([tyres, body, body], 1).reshape(-1, 3),
            "objs": _VEHICLE_OBJ + np.array([v.id for v in vs], np.int64),
            "shadow": np.concatenate([shadow, np.full((n, 4, 1), 0.02)], -1).transpose(2, 1, 0),   # (3, 4, n)
            "lamps": np.stack(lamps, 1).reshape(-1, 4, 3).transpose(2, 1, 0),                        # (3, 4, 2n)
            "lamp_colors": np.repeat(tail, 2, axis=0).T}                                              # (3, 2n)


def _assemble(boxes: _Boxes, verts: np.ndarray, colors: np.ndarray) -> tuple[np.ndarray, ...]:
    """One world's quad arrays (v, color, tag, obj, ground, decal) from its boxes' faces, in the order:
    vehicles' boxes, their shadows, their tail lights, pedestrians' boxes (bodies, then heads)."""
    n_box = verts.shape[2]
    tags = np.full(n_box, TAG["pedestrian"])
    tags[: 5 * boxes.vehicle_boxes] = TAG["vehicle"]
    objs = np.repeat(boxes.objs, 5)
    d = boxes.detail
    if d is None:
        return verts, colors, tags, objs, np.zeros(n_box, bool), np.zeros(n_box, bool)
    cut, n, m = 5 * boxes.vehicle_boxes, d["shadow"].shape[2], d["lamps"].shape[2]
    return (np.concatenate([verts[..., :cut], d["shadow"], d["lamps"], verts[..., cut:]], axis=2),
            np.concatenate([colors[:, :cut], np.full((3, n), 25.0), d["lamp_colors"], colors[:, cut:]], axis=1),
            np.concatenate([tags[:cut], np.full(n, -1), np.full(m, TAG["vehicle"]), tags[cut:]]),
            np.concatenate([objs[:cut], d["objs"], np.repeat(d["objs"], 2), objs[cut:]]),
            np.concatenate([np.zeros(cut, bool), np.ones(n, bool), np.zeros(m + n_box - cut, bool)]),
            np.concatenate([np.zeros(cut + n, bool), np.ones(m, bool), np.zeros(n_box - cut, bool)]))


def actor_quads(jobs: Sequence[tuple[Eye, World]]) -> list[QuadArrays | None]:
    """The actors' quads each renderer draws around its world's ego (None: none), built together.

    Args:
        jobs: (the renderer's :class:`Eye`, the world) per view set.

    Returns:
        Per job its :class:`~datakit.synth.quads.QuadArrays` (slices of one set of arrays), or None.
    """
    boxes = [_boxes(eye, world) for eye, world in jobs]
    faces: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(jobs)
    for sun in {tuple(eye.sun.tolist()) for eye, _ in jobs}:                 # one box_quads per sun direction
        group = [i for i, (eye, _) in enumerate(jobs) if boxes[i] is not None and tuple(eye.sun.tolist()) == sun]
        if not group:
            continue
        verts, colors = box_quads(np.concatenate([boxes[i].geo for i in group]),
                                  np.concatenate([boxes[i].sides for i in group]),
                                  np.concatenate([boxes[i].tops for i in group]), np.array(sun))
        edges = np.cumsum([0] + [5 * len(boxes[i].geo) for i in group]).tolist()
        for i, a, b in zip(group, edges[:-1], edges[1:]):
            faces[i] = (verts[..., a:b], colors[:, a:b])
    parts = [_assemble(b, *f) for b, f in zip(boxes, faces) if b is not None and f is not None]
    if not parts:
        return [None] * len(jobs)
    every = QuadArrays.of(*(np.concatenate(field, axis=-1) for field in zip(*parts)))   # the spheres at once
    edges = np.cumsum([0] + [len(p[2]) for p in parts]).tolist()
    out: list[QuadArrays | None] = []
    k = 0
    for b in boxes:
        if b is None:
            out.append(None)
            continue
        out.append(every.select_range(edges[k], edges[k + 1]))
        k += 1
    return out
