"""Camera rendering: perspective views of the town's ground plane plus 3D boxes, and front segmentation.

Each camera warps the town's textured colour map (and, for segmentation, its label map with
nearest-neighbour sampling) through the ground-plane homography of its current pose
(``cv2.warpPerspective`` with ``WARP_INVERSE_MAP``), blends distance fog and a sky gradient that
are fixed per camera (the town is flat and the mounts are rigid), and then paints 3D quads
(buildings and their windows, vehicles, pedestrians, lights, signs, stop bars) far to near with
``cv2.fillConvexPoly``. The same geometry paints CARLA tags into the segmentation. The ego's own
body is not drawn.

Camera axes: the mount pose is given in the vehicle body frame (x forward, y left, z up; yaw
counter-clockwise, pitch positive looking up, as CARLA); images use OpenCV's pinhole convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from datakit.schema import CAMERAS, SEG_MEMBER
from datakit.synth.town import DIRS, JUNCTION_HALF, LANE_WIDTH, TAG, Town, light_pole_xy, sign_post_xy
from datakit.synth.world import World

__all__ = ["CameraSpec", "Weather", "WEATHERS", "TRAIN_WEATHERS", "EVAL_WEATHER", "EVAL_WEATHERS", "weather_named",
           "default_cameras", "front_camera", "Renderer"]

_NEAR = 0.15          # m, near clipping plane
_OBJECT_RANGE = 90.0  # m, objects farther from the ego are not drawn
_LIGHT_RANGE = 70.0   # m, traffic lights of farther junctions are not drawn
_RESELECT_M = 8.0     # m the ego moves before the static quads near it are selected again
_SKY_DIST = 400.0     # m, rays hitting the ground farther than this show sky
_DECAL_RANGE = 60.0   # m, windows and lamps of farther objects are not drawn (a pixel or less)
_FAR_SPLIT = 35.0     # m, ground farther than this is sampled from the half-resolution map
_CAR_DETAIL = 35.0    # m at 128 px focal length: farther cars are one box (tyres, cabin, shadow < 2 px)
# map pixel → half-resolution map pixel (pixel centres at integer coordinates)
_HALF = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25], [0.0, 0.0, 1.0]])
# OpenCV camera axes (x right, y down, z forward) expressed from a camera body frame (x fwd, y left, z up)
_CV_FROM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class CameraSpec:
    """One camera: image size, horizontal field of view and mount pose in the vehicle frame."""

    name: str
    width: int                 # px
    height: int                # px
    fov: float = 90.0          # deg, horizontal
    x: float = 1.3             # m, forward of the vehicle centre
    y: float = 0.0             # m, left
    z: float = 2.3             # m, above the ground
    roll: float = 0.0          # deg
    pitch: float = -10.0       # deg, positive looks up
    yaw: float = 0.0           # deg, counter-clockwise; 0 forward, 180 rearward

    def to_dict(self) -> dict:
        """The ``cameras`` entry of episode.json."""
        return {"width": self.width, "height": self.height, "fov": self.fov,
                "mount": {"x": self.x, "y": self.y, "z": self.z, "roll": self.roll, "pitch": self.pitch, "yaw": self.yaw}}


def front_camera(size: int) -> CameraSpec:
    """The front camera alone, ``size``×``size`` px: what a driving policy sees in closed loop."""
    return default_cameras(size)[0]


def default_cameras(size: int) -> list[CameraSpec]:
    """Front, left (+60°), right (−60°) and rear cameras on the roof, ``size``×``size`` px, 90° FOV."""
    yaws = {CAMERAS[0]: 0.0, CAMERAS[1]: 60.0, CAMERAS[2]: -60.0, CAMERAS[3]: 180.0}
    xs = {CAMERAS[0]: 1.3, CAMERAS[1]: 1.0, CAMERAS[2]: 1.0, CAMERAS[3]: -1.5}
    return [CameraSpec(name, size, size, x=xs[name], yaw=yaws[name]) for name in CAMERAS]


@dataclass(frozen=True)
class Weather:
    """A lighting preset: colour gain of the scene, sky colours, fog distance and sun direction."""

    name: str
    gain: tuple[float, float, float]      # BGR multiplier of the scene colours
    zenith: tuple[int, int, int]          # BGR sky colour overhead
    horizon: tuple[int, int, int]         # BGR sky/fog colour at the horizon
    fog_m: float                          # m, distance at which the scene keeps 1/e of its colour
    sun_azimuth: float                    # deg, CCW from east, lights building and car sides


# The weathers `datakit synth` draws from (training data).
TRAIN_WEATHERS: tuple[Weather, ...] = (
    Weather("ClearNoon", (1.0, 1.0, 1.0), (205, 150, 95), (228, 214, 196), 220.0, 60.0),
    Weather("CloudyNoon", (0.9, 0.9, 0.9), (175, 170, 165), (196, 195, 192), 140.0, 120.0),
    Weather("WetNoon", (0.82, 0.82, 0.84), (160, 150, 140), (180, 178, 175), 110.0, 200.0),
    Weather("ClearSunset", (0.72, 0.84, 1.08), (150, 105, 85), (120, 165, 235), 160.0, 190.0),
    Weather("HardRainNoon", (0.62, 0.63, 0.64), (120, 118, 115), (138, 138, 136), 60.0, 300.0),
)
# Held out for closed-loop evaluation (the paper drives under a weather unseen in training): a wet,
# overcast sunset between the training presets in light and fog, with the sun from a new side.
EVAL_WEATHER = Weather("WetCloudySunset", (0.7, 0.76, 0.9), (140, 118, 105), (132, 150, 186), 90.0, 250.0)
# More held-out lighting (the paper varies weather and daylight): a dim, misty dusk with a low sun from the south.
EVAL_WEATHERS: tuple[Weather, ...] = (
    EVAL_WEATHER,
    Weather("SoftRainDusk", (0.55, 0.6, 0.72), (110, 95, 90), (104, 112, 140), 75.0, 280.0),
)
WEATHERS: tuple[Weather, ...] = (*TRAIN_WEATHERS, *EVAL_WEATHERS)   # every preset, for lookup by name


def weather_named(name: str) -> Weather:
    """The preset called ``name`` (``KeyError`` listing the presets when there is none)."""
    for w in WEATHERS:
        if w.name == name:
            return w
    raise KeyError(f"no weather {name!r}; presets: {', '.join(w.name for w in WEATHERS)}")


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class _Camera:
    """Per-camera constants: intrinsics, mount rotation, sky/fog blend images."""

    def __init__(self, spec: CameraSpec, weather: Weather) -> None:
        self.spec = spec
        w, h = spec.width, spec.height
        f = w / (2 * math.tan(math.radians(spec.fov) / 2))
        self.K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
        # camera body → vehicle (pitch positive looks up = negative rotation about body y)
        self.R_vb = _rot_z(math.radians(spec.yaw)) @ _rot_y(-math.radians(spec.pitch)) @ _rot_x(math.radians(spec.roll))
        self.cv_from_vehicle = _CV_FROM_BODY @ self.R_vb.T            # (3, 3)
        self.t_v = np.array([spec.x, spec.y, spec.z])
        # rays of every pixel in the vehicle frame (the vehicle stays level, so these are constant)
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(self.K).T
        rays = pix @ self.cv_from_vehicle                              # (H, W, 3) vehicle frame
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        down = -rays[..., 2]
        ground = down > 1e-3
        dist = np.where(ground, spec.z / np.maximum(down, 1e-3) * np.hypot(rays[..., 0], rays[..., 1]), np.inf)
        self.sky = ~ground | (dist > _SKY_DIST)
        rows_ground = np.nonzero(~self.sky.all(axis=1))[0]
        # rows [v_ground, v_near) see the ground beyond _FAR_SPLIT m: sampled from the half-res map
        self.v_ground = int(rows_ground[0]) if len(rows_ground) else h
        far_rows = np.nonzero(dist.min(axis=1) > _FAR_SPLIT)[0]
        self.v_near = max(self.v_ground, int(far_rows[-1]) + 1 if len(far_rows) else 0)
        self.sky_in_ground_rows = bool(self.sky[self.v_ground:].any())
        w_ground = np.where(self.sky, 0.0, np.exp(-dist / weather.fog_m))[..., None]
        elev = np.clip(rays[..., 2], 0.0, 1.0)[..., None] ** 0.6
        zen, hor = np.array(weather.zenith, np.float64), np.array(weather.horizon, np.float64)
        background = hor * (1 - elev) + zen * elev                            # (H, W, 3) sky gradient
        # image = ground · gain · w / 128 + background · (1 − w): one saturating multiply and one add
        self.ground_weight = np.clip(np.round(w_ground * np.array(weather.gain) * 128), 0, 255).astype(np.uint8)
        self.background_term = np.clip(np.round(background * (1 - w_ground)), 0, 255).astype(np.uint8)
        self.buffer = np.zeros((h, w, 3), np.uint8)                           # reused warp target

    def pose(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """World → OpenCV-camera rotation and the camera centre, for the ego at (x, y, yaw)."""
        R_wv = _rot_z(yaw)
        return self.cv_from_vehicle @ R_wv.T, np.array([x, y, 0.0]) + R_wv @ self.t_v


@dataclass
class _QuadArrays:
    """Quads to paint, as arrays: N quads of 4 vertices each."""

    v: np.ndarray        # (N, 4, 3) m, world
    color: np.ndarray    # (N, 3) BGR, before weather gain and fog
    tag: np.ndarray      # (N,) CARLA tag, -1 = RGB only
    obj: np.ndarray      # (N,) object id (painter's order sorts objects, then faces)
    ground: np.ndarray   # (N,) bool: lies on the ground, painted before everything else
    light: np.ndarray    # (N,) index into the renderer's light list, -1 = not part of a light
    lamp: np.ndarray     # (N,) -1, or 0/1/2 red/yellow/green lamp, 3 = stop bar
    decal: np.ndarray    # (N,) bool: lies on a face of its object (lamp, window), painted after the faces
    sphere: np.ndarray | None = None  # (N, 4) bounding sphere centre x, y, z and radius (m), see with_spheres

    def with_spheres(self) -> "_QuadArrays":
        centre = self.v.mean(axis=1)
        radius = np.linalg.norm(self.v - centre[:, None], axis=2).max(axis=1)
        self.sphere = np.column_stack([centre, radius])
        return self

    @property
    def centre(self) -> np.ndarray:
        return self.v[:, :, :2].mean(axis=1)

    def select(self, mask: np.ndarray) -> "_QuadArrays":
        out = _QuadArrays(*(getattr(self, f)[mask] for f in ("v", "color", "tag", "obj", "ground", "light", "lamp", "decal")))
        out.sphere = None if self.sphere is None else self.sphere[mask]
        return out

    @staticmethod
    def concat(parts: list["_QuadArrays"]) -> "_QuadArrays":
        out = _QuadArrays(*(np.concatenate([getattr(p, f) for p in parts])
                            for f in ("v", "color", "tag", "obj", "ground", "light", "lamp", "decal")))
        if all(p.sphere is not None for p in parts):
            out.sphere = np.concatenate([p.sphere for p in parts])
        return out


# Box template: 4 sides (CCW footprint order, outward winding) and the top, in unit coordinates.
_FOOT = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
_SIDE_NORMALS = np.array([[0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])  # of edge i → i+1


class _Quads:
    """Collects quads (vertices, colour, tag, object, light) and packs them into :class:`_QuadArrays`."""

    def __init__(self, sun: np.ndarray) -> None:
        self.sun = sun
        self.chunks: list[tuple] = []

    def add(self, verts: np.ndarray, color, tag: int, obj: int, ground: bool = False,
            light: int = -1, lamp: int = -1, decal: bool = False) -> None:
        verts = np.asarray(verts, np.float64).reshape(-1, 4, 3)
        n = len(verts)
        colors = np.broadcast_to(np.asarray(color, np.float64), (n, 3))
        self.chunks.append((verts, colors, np.full(n, tag), np.full(n, obj), np.full(n, ground),
                            np.full(n, light), np.full(n, lamp), np.full(n, decal)))

    def many(self, verts: np.ndarray, colors: np.ndarray, tag: int, objs: np.ndarray, ground: bool = False,
             decal: bool = False) -> None:
        """N quads at once with a colour and an object id each: ``verts`` (N, 4, 3), ``colors`` (N, 3)."""
        n = len(verts)
        self.chunks.append((np.asarray(verts, np.float64), np.asarray(colors, np.float64), np.full(n, tag),
                            np.asarray(objs), np.full(n, ground), np.full(n, -1), np.full(n, -1), np.full(n, decal)))

    def box(self, cx: float, cy: float, yaw: float, length: float, width: float, z0: float, z1: float,
            color, tag: int, obj: int, top_color=None, light: int = -1) -> None:
        """Four sides and the top of an oriented box; sides shaded by the sun direction."""
        top = color if top_color is None else top_color
        self.boxes(np.array([[cx, cy, yaw, length, width, z0, z1]]), np.array([color]), np.array([top]), tag,
                   np.array([obj]), light)

    def boxes(self, geo: np.ndarray, colors: np.ndarray, top_colors: np.ndarray, tag: int, objs: np.ndarray,
              light: int = -1) -> None:
        """Many boxes at once: ``geo`` (B, 7) = cx, cy, yaw, length, width, z0, z1; colours (B, 3)."""
        B = len(geo)
        if B == 0:
            return
        c, s = np.cos(geo[:, 2]), np.sin(geo[:, 2])
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)            # (B, 2, 2)
        foot = np.einsum("bij,bkj->bki", rot, _FOOT[None] * geo[:, None, 3:5]) + geo[:, None, :2]  # (B, 4, 2)
        nxt = np.roll(foot, -1, axis=1)
        z0 = np.broadcast_to(geo[:, None, 5:6], (B, 4, 1))
        z1 = np.broadcast_to(geo[:, None, 6:7], (B, 4, 1))
        sides = np.stack([np.concatenate([foot, z0], -1), np.concatenate([nxt, z0], -1),
                          np.concatenate([nxt, z1], -1), np.concatenate([foot, z1], -1)], axis=2)  # (B, 4, 4, 3)
        top = np.concatenate([foot, z1], -1)[:, None]                                 # (B, 1, 4, 3)
        normals = np.einsum("bij,kj->bki", rot, _SIDE_NORMALS)                        # (B, 4, 2)
        shade = 0.62 + 0.38 * np.maximum(0.0, normals @ self.sun)                     # (B, 4)
        face_colors = np.concatenate([colors[:, None, :] * shade[..., None], top_colors[:, None, :] * 1.05], 1)
        verts = np.concatenate([sides, top], axis=1).reshape(-1, 4, 3)
        n = len(verts)
        self.chunks.append((verts, face_colors.reshape(-1, 3).astype(np.float64), np.full(n, tag),
                            np.repeat(objs, 5), np.zeros(n, bool), np.full(n, light), np.full(n, -1),
                            np.zeros(n, bool)))

    def arrays(self) -> _QuadArrays:
        if not self.chunks:
            return _QuadArrays(np.zeros((0, 4, 3)), np.zeros((0, 3)), *(np.zeros(0, int),) * 2,
                               np.zeros(0, bool), *(np.zeros(0, int),) * 2, np.zeros(0, bool))
        return _QuadArrays(*(np.concatenate(parts) for parts in zip(*self.chunks)))


def _runs(key: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of the runs of equal consecutive values of ``key``."""
    if len(key) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return list(zip(starts.tolist(), np.r_[starts[1:], len(key)].tolist()))


def _project(polys: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) → fixed-point (4 fractional bits) pixel coordinates (..., 2) int32."""
    uv = polys[..., :2] / polys[..., 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return np.round(np.clip(np.nan_to_num(uv), -1e6, 1e6) * 16).astype(np.int32)


def _clip_near(polys: np.ndarray, K: np.ndarray) -> list[np.ndarray | None]:
    """Sutherland-Hodgman clip of camera-frame quads (n, 4, 3) against z ≥ near, projected; None if empty."""
    if len(polys) == 0:
        return []
    a, b = polys, np.roll(polys, -1, axis=1)
    ina, inb = a[..., 2] >= _NEAR, b[..., 2] >= _NEAR
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ina != inb, (_NEAR - a[..., 2]) / (b[..., 2] - a[..., 2]), 0.0)
    cut = a + (b - a) * t[..., None]
    points = np.stack([a, cut], axis=2).reshape(len(polys), 8, 3)   # each edge: its start if inside, the cut
    keep = np.stack([ina, ina != inb], axis=2).reshape(len(polys), 8)
    out: list[np.ndarray | None] = []
    f, c = K[[0, 1], [0, 1]], K[[0, 1], [2, 2]]
    for p, k in zip(points, keep):
        q = p[k]
        out.append(np.round((q[:, :2] / q[:, 2:3] * f + c) * 16).astype(np.int32) if len(q) >= 3 else None)
    return out


_LAMP_COLORS = {"red": (40, 40, 255), "yellow": (30, 210, 255), "green": (90, 240, 60)}
_GLASS = (88, 74, 62)
_TYRES = (28, 28, 30)
_CABIN = (70, 60, 55)
_PED_COLORS = ((40, 40, 170), (150, 90, 30), (60, 140, 60), (180, 180, 180), (30, 120, 200), (110, 40, 110))
_LAMP_DIM = {"red": (30, 30, 80), "yellow": (30, 70, 90), "green": (40, 80, 40)}


class Renderer:
    """Renders the four cameras and the front segmentation of a :class:`World`.

    Args:
        town: the town (its colour and label maps are warped).
        cameras: camera specs (names from ``schema.CAMERAS``).
        weather: lighting preset.
        seg_camera: name of the camera whose segmentation is rendered; None renders none (a
            closed-loop policy needs only ``Renderer(town, [front_camera(64)], w, seg_camera=None)``).
    """

    def __init__(self, town: Town, cameras: list[CameraSpec], weather: Weather,
                 seg_camera: str | None = CAMERAS[0]) -> None:
        self.town, self.weather = town, weather
        self.cams = [_Camera(c, weather) for c in cameras]
        self.seg_camera = seg_camera
        # Windows are decals a few pixels tall at 256 px; at a smaller focal length they shrink below
        # a pixel sooner, so their range scales with the largest focal length (256 px: 60 m as before).
        focal = max((cam.K[0, 0] for cam in self.cams), default=128.0)
        self._window_range = _DECAL_RANGE * min(1.0, focal / 128.0)
        self._car_detail = _CAR_DETAIL * focal / 128.0
        self.gain = np.array(weather.gain)
        self._colors_half = cv2.resize(town.colors, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        self._labels_half = np.ascontiguousarray(town.labels[::2, ::2])
        self.map_from_world = town.map_from_world()
        self.sun = np.array([math.cos(math.radians(weather.sun_azimuth)), math.sin(math.radians(weather.sun_azimuth))])
        self.border_color = tuple(int(c) for c in np.median(town.colors[:8, :8].reshape(-1, 3), axis=0))
        self.fog = np.array(weather.horizon, np.float64)
        self.lights: list[tuple[int, int]] = []      # (junction node, approach direction) per light
        self._static = self._static_quads().with_spheres()
        self._static_centre = self._static.centre
        self._near: tuple[float, float, _QuadArrays] | None = None   # cached static selection around (x, y)
        self._lamp_lit = np.array([_LAMP_COLORS[n] for n in ("red", "yellow", "green")], np.float64)
        self._lamp_dim = np.array([_LAMP_DIM[n] for n in ("red", "yellow", "green")], np.float64)

    # ---- scene -------------------------------------------------------------------------------
    def _static_quads(self) -> _QuadArrays:
        """Buildings and traffic-light structures; lamp and stop-bar colours are set per frame."""
        q = _Quads(self.sun)
        for i, b in enumerate(self.town.buildings):
            q.box((b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2, 0.0, b.x1 - b.x0, b.y1 - b.y0, 0.0, b.height,
                  b.color, TAG["building"], i, top_color=(95, 95, 100))
            self._windows(q, b, i)
        obj = len(self.town.buildings)
        for node in self.town.junctions:
            for k in sorted(self.town.neighbors[node]):
                approach = (k + 2) % 4  # traffic entering from neighbour k travels in direction k + 2
                self._light(q, self.town.nodes[node], approach, len(self.lights), obj)
                self.lights.append((node, approach))
                self._sign(q, self.town.nodes[node], approach, obj + 1)
                obj += 2
        return q.arrays()

    def _windows(self, q: _Quads, b, obj: int) -> None:
        """A dark window band per 3.2 m floor on each facade (texture for motion and scale)."""
        corners = np.array([[b.x1, b.y1], [b.x0, b.y1], [b.x0, b.y0], [b.x1, b.y0]])  # CCW
        for i in range(4):
            a, c = corners[i], corners[(i + 1) % 4]
            edge = c - a
            length = float(np.hypot(*edge))
            if length < 4.0:
                continue
            normal = np.array([edge[1], -edge[0]]) / length
            shade = 0.62 + 0.38 * max(0.0, float(normal @ self.sun))
            u = edge / length
            p0, p1 = a + u * 1.0 + normal * 0.04, c - u * 1.0 + normal * 0.04
            for z in np.arange(1.2, b.height - 1.5, 3.2):
                q.add([[*p0, z], [*p1, z], [*p1, z + 1.4], [*p0, z + 1.4]],
                      tuple(np.array(_GLASS) * shade), TAG["building"], obj, decal=True)

    def _light(self, q: _Quads, p: np.ndarray, k: int, light: int, obj: int) -> None:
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

    def _sign(self, q: _Quads, p: np.ndarray, k: int, obj: int) -> None:
        """A sign on the near-right corner of a junction approach, its panel facing the traffic."""
        d, right = DIRS[k], -DIRS[(k + 1) % 4]
        post = np.array(sign_post_xy(p, k))
        q.box(post[0], post[1], 0.0, 0.12, 0.12, 0.0, 2.9, (90, 90, 90), TAG["pole"], obj)
        face = post - d * 0.08
        a, b = face - right * 0.4, face + right * 0.4
        q.add([[a[0], a[1], 2.1], [b[0], b[1], 2.1], [b[0], b[1], 2.9], [a[0], a[1], 2.9]],
              (160, 90, 30), TAG["traffic_sign"], obj)

    def _in_view(self, world: World, xy: np.ndarray, radius: float) -> np.ndarray:
        """(N,) True where a sphere of ``radius`` m at world ``xy`` may show in some camera.

        A coarse horizontal test (half the field of view + 15°, the pitch widens the image corners),
        so that a front camera alone does not build the quads of everything behind the car.
        """
        e = world.ego
        c, s = math.cos(e.yaw), math.sin(e.yaw)
        rel = xy - (e.x, e.y)
        fwd, left = rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c     # vehicle frame
        out = np.zeros(len(xy), bool)
        for cam in self.cams:
            sp = cam.spec
            dx, dy = fwd - sp.x, left - sp.y
            dist = np.hypot(dx, dy)
            off = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - math.radians(sp.yaw)))))
            slack = np.arcsin(np.minimum(1.0, radius / np.maximum(dist, 1e-6)))
            out |= (dist < radius + 1.0) | (off < math.radians(sp.fov / 2 + 15.0) + slack)
        return out

    def _pedestrians(self, world: World, q: _Quads) -> None:
        ego = world.ego
        poses = world.pedestrian_poses()
        near = np.nonzero((np.hypot(poses[:, 0] - ego.x, poses[:, 1] - ego.y) < _OBJECT_RANGE * 0.6)
                          & self._in_view(world, poses[:, :2], 1.2))[0]
        if len(near) == 0:
            return
        x, y, yaw = poses[near].T
        one = np.ones(len(near))
        objs = 2_000_000 + near
        shirts = np.array(_PED_COLORS, np.float64)[near % len(_PED_COLORS)]
        body = np.column_stack([x, y, yaw, 0.3 * one, 0.48 * one, 0 * one, 1.5 * one])
        q.boxes(body, shirts, shirts, TAG["pedestrian"], objs)
        head = np.column_stack([x, y, yaw, 0.22 * one, 0.22 * one, 1.5 * one, 1.75 * one])
        skin = np.tile(np.array([[120.0, 150.0, 190.0]]), (len(near), 1))
        q.boxes(head, skin, skin, TAG["pedestrian"], objs)

    def _vehicles(self, world: World) -> _QuadArrays:
        """Other vehicles (tyres, body, cabin, shadow, tail lights) and pedestrians near the ego."""
        q, ego = _Quads(self.sun), world.ego
        vs = [v for v in world.npcs if math.hypot(v.x - ego.x, v.y - ego.y) <= _OBJECT_RANGE]
        if vs:
            seen = self._in_view(world, np.array([(v.x, v.y) for v in vs]), 3.5)
            vs = [v for v, ok in zip(vs, seen.tolist()) if ok]
        far = [v for v in vs if math.hypot(v.x - ego.x, v.y - ego.y) > self._car_detail]
        if far:   # one box each: the body's colour up to the roof
            geo = np.array([(v.x, v.y, v.yaw, v.length, v.width, 0.0, v.height) for v in far], np.float64)
            body = np.array([v.color for v in far], np.float64)
            q.boxes(geo, body, body, TAG["vehicle"], 1_000_000 + np.array([v.id for v in far]))
        vs = [v for v in vs if math.hypot(v.x - ego.x, v.y - ego.y) <= self._car_detail]
        if vs:
            rows = [(v.x, v.y, v.yaw, v.length, v.width, v.height) for v in vs]
            x, y, yaw, ln, wd, ht = np.array(rows, np.float64).T
            body = np.array([v.color for v in vs], np.float64)
            objs = 1_000_000 + np.array([v.id for v in vs])       # stable per vehicle across frames
            c, s, n, zero = np.cos(yaw), np.sin(yaw), len(vs), np.zeros(len(vs))
            geo = np.stack([np.column_stack([x, y, yaw, ln - 0.3, wd - 0.1, zero, zero + 0.35]),
                            np.column_stack([x, y, yaw, ln, wd, zero + 0.35, zero + 1.0]),
                            np.column_stack([x - c * 0.35, y - s * 0.35, yaw, ln * 0.5, wd * 0.86, zero + 1.0, ht])],
                           axis=1).reshape(-1, 7)                  # per vehicle: tyres, body, cabin
            tyres = np.broadcast_to(np.array(_TYRES, np.float64), (n, 3))
            cabin = np.broadcast_to(np.array(_CABIN, np.float64), (n, 3))
            sides = np.stack([tyres, body, cabin], 1).reshape(-1, 3)
            q.boxes(geo, sides, np.stack([tyres, body, body], 1).reshape(-1, 3), TAG["vehicle"], np.repeat(objs, 3))
            fwd, left = np.column_stack([c, s]), np.column_stack([-s, c])              # (n, 2)
            centre = np.column_stack([x, y])
            corners = [(ln / 2 + 0.2, wd / 2 + 0.15), (-ln / 2 - 0.3, wd / 2 + 0.15), (-ln / 2 - 0.3, -wd / 2 - 0.15),
                       (ln / 2 + 0.2, -wd / 2 - 0.15)]
            shadow = np.stack([centre + fwd * a[:, None] + left * b[:, None] for a, b in corners], axis=1)  # (n, 4, 2)
            q.many(np.concatenate([shadow, np.full((n, 4, 1), 0.02)], -1), np.full((n, 3), 25.0), -1, objs, ground=True)
            # tail lights on the rear face, bright while braking (the lead's brake lights are a cue)
            tail = np.where(np.array([v.braking for v in vs])[:, None], [[40.0, 40.0, 255.0]], [[30.0, 30.0, 120.0]])
            rear = centre - fwd * (ln / 2 + 0.02)[:, None]
            lamps = []
            for side in (1.0, -1.0):
                o = rear + left * (side * wd * 0.36)[:, None]
                a, b = o + left * 0.18, o - left * 0.18            # winding: faces backwards
                lamps.append(np.stack([np.column_stack([a, zero + 0.65]), np.column_stack([b, zero + 0.65]),
                                       np.column_stack([b, zero + 0.9]), np.column_stack([a, zero + 0.9])], axis=1))
            q.many(np.stack(lamps, 1).reshape(-1, 4, 3), np.repeat(tail, 2, axis=0), TAG["vehicle"], np.repeat(objs, 2),
                   decal=True)
        self._pedestrians(world, q)
        return q.arrays()

    def _scene(self, world: World) -> _QuadArrays:
        """Every quad near the ego with this frame's lamp colours."""
        e = world.ego
        st = self._static
        if self._near is None or math.hypot(e.x - self._near[0], e.y - self._near[1]) > _RESELECT_M:
            # the static selection is reused until the ego has moved _RESELECT_M (ranges have that margin)
            dist = np.hypot(self._static_centre[:, 0] - e.x, self._static_centre[:, 1] - e.y) - _RESELECT_M
            self._near = (e.x, e.y, st.select(np.where(st.light < 0, dist < _OBJECT_RANGE, dist < _LIGHT_RANGE)))
        near = self._near[2]
        scene = _QuadArrays(near.v, near.color, near.tag, near.obj, near.ground, near.light, near.lamp, near.decal,
                            near.sphere)
        lit = scene.light >= 0
        if lit.any():
            index = {"red": 0, "yellow": 1, "green": 2}
            table = np.full(len(self.lights) + 1, -1)       # light index → state index (last: no light)
            for i in np.unique(scene.light[lit]).tolist():
                table[i] = index[world.lights.state(*self.lights[i], world.time)]
            state = table[scene.light]
            lamp = scene.lamp
            colors = scene.color.copy()
            is_lamp = (lamp >= 0) & (lamp <= 2)
            colors[is_lamp] = np.where((lamp[is_lamp] == state[is_lamp])[:, None],
                                       self._lamp_lit[lamp[is_lamp]], self._lamp_dim[lamp[is_lamp]])
            bar = lamp == 3
            colors[bar] = self._lamp_lit[state[bar]]
            scene.color = colors
        return _QuadArrays.concat([scene, self._vehicles(world).with_spheres()])

    # ---- drawing -----------------------------------------------------------------------------
    def render(self, world: World) -> dict[str, np.ndarray]:
        """Render every camera (BGR uint8) and the segmentation (uint8 tags) for the current frame.

        Returns:
            ``{camera name: (H, W, 3) uint8, SEG_MEMBER: (H, W) uint8}``.
        """
        e = world.ego
        scene = self._scene(world)
        out: dict[str, np.ndarray] = {}
        for cam in self.cams:
            R, C = cam.pose(e.x, e.y, e.yaw)
            H_ground = cam.K @ np.column_stack([R[:, 0], R[:, 1], -R @ C])     # world (x, y, 1) → image
            img_to_map = self.map_from_world @ np.linalg.inv(H_ground)
            is_seg = cam.spec.name == self.seg_camera
            seg = np.empty((cam.spec.height, cam.spec.width), np.uint8) if is_seg else None
            w, h = cam.spec.width, cam.spec.height
            bands = ((cam.v_ground, cam.v_near, _HALF @ img_to_map, self._colors_half, self._labels_half),
                     (cam.v_near, h, img_to_map, self.town.colors, self.town.labels))
            for v0, v1, M, colors, labels in bands:
                if v1 <= v0:
                    continue
                M = M @ np.array([[1.0, 0, 0], [0, 1.0, v0], [0, 0, 1.0]])   # band row 0 = image row v0
                cv2.warpPerspective(colors, M, (w, v1 - v0), dst=cam.buffer[v0:v1],
                                    flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=self.border_color)
                if seg is not None:
                    cv2.warpPerspective(labels, M, (w, v1 - v0), dst=seg[v0:v1],
                                        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=TAG["terrain"])
            img = cv2.add(cv2.multiply(cam.buffer, cam.ground_weight, scale=1 / 128), cam.background_term)
            if seg is not None:
                seg[: cam.v_ground] = TAG["sky"]
                if cam.sky_in_ground_rows:
                    seg[cam.sky] = TAG["sky"]
            self._paint(img, seg, cam, R, C, scene)
            out[cam.spec.name] = img
            if seg is not None:
                out[SEG_MEMBER] = seg
        return out

    def _paint(self, img: np.ndarray, seg: np.ndarray | None, cam: _Camera, R: np.ndarray, C: np.ndarray,
               scene: _QuadArrays) -> None:
        """Cull, sort (ground first, then far objects before near ones) and fill the quads."""
        if len(scene.v) == 0:
            return
        hx = cam.spec.width / (2 * cam.K[0, 0]) * 1.05
        hy = cam.spec.height / (2 * cam.K[1, 1]) * 1.05
        # coarse cull on bounding spheres first: most quads lie behind or beside this camera
        centre = (scene.sphere[:, :3] - C) @ R.T                                # (N, 3) camera frame
        r = scene.sphere[:, 3]
        inside = centre[:, 2] + r > _NEAR
        for axis, half in ((0, hx), (1, hy)):
            norm = math.sqrt(1 + half * half)
            inside &= (centre[:, axis] - half * centre[:, 2]) / norm < r
            inside &= (-centre[:, axis] - half * centre[:, 2]) / norm < r
        scene = scene.select(inside)
        if len(scene.v) == 0:
            return
        pc = ((scene.v.reshape(-1, 3) - C) @ R.T).reshape(-1, 4, 3)            # (N, 4, 3) camera frame
        z = pc[..., 2]
        zpos = np.maximum(z, 1e-6)
        ahead = (z > 0).all(axis=1)
        outside = ((pc[..., 0] > hx * zpos).all(axis=1) | (pc[..., 0] < -hx * zpos).all(axis=1)
                   | (pc[..., 1] > hy * zpos).all(axis=1) | (pc[..., 1] < -hy * zpos).all(axis=1)) & ahead
        normal = np.cross(pc[:, 1] - pc[:, 0], pc[:, 3] - pc[:, 0])
        facing = np.einsum("ij,ij->i", normal, pc[:, 0]) < 0
        depth = np.linalg.norm(pc.mean(axis=1), axis=1)
        decal_range = np.where(scene.tag == TAG["building"], self._window_range, _DECAL_RANGE)  # windows: LOD
        keep = (z.max(axis=1) > _NEAR) & ~outside & (facing | scene.ground) & ~(scene.decal & (depth > decal_range))
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            return
        depth = depth[idx]
        _, inverse = np.unique(scene.obj[idx], return_inverse=True)
        od = np.zeros(inverse.max() + 1)
        np.maximum.at(od, inverse, depth)
        # last key sorts first: ground, then objects far to near, within one its faces far to near, decals last
        # (decals keep their insertion order, facade by facade, so a facade's windows form one fill run)
        face_key = np.where(scene.decal[idx], 0.0, -depth)
        order = np.lexsort((face_key, scene.decal[idx], -od[inverse], ~scene.ground[idx]))
        idx, depth = idx[order], depth[order]
        fog = np.exp(-od[inverse][order] / self.weather.fog_m)[:, None]  # per object: one colour per face kind
        colors = np.round(scene.color[idx] * self.gain * fog + self.fog * (1 - fog)).astype(np.int64)
        polys = pc[idx]
        clipped = (polys[..., 2] < _NEAR).any(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            pts_all = _project(polys, cam.K)
        clipped_pts = dict(zip(np.nonzero(clipped)[0].tolist(), _clip_near(polys[clipped], cam.K)))
        tags, decal = scene.tag[idx], scene.decal[idx]
        pts_list: list[np.ndarray | None] = list(pts_all)
        for j, p in clipped_pts.items():
            pts_list[j] = p
        # Consecutive decals of one colour (the windows of a facade) do not overlap: one fillPoly call
        # fills them all (fillPoly's even-odd rule would cut holes where polygons of one call overlap).
        # Everything else is one convex quad per call.
        colour_list = colors.tolist()
        decal_list = decal.tolist()
        runs = _runs(np.where(decal, colors @ np.array([1, 256, 65536]), -1 - np.arange(len(idx))))
        for a, b in runs:
            if b - a > 1:
                group = [p for p in pts_list[a:b] if p is not None]
                if group:
                    cv2.fillPoly(img, group, colour_list[a], cv2.LINE_AA, 4)
            elif pts_list[a] is not None:
                cv2.fillConvexPoly(img, pts_list[a], colour_list[a], cv2.LINE_AA, 4)
        if seg is None:
            return
        tag_list = tags.tolist()
        for j, p in enumerate(pts_list):
            if p is not None and tag_list[j] >= 0 and not decal_list[j]:   # decals carry their parent's label
                cv2.fillConvexPoly(seg, p, tag_list[j], cv2.LINE_8, 4)
