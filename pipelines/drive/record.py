"""What ``datakit drive --record`` writes per route: the front-camera video and the top-down picture.

- ``front.mp4`` (H.264, yuv420p, ``+faststart``, through PyAV: what every browser plays, so the report embeds
  it) or ``front.gif`` (Pillow): the camera the policy saw, scaled up, with the
  predicted waypoints projected onto the ground (the pinhole model of ``datakit show``), the command, the
  speed and the target speed written on it;
- ``topdown.png``: the town's map around the route, the planned route (blue), the driven path (green), the
  start (white) and the goal (black ring), and every logged event marked (collisions red ×, off road orange,
  lane invasions yellow, red lights magenta, route deviation purple, timeout/blocked black); the report's
  closed-loop section embeds it.

Nothing here changes what is driven: recording reads the frames and the logs.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import cv2
import numpy as np

from datakit.outputs import write_atomic
from datakit.schema import COMMAND_NAMES
from datakit.store.show import project_ground_points
from datakit.synth import Town

__all__ = ["VIDEO_FORMATS", "VIDEO_FILE", "VideoRecorder", "overlay", "topdown", "write_topdown"]

VIDEO_FORMATS = ("mp4", "gif")
VIDEO_FILE = {"mp4": "front.mp4", "gif": "front.gif"}
_EVENT_COLORS = {"collision": (40, 40, 230), "off_road": (0, 140, 255), "lane_invasion": (0, 215, 255),
                 "red_light": (200, 0, 200), "route_deviation": (160, 40, 120), "timeout": (0, 0, 0),
                 "blocked": (0, 0, 0)}          # BGR
_MAX_SIDE = 960                                  # px, longest side of a top-down picture, at most ...
_MIN_SIDE = 480                                  # px, ... and at least (small routes are drawn larger)
_H264 = {"crf": "23", "preset": "veryfast", "threads": "1"}   # one thread: the same frames give the same bytes
_MARGIN_M = 15.0                                 # m of map around the route


def overlay(image: np.ndarray, camera: Mapping[str, Any], waypoints: np.ndarray | None, command: int | None,
            speed: float, target_speed: float | None, scale: int = 4) -> np.ndarray:
    """The camera image ``scale``× larger with the waypoints, the command and the speeds drawn on it."""
    h, w = image.shape[:2]
    big = cv2.resize(image, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    if waypoints is not None and len(waypoints):
        uv = project_ground_points(np.asarray(waypoints, np.float64), camera, w, h) * scale
        for u, v in uv:
            if np.isfinite(u) and np.isfinite(v) and -1e4 < u < 1e4 and -1e4 < v < 1e4:
                cv2.circle(big, (int(round(u)), int(round(v))), max(2, scale), (0, 255, 0), -1, cv2.LINE_AA)
    text = [COMMAND_NAMES.get(int(command), str(command)) if command is not None else "",
            f"v {speed:.1f} m/s" + (f" -> {target_speed:.1f}" if target_speed is not None else "")]
    if waypoints is not None and len(waypoints):
        text.append("wp " + " ".join(f"({x:.1f},{y:.1f})" for x, y in np.asarray(waypoints)))
    _caption(big, text)
    return big


def _caption(img: np.ndarray, lines: Sequence[str]) -> None:
    """White text on a dark band at the top of ``img`` (in place)."""
    lines = [t for t in lines if t]
    if not lines:
        return
    band = img[: 6 + 13 * len(lines)]
    band[:] = (band * 0.45).astype(np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(img, line, (4, 13 + 13 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)


class VideoRecorder:
    """Frames of one route into ``front.mp4`` (streamed) or ``front.gif`` (kept as palette frames, saved on close).

    Args:
        path: the video file.
        fmt: ``"mp4"`` or ``"gif"``.
        fps: frames per second (the simulation's).
    """

    def __init__(self, path: Path, fmt: str, fps: float) -> None:
        if fmt not in VIDEO_FORMATS:
            raise ValueError(f"video format must be one of {', '.join(VIDEO_FORMATS)}, got {fmt!r}")
        self.path, self.fmt, self.fps = Path(path), fmt, fps
        self._container: Any = None
        self._stream: Any = None
        self._frames: list[Any] = []

    def _open(self, h: int, w: int) -> None:
        import av

        self._container = av.open(str(self.path), "w", options={"movflags": "+faststart"})   # playable while loading
        stream = self._container.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = w + w % 2, h + h % 2, "yuv420p"       # 4:2:0 needs even sides
        stream.options = dict(_H264)
        self._stream = stream

    def add(self, frame: np.ndarray) -> None:
        """Append one BGR uint8 frame (all frames of a video have one size)."""
        if self.fmt == "mp4":
            import av

            if self._container is None:
                self._open(*frame.shape[:2])
            h, w = self._stream.height, self._stream.width
            if frame.shape[:2] != (h, w):                                    # odd sides: pad by a black pixel
                frame = cv2.copyMakeBorder(frame, 0, h - frame.shape[0], 0, w - frame.shape[1], cv2.BORDER_CONSTANT)
            for packet in self._stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="bgr24")):
                self._container.mux(packet)
        else:
            from PIL import Image

            self._frames.append(Image.fromarray(frame[:, :, ::-1]).quantize(colors=64))

    def close(self) -> None:
        """Finish the file."""
        if self._container is not None:
            for packet in self._stream.encode():                           # flush the encoder
                self._container.mux(packet)
            self._container.close()
            self._container = self._stream = None
        if self._frames:
            self._frames[0].save(self.path, save_all=True, append_images=self._frames[1:], loop=0,
                                 duration=int(round(1000 / self.fps)))
            self._frames = []


def topdown(town: Town, route_xy: np.ndarray, path_xy: np.ndarray, events: Iterable[Mapping[str, Any]],
            title: str = "") -> np.ndarray:
    """The top-down picture of one run (BGR uint8).

    Args:
        town: the town driven in.
        route_xy: (N, 2) m, the planned route, world frame.
        path_xy: (M, 2) m, the ego's positions, one per step.
        events: ``events.jsonl`` objects (``x``, ``y``, ``kind``).
        title: a line written in the corner (policy, route, how it ended).
    """
    pts = np.concatenate([route_xy, path_xy]) if len(path_xy) else route_xy
    lo, hi = pts.min(axis=0) - _MARGIN_M, pts.max(axis=0) + _MARGIN_M
    m = town.map_from_world()
    corners = np.array([[lo[0], hi[1], 1.0], [hi[0], lo[1], 1.0]]) @ m.T          # top-left, bottom-right px
    h_map, w_map = town.colors.shape[:2]
    u0, v0 = (int(np.clip(np.floor(c), 0, lim)) for c, lim in zip(corners[0, :2], (w_map, h_map)))
    u1, v1 = (int(np.clip(np.ceil(c), 0, lim)) for c, lim in zip(corners[1, :2], (w_map, h_map)))
    crop = town.colors[v0:max(v1, v0 + 1), u0:max(u1, u0 + 1)]
    side = max(crop.shape[:2])
    k = min(_MAX_SIDE / side, max(1.0, _MIN_SIDE / side))                        # 480 to 960 px on its long side
    img = cv2.resize(crop, None, fx=k, fy=k, interpolation=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR)
    img = cv2.addWeighted(img, 0.6, np.full_like(img, 255), 0.4, 0.0)            # fade the map under the drawing

    def px(xy: np.ndarray) -> np.ndarray:
        uv = np.column_stack([xy, np.ones(len(xy))]) @ m.T                        # (N, 3) map px
        return np.round((uv[:, :2] - (u0, v0)) * k).astype(np.int32)

    cv2.polylines(img, [px(route_xy).reshape(-1, 1, 2)], False, (200, 120, 40), 3, cv2.LINE_AA)
    if len(path_xy) > 1:
        cv2.polylines(img, [px(path_xy).reshape(-1, 1, 2)], False, (40, 170, 40), 2, cv2.LINE_AA)
    start, goal = px(route_xy[:1])[0], px(route_xy[-1:])[0]
    cv2.circle(img, tuple(int(v) for v in start), 6, (255, 255, 255), -1, cv2.LINE_AA)
    cv2.circle(img, tuple(int(v) for v in start), 6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.circle(img, tuple(int(v) for v in goal), 7, (0, 0, 0), 2, cv2.LINE_AA)
    for e in events:
        u, v = px(np.array([[e["x"], e["y"]]]))[0]
        color = _EVENT_COLORS.get(e["kind"], (0, 0, 0))
        if e["kind"] == "collision":
            cv2.drawMarker(img, (int(u), int(v)), color, cv2.MARKER_TILTED_CROSS, 14, 3, cv2.LINE_AA)
        else:
            cv2.circle(img, (int(u), int(v)), 5, color, -1, cv2.LINE_AA)
    _caption(img, [title])
    return img


def write_topdown(path: Path, town: Town, route_xy: np.ndarray, path_xy: Sequence[Sequence[float]],
                  events: Iterable[Mapping[str, Any]], title: str = "") -> None:
    """:func:`topdown` as a PNG file."""
    img = topdown(town, np.asarray(route_xy, np.float64), np.asarray(path_xy, np.float64).reshape(-1, 2),
                  list(events), title)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the top-down picture")
    write_atomic(Path(path), buf.tobytes())
