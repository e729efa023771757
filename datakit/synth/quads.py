"""The renderer's 3D quads: arrays of quads, oriented boxes made of them, and painting them into one camera.

A scene is a :class:`QuadArrays` (N quads of 4 world vertices with a colour, a CARLA tag and an object id).
:func:`box_quads` turns B oriented boxes into their 5 faces (4 sides shaded by the sun, the top);
:func:`paint` culls a scene for one camera (bounding spheres, then the view and back faces), sorts it far
to near (the painter's order: ground first, then objects by their farthest face, decals last), clips
what crosses the near plane and fills the quads with OpenCV, one call per quad or per run of one
facade's windows. Everything but the fill calls is numpy over all quads at once.

The arithmetic is the renderer's contract: the synth's images and the closed loop's route logs are
pinned by digests (``tests/datakit/synth/test_golden.py``, ``tests/pipelines/drive/test_golden.py``), so
an edit here keeps every operation and its order (a rewrite that is "the same maths" can move a
rounding, and with it a pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from datakit.synth.town import TAG

__all__ = ["NEAR", "DECAL_RANGE", "QuadArrays", "QuadList", "View", "box_quads", "paint"]

NEAR = 0.15           # m, near clipping plane
DECAL_RANGE = 60.0    # m, windows and lamps of farther objects are not drawn (a pixel or less)
_FIELDS = ("v", "color", "tag", "obj", "ground", "decal", "sphere")
# Box template: 4 sides (CCW footprint order, outward winding) and the top, in unit coordinates.
_FOOT = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
_SIDE_NORMALS = np.array([[0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])  # of edge i → i+1
# the box's 8 corners (bottom 0-3, top 4-7, footprint order) of each face: sides i → i+1, then the top
_FACE_CORNERS = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])
_NEXT = np.array([1, 2, 3, 0])       # vertex i → i+1 of a quad


@dataclass
class QuadArrays:
    """Quads to paint, as arrays: N quads of 4 vertices each, component-major.

    Coordinates are rows of N (``v[0, k]`` is the x of vertex k of every quad): numpy then runs every
    per-quad step (the camera transform, the view tests, the reductions over the 4 vertices) over rows
    of N numbers rather than N tiny rows of 3.
    """

    v: np.ndarray        # (3, 4, N) m, world: component, vertex, quad
    color: np.ndarray    # (3, N) BGR, before weather gain and fog
    tag: np.ndarray      # (N,) CARLA tag, -1 = RGB only
    obj: np.ndarray      # (N,) object id (painter's order sorts objects, then faces)
    ground: np.ndarray   # (N,) bool: lies on the ground, painted before everything else
    decal: np.ndarray    # (N,) bool: lies on a face of its object (lamp, window), painted after the faces
    sphere: np.ndarray   # (4, N) bounding sphere centre x, y, z and radius (m)

    @classmethod
    def of(cls, v: np.ndarray, color: np.ndarray, tag: np.ndarray, obj: np.ndarray, ground: np.ndarray,
           decal: np.ndarray) -> "QuadArrays":
        """The arrays with their bounding spheres: the vertices' mean and the farthest vertex."""
        centre = np.add.reduce(v, axis=1) / 4                                  # (3, N) the vertices' mean
        d = v - centre[:, None]                                                # (3, 4, N)
        radius = np.sqrt(_norm2(d)).max(axis=0)                                # (4, N) → (N,)
        return cls(v, color, tag, obj, ground, decal, np.concatenate([centre, radius[None]]))

    @classmethod
    def from_quads(cls, v: np.ndarray, color: np.ndarray, tag: np.ndarray, obj: np.ndarray, ground: np.ndarray,
                   decal: np.ndarray) -> "QuadArrays":
        """:meth:`of` for quad-major vertices (N, 4, 3) and colours (N, 3)."""
        return cls.of(np.ascontiguousarray(v.transpose(2, 1, 0)), np.ascontiguousarray(color.T), tag, obj, ground,
                      decal)

    def __len__(self) -> int:
        return len(self.tag)

    def select(self, index: np.ndarray) -> "QuadArrays":
        """The quads at ``index`` (indices), in that order (``take``: a fancy index on the last axis would
        give arrays laid out quad-major, which every later step pays for)."""
        return QuadArrays(self.v.take(index, axis=2), self.color.take(index, axis=1), self.tag[index],
                          self.obj[index], self.ground[index], self.decal[index], self.sphere.take(index, axis=1))

    def select_range(self, a: int, b: int) -> "QuadArrays":
        """The quads a..b−1 (views, no copy)."""
        return QuadArrays(self.v[..., a:b], self.color[:, a:b], self.tag[a:b], self.obj[a:b], self.ground[a:b],
                          self.decal[a:b], self.sphere[:, a:b])

    @staticmethod
    def concat(parts: list["QuadArrays"]) -> "QuadArrays":
        return QuadArrays(*(np.concatenate([getattr(p, f) for p in parts], axis=-1) for f in _FIELDS))


def _norm2(d: np.ndarray) -> np.ndarray:
    """Squared length of component-major vectors (3, ...): ``np.add.reduce(v * v)`` over (..., 3) rows, in its
    order ((x² + y²) + z²), so that ``np.sqrt`` of it is ``np.linalg.norm`` to the bit."""
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


def _to_camera(points: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """World points (3, M) → camera frame (3, M): ``R (p − C)``, as ``(p − C) @ R.T`` on (M, 3) rows computes it.

    Both forms are the same BLAS product (bit for bit) for M ≥ 2; a single point takes numpy's own loop, so it
    goes as a row.
    """
    if points.shape[1] < 2:
        return ((points.T - C) @ R.T).T
    return R @ (points - C[:, None])


def box_quads(geo: np.ndarray, colors: np.ndarray, top_colors: np.ndarray,
              sun: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 5 faces of B oriented boxes: 4 sides shaded by the sun direction, then the top.

    Args:
        geo: (B, 7) cx, cy m, yaw rad, length, width m, z0, z1 m (bottom and top).
        colors: (B, 3) BGR of the sides, before shading.
        top_colors: (B, 3) BGR of the tops (brightened 5 %).
        sun: (2,) unit vector towards the sun on the ground plane.

    Returns:
        Vertices (3, 4, B·5) m and colours (3, B·5), component-major as :class:`QuadArrays`, box by box.
    """
    B = len(geo)
    c, s = np.cos(geo[:, 2]), np.sin(geo[:, 2])                                     # (B,)
    along, across = _FOOT[:, 0:1] * geo[:, 3], _FOOT[:, 1:2] * geo[:, 4]            # (4, B) ±length/2, ±width/2
    corners = np.empty((3, 2, 4, B))                                                # xyz × bottom, top × footprint
    corners[0] = c * along - s * across + geo[:, 0]
    corners[1] = s * along + c * across + geo[:, 1]
    corners[2, 0], corners[2, 1] = geo[:, 5], geo[:, 6]
    verts = corners.reshape(3, 8 * B)[:, _face_index(B)]                            # (3, 4, B·5)
    normals = np.empty((B, 4, 2))                       # the sides' outward normals, (B, 4, 2) as the @ below needs
    normals[..., 0] = c[:, None] * _SIDE_NORMALS[:, 0] - s[:, None] * _SIDE_NORMALS[:, 1]
    normals[..., 1] = s[:, None] * _SIDE_NORMALS[:, 0] + c[:, None] * _SIDE_NORMALS[:, 1]
    shade = 0.62 + 0.38 * np.maximum(0.0, normals @ sun)                            # (B, 4)
    face_colors = np.empty((3, B, 5))
    face_colors[:, :, :4] = colors.T[:, :, None] * shade
    face_colors[:, :, 4] = top_colors.T * 1.05
    return verts, face_colors.reshape(3, -1)


def _face_index(B: int) -> np.ndarray:
    """(4, B·5) columns of the corners (3, 8·B) (bottom, top × footprint × box) that are the faces' vertices."""
    face = _FACE_CORNERS.T[:, None, :]                                              # (4, 1, 5) corner 0..7
    return ((face // 4) * 4 * B + (face % 4) * B + np.arange(B)[None, :, None]).reshape(4, -1)


class QuadList:
    """Collects quads chunk by chunk (with a traffic-light index and lamp role each) and packs them."""

    def __init__(self, sun: np.ndarray) -> None:
        self.sun = sun
        self.chunks: list[tuple] = []

    def add(self, verts, color, tag: int, obj: int, ground: bool = False, light: int = -1, lamp: int = -1,
            decal: bool = False) -> None:
        """One quad (or several of one colour): ``verts`` (4, 3) or (n, 4, 3) m."""
        verts = np.asarray(verts, np.float64).reshape(-1, 4, 3)
        n = len(verts)
        colors = np.broadcast_to(np.asarray(color, np.float64), (n, 3))
        self.chunks.append((verts, colors, np.full(n, tag), np.full(n, obj), np.full(n, ground), np.full(n, decal),
                            np.full(n, light), np.full(n, lamp)))

    def box(self, cx: float, cy: float, yaw: float, length: float, width: float, z0: float, z1: float,
            color, tag: int, obj: int, top_color=None, light: int = -1) -> None:
        """Four sides and the top of an oriented box; sides shaded by the sun direction."""
        top = color if top_color is None else top_color
        verts, colors = box_quads(np.array([[cx, cy, yaw, length, width, z0, z1]]), np.array([color]),
                                  np.array([top]), self.sun)
        self.chunks.append((verts.transpose(2, 1, 0), colors.T, np.full(5, tag), np.full(5, obj), np.zeros(5, bool),
                            np.zeros(5, bool), np.full(5, light), np.full(5, -1)))

    def arrays(self) -> tuple[QuadArrays, np.ndarray, np.ndarray]:
        """The quads, and per quad its light index (-1: none) and lamp role (-1, 0/1/2 red/yellow/green, 3 bar)."""
        if not self.chunks:
            none = np.zeros(0, int)
            return (QuadArrays.of(np.zeros((3, 4, 0)), np.zeros((3, 0)), none, none, np.zeros(0, bool),
                                  np.zeros(0, bool)), none, none)
        v, color, tag, obj, ground, decal, light, lamp = (np.concatenate(parts) for parts in zip(*self.chunks))
        return QuadArrays.from_quads(v, color, tag, obj, ground, decal), light, lamp


def _runs(key: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of the runs of equal consecutive values of ``key``."""
    if len(key) == 0:
        return []
    starts = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1])))
    return list(zip(starts.tolist(), np.append(starts[1:], len(key)).tolist()))


def _group_max(keys: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per element, the largest of ``values`` (≥ 0) over the elements with its key."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    new = np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1]))
    top = np.maximum.reduceat(values[order], np.flatnonzero(new))
    out = np.empty_like(values)
    out[order] = top[np.cumsum(new) - 1]
    return out


def _project(polys: np.ndarray, f: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Camera-frame quads (3, 4, m), in front of the camera, → fixed-point (4 fractional bits) pixels (m, 4, 2).

    ``f``, ``c``: (2, 1, m) each quad's camera's focal lengths and principal point (px).
    """
    uv = polys[:2] / polys[2] * f + c                                                          # (2, 4, m)
    # np.round(np.clip(uv, -1e6, 1e6) * 16) without the wrappers' overhead: the same values
    return np.rint(np.minimum(np.maximum(uv, -1e6), 1e6) * 16).astype(np.int32).transpose(2, 1, 0).copy()


def _clip_near(polys: np.ndarray, f: np.ndarray, c: np.ndarray) -> list[np.ndarray | None]:
    """Sutherland-Hodgman clip of camera-frame quads (n, 4, 3) against z ≥ near, projected; None if empty.

    ``f``, ``c``: (n, 1, 2) each quad's camera's focal lengths and principal point (px).
    """
    if len(polys) == 0:
        return []
    a, b = polys, polys[:, _NEXT]
    ina, inb = a[..., 2] >= NEAR, b[..., 2] >= NEAR
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ina != inb, (NEAR - a[..., 2]) / (b[..., 2] - a[..., 2]), 0.0)
        cut = a + (b - a) * t[..., None]
        points = np.stack([a, cut], axis=2).reshape(len(polys), 8, 3)   # each edge: its start if inside, the cut
        pixels = np.round((points[..., :2] / points[..., 2:3] * f + c) * 16).astype(np.int32)   # (n, 8, 2)
    keep = np.stack([ina, ina != inb], axis=2).reshape(len(polys), 8)
    return [p[k] if n >= 3 else None for p, k, n in zip(pixels, keep, keep.sum(axis=1).tolist())]


@dataclass
class View:
    """One camera's picture to paint quads into, with the weather's colour terms."""

    img: np.ndarray                 # (H, W, 3) uint8 BGR, painted in place
    seg: np.ndarray | None          # (H, W) uint8 CARLA tags painted in place, or None
    K: np.ndarray                   # (3, 3) camera intrinsics
    R: np.ndarray                   # (3, 3) world → OpenCV-camera rotation
    C: np.ndarray                   # (3,) m, the camera centre in the world
    parts: list[QuadArrays]         # the scene, in parts (painted as their concatenation)
    gain: np.ndarray                # (3,) the weather's colour gain
    fog_color: np.ndarray           # (3,) BGR the fog tends to
    fog_m: float                    # m, distance at which an object keeps 1/e of its colour
    window_range: float             # m, building decals (windows) farther than this are not drawn


def paint(views: list[View]) -> None:
    """Cull, sort (ground first, then far objects before near ones) and fill each view's quads into its picture.

    The views are painted together: every numpy step runs once over the quads of all of them (the
    closed loop's K routes, the synth's four cameras), with each view's camera and weather per quad;
    only the camera transforms (one product per view) and the fill calls run per view. A view's pixels
    are what painting it alone gives.
    """
    views = [w for w in views if sum(len(p) for p in w.parts)]
    if not views:
        return
    sizes = np.array([sum(len(p) for p in w.parts) for w in views])
    start = np.concatenate([[0], np.cumsum(sizes)])                          # (V + 1,) each view's first quad
    q = QuadArrays.concat([p for w in views for p in w.parts])              # (N,) every view's scene in turn
    of_view = np.repeat(np.arange(len(views)), sizes)                        # (N,) the view of each quad
    # per view: the view's half extents (tangents of the half field of view, 5 % wider), x and y
    half = np.array([[w.img.shape[1] / (2 * w.K[0, 0]) * 1.05, w.img.shape[0] / (2 * w.K[1, 1]) * 1.05]
                     for w in views]).T                                      # (2, V)
    # coarse cull on bounding spheres first: most quads lie behind or beside their camera
    centre = np.concatenate([_to_camera(q.sphere[:3, a:b], w.R, w.C)
                             for w, a, b in zip(views, start[:-1], start[1:])], axis=1)   # (3, N) camera frame
    r, half_q = q.sphere[3], half[:, of_view]                                # (N,), (2, N)
    reach, norm = half_q * centre[2], np.sqrt(1 + half_q * half_q)
    beside = ((centre[:2] - reach) / norm < r) & ((-centre[:2] - reach) / norm < r)     # (2, N) x, y
    sel = np.flatnonzero((centre[2] + r > NEAR) & beside[0] & beside[1])    # view by view, ascending
    if len(sel) == 0:
        return
    cut = np.searchsorted(sel, start)                                        # (V + 1,) each view's part of sel
    verts = q.v.take(sel, axis=2)                                            # (3, 4, n) world
    pc = np.concatenate([_to_camera(verts[:, :, a:b].reshape(3, -1), w.R, w.C).reshape(3, 4, -1)
                         for w, a, b in zip(views, cut[:-1], cut[1:]) if b > a], axis=2)   # (3, 4, n) camera frame
    vid = of_view[sel]                                                       # (n,)
    z = pc[2]                                                                # (4, n)
    w = half[:, None, vid] * np.maximum(z, 1e-6)                             # (2, 4, n) the view's extent at z
    outside = (((pc[:2] > w).all(axis=1) | (pc[:2] < -w).all(axis=1)).any(axis=0) & (z > 0).all(axis=0))
    e1, e3, p0 = pc[:, 1] - pc[:, 0], pc[:, 3] - pc[:, 0], pc[:, 0]          # (3, n) two edges from vertex 0
    normal = (e1[1] * e3[2] - e1[2] * e3[1], e1[2] * e3[0] - e1[0] * e3[2], e1[0] * e3[1] - e1[1] * e3[0])  # np.cross
    # normal · p0, summed as np.einsum("ij,ij->i") sums rows of 3: (x + z) + y
    facing = (normal[0] * p0[0] + normal[2] * p0[2]) + normal[1] * p0[1] < 0
    depth = np.sqrt(_norm2(np.add.reduce(pc, axis=1) / 4))                  # (n,) distance of the vertices' mean
    tag, decal = q.tag[sel], q.decal[sel]
    window_range = np.array([w.window_range for w in views])[vid]
    decal_range = np.where(tag == TAG["building"], window_range, DECAL_RANGE)  # windows: LOD
    keep = (z.max(axis=0) > NEAR) & ~outside & (facing | q.ground[sel]) & ~(decal & (depth > decal_range))
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return
    depth, ground, decal, vid = depth[idx], q.ground[sel[idx]], decal[idx], vid[idx]
    od = _group_max(vid * (1 << 32) + q.obj[sel[idx]], depth)               # per quad: its object's depth
    # view by view; last key sorts first: ground, then objects far to near, within one its faces far to near,
    # decals last (decals keep their insertion order, facade by facade, so a facade's windows form one fill run)
    order = np.lexsort((np.where(decal, 0.0, -depth), decal, -od, ~ground, vid))
    idx, vid, decal = idx[order], vid[order], decal[order]
    fog_m = np.array([w.fog_m for w in views])[vid]
    fog = np.exp(-od[order] / fog_m)                                         # per object: one colour per face kind
    gain = np.array([w.gain for w in views]).T[:, vid]                      # (3, m)
    fog_color = np.array([w.fog_color for w in views], np.float64).T[:, vid]
    colors = np.round(q.color.take(sel[idx], axis=1) * gain * fog + fog_color * (1 - fog)).astype(np.int64)
    polys = pc.take(idx, axis=2)                                             # (3, 4, m)
    K = np.array([w.K for w in views])                                       # (V, 3, 3)
    f, c = K[:, [0, 1], [0, 1]][vid], K[:, [0, 1], [2, 2]][vid]              # (m, 2) each
    clipped = np.flatnonzero((polys[2] < NEAR).any(axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):                    # the clipped ones are replaced below
        pts_list: list[np.ndarray | None] = list(_project(polys, f.T[:, None], c.T[:, None]))
    for j, p in zip(clipped.tolist(), _clip_near(polys.take(clipped, axis=2).transpose(2, 1, 0), f[clipped, None],
                                                 c[clipped, None])):
        pts_list[j] = p
    # Consecutive decals of one colour (the windows of a facade) do not overlap: one fillPoly call
    # fills them all (fillPoly's even-odd rule would cut holes where polygons of one call overlap).
    # Everything else is one convex quad per call.
    colour_list, view_list = colors.T.tolist(), vid.tolist()
    rgb = colors[0] + colors[1] * 256 + colors[2] * 65536 + vid * (1 << 24)   # a run stays in its view
    for a, b in _runs(np.where(decal, rgb, -1 - np.arange(len(idx)))):
        img = views[view_list[a]].img
        if b - a > 1:
            group = [p for p in pts_list[a:b] if p is not None]
            if group:
                cv2.fillPoly(img, group, colour_list[a], cv2.LINE_AA, 4)
        elif pts_list[a] is not None:
            cv2.fillConvexPoly(img, pts_list[a], colour_list[a], cv2.LINE_AA, 4)
    segs = [w.seg for w in views]
    if all(sg is None for sg in segs):
        return
    decal_list, tag_list = decal.tolist(), tag[idx].tolist()
    for j, p in enumerate(pts_list):
        sg = segs[view_list[j]]
        if sg is not None and p is not None and tag_list[j] >= 0 and not decal_list[j]:   # decals: the parent's label
            cv2.fillConvexPoly(sg, p, tag_list[j], cv2.LINE_8, 4)
