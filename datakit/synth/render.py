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
from typing import Sequence

import cv2
import numpy as np

from datakit.schema import CAMERAS, SEG_MEMBER
from datakit.synth.actors import OBJECT_RANGE, Eye, actor_quads
from datakit.synth.quads import DECAL_RANGE, QuadArrays, View, paint
from datakit.synth.scenery import half_maps, scenery
from datakit.synth.town import TAG, Town
from datakit.synth.world import World

__all__ = ["CameraSpec", "Weather", "WEATHERS", "TRAIN_WEATHERS", "EVAL_WEATHER", "EVAL_WEATHERS", "weather_named",
           "default_cameras", "front_camera", "Renderer", "render_many"]

_LIGHT_RANGE = 70.0   # m, traffic lights of farther junctions are not drawn
_RESELECT_M = 8.0     # m the ego moves before the static quads near it are selected again
_SKY_DIST = 400.0     # m, rays hitting the ground farther than this show sky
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
                "mount": {"x": self.x, "y": self.y, "z": self.z,
                          "roll": self.roll, "pitch": self.pitch, "yaw": self.yaw}}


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

    def band_shift(self, v0: int) -> np.ndarray:
        """Image row ``v0`` → row 0 of a band (the warp of rows [v0, ...) as its own image)."""
        return np.array([[1.0, 0, 0], [0, 1.0, v0], [0, 0, 1.0]])


_LAMP_COLORS = {"red": (40, 40, 255), "yellow": (30, 210, 255), "green": (90, 240, 60)}
_LAMP_DIM = {"red": (30, 30, 80), "yellow": (30, 70, 90), "green": (40, 80, 40)}
_LAMP_STATES = {"red": 0, "yellow": 1, "green": 2}


@dataclass
class _Nearby:
    """The static quads near where the ego was (reselected after ``_RESELECT_M`` m) and their lamp colours."""

    x: float
    y: float
    quads: QuadArrays
    lights: list[int]               # the lights among them, ascending
    lamp_rows: np.ndarray           # rows of lamps (lamp 0..2) ...
    lamp_role: np.ndarray           # ... their colour (0/1/2) ...
    lamp_light: np.ndarray          # ... and light
    bar_rows: np.ndarray            # rows of stop bars ...
    bar_light: np.ndarray           # ... and their light
    states: tuple[int, ...] = ()    # the lights' states the colours were set for


class Renderer:
    """Renders the four cameras and the front segmentation of a :class:`World`.

    The town's static quads are built once per town and sun direction and shared (they do not depend on
    where a renderer has been); which of them are near the ego is each renderer's own state.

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
        self._window_range = DECAL_RANGE * min(1.0, focal / 128.0)
        self.gain = np.array(weather.gain)
        self._colors_half, self._labels_half = half_maps(town)
        self.map_from_world = town.map_from_world()
        self.sun = np.array([math.cos(math.radians(weather.sun_azimuth)), math.sin(math.radians(weather.sun_azimuth))])
        self.border_color = tuple(int(c) for c in np.median(town.colors[:8, :8].reshape(-1, 3), axis=0))
        self.fog = np.array(weather.horizon, np.float64)
        self._eye = Eye(tuple(cam.spec for cam in self.cams), _CAR_DETAIL * focal / 128.0, self.sun)
        self._scenery = scenery(town, self.sun)
        self.lights = self._scenery.lights             # (junction node, approach direction) per light
        self._near: _Nearby | None = None               # the static selection around the ego
        self._lamp_lit = np.array([_LAMP_COLORS[n] for n in ("red", "yellow", "green")], np.float64)
        self._lamp_dim = np.array([_LAMP_DIM[n] for n in ("red", "yellow", "green")], np.float64)

    # ---- scene -------------------------------------------------------------------------------
    def _nearby(self, world: World) -> _Nearby:
        """The static selection around the ego, reselected once it has moved ``_RESELECT_M`` m."""
        e, near = world.ego, self._near
        if near is None or math.hypot(e.x - near.x, e.y - near.y) > _RESELECT_M:
            # the selection is reused until the ego has moved _RESELECT_M (ranges have that margin)
            st = self._scenery
            dist = np.hypot(st.centre[0] - e.x, st.centre[1] - e.y) - _RESELECT_M
            rows = np.flatnonzero(np.where(st.light < 0, dist < OBJECT_RANGE, dist < _LIGHT_RANGE))
            quads, light, lamp = st.quads.select(rows), st.light[rows], st.lamp[rows]   # copies: the lamp colours
            lamps, bars = np.flatnonzero((lamp >= 0) & (lamp <= 2)), np.flatnonzero(lamp == 3)
            near = self._near = _Nearby(e.x, e.y, quads, np.unique(light[light >= 0]).tolist(), lamps, lamp[lamps],
                                        light[lamps], bars, light[bars])
        return near

    def _static(self, world: World) -> QuadArrays:
        """The static quads near the ego with this frame's lamp colours."""
        near = self._nearby(world)
        states = tuple(_LAMP_STATES[world.lights.state(*self.lights[i], world.time)] for i in near.lights)
        if states != near.states:                        # a light changed: recolour its lamps and stop bar
            table = np.full(len(self.lights), -1)        # light index → state index
            table[near.lights] = states
            lit = table[near.lamp_light] == near.lamp_role
            near.quads.color[:, near.lamp_rows] = np.where(lit[:, None], self._lamp_lit[near.lamp_role],
                                                           self._lamp_dim[near.lamp_role]).T
            near.quads.color[:, near.bar_rows] = self._lamp_lit[table[near.bar_light]].T
            near.states = states
        return near.quads

    # ---- drawing -----------------------------------------------------------------------------
    def render(self, world: World) -> dict[str, np.ndarray]:
        """Render every camera (BGR uint8) and the segmentation (uint8 tags) for the current frame.

        Returns:
            ``{camera name: (H, W, 3) uint8, SEG_MEMBER: (H, W) uint8}``.
        """
        return render_many([(self, world)])[0]

    def _ground(self, world: World, parts: list[QuadArrays], out: dict[str, np.ndarray]) -> list[View]:
        """Every camera's ground, fog and sky into ``out``; the views its quads are still to be painted into."""
        e = world.ego
        views = []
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
                M = M @ cam.band_shift(v0)                                      # band row 0 = image row v0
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
            views.append(View(img, seg, cam.K, R, C, parts, self.gain, self.fog, self.weather.fog_m,
                              self._window_range))
            out[cam.spec.name] = img
            if seg is not None:
                out[SEG_MEMBER] = seg
        return views


def render_many(jobs: Sequence[tuple[Renderer, World]]) -> list[dict[str, np.ndarray]]:
    """:meth:`Renderer.render` of several (renderer, world) pairs at once: the same pictures, cheaper.

    The closed loop renders K routes each step: their actors are built together and every camera of every
    pair is painted in one :func:`~datakit.synth.quads.paint`, so numpy's per-call cost is paid once per
    step rather than once per route.

    Returns:
        Per pair, what :meth:`Renderer.render` returns.
    """
    actors = actor_quads([(r._eye, w) for r, w in jobs])
    outs: list[dict[str, np.ndarray]] = []
    views: list[View] = []
    for (renderer, world), act in zip(jobs, actors):
        parts = [renderer._static(world)] + ([act] if act is not None else [])
        outs.append({})
        views += renderer._ground(world, parts, outs[-1])
    paint(views)
    return outs
