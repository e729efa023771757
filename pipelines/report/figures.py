"""Figures inlined in the report: matplotlib (Agg, no pyplot state) and image arrays, as PNG ``data:`` URIs.

Output is a function of the inputs: fixed style settings (not the user's matplotlibrc), no ``Software``
or date metadata in the PNG, images encoded by OpenCV with fixed parameters. A picture file under DIR is read
within the ingest's bounds (:func:`datakit.media.read_image_file`: file size, declared pixels; a FIFO refused);
one beyond them is named in a note where it would have been, never decoded.
"""

from __future__ import annotations

import base64
import io
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from datakit.media import read_image_file
from pipelines.report.config import ReportConfig
from pipelines.report.html import Raw, esc, note

__all__ = ["PNG_SIGNATURE", "png_img", "png_file", "figure", "figure_png", "bgr_png"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Style fixed here so the PNG bytes do not depend on a matplotlibrc; the DejaVu fonts ship with matplotlib.
_RC = {"font.family": "DejaVu Sans", "font.size": 9.0, "axes.titlesize": 10.0, "axes.labelsize": 9.0,
       "xtick.labelsize": 8.0, "ytick.labelsize": 8.0, "legend.fontsize": 8.0, "figure.dpi": 100.0,
       "savefig.dpi": 100.0, "axes.grid": True, "grid.alpha": 0.3, "axes.spines.top": False,
       "axes.spines.right": False, "path.simplify": True, "svg.hashsalt": "datakit"}


def png_img(png: bytes, alt: Any, cls: str | None = None, width: int | None = None) -> Raw:
    """An ``<img>`` holding PNG bytes as a ``data:`` URI (``alt`` escaped; ``cls`` a fixed class name)."""
    uri = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
    extra = (f' class="{esc(cls)}"' if cls else "") + (f' width="{int(width)}"' if width else "")
    return Raw(f'<img src="{uri}" alt="{esc(alt)}"{extra}>')


def png_file(path: Path, alt: Any, cfg: ReportConfig, cls: str | None = None, max_px: int | None = None) -> Raw:
    """An ``<img>`` of a PNG file under DIR, read within the ingest's bounds and shrunk to ``max_px`` (longest
    side) when given; a note naming the file and the reason where it cannot be shown."""
    try:
        data = read_image_file(path)
    except (OSError, ValueError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e).removeprefix(f"{path}: ")
        return note(f"{cfg.rel(path)}: not shown ({cfg.scrub(reason)})")
    if not data.startswith(PNG_SIGNATURE):
        return note(f"{cfg.rel(path)}: not shown (not a PNG file)")
    return png_img(_shrunk(data, max_px) if max_px else data, alt, cls=cls)


def _shrunk(png: bytes, max_px: int) -> bytes:
    """The picture shrunk to ``max_px`` (area resampling; deterministic bytes): dozens of routes stay light."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None or max(img.shape[:2]) <= max_px:
        return png
    k = max_px / max(img.shape[:2])
    return bgr_png(cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_AREA))


MP4_BRAND = b"ftyp"                                   # bytes 4..8 of an MP4 (ISO BMFF) file


def mp4_video(mp4: bytes, label: Any, width: int | None = None) -> Raw:
    """A ``<video>`` holding H.264 MP4 bytes as a ``data:`` URI: plays offline in any browser (``label`` escaped)."""
    uri = "data:video/mp4;base64," + base64.b64encode(mp4).decode("ascii")
    extra = f' width="{int(width)}"' if width else ""
    return Raw(f'<video controls muted loop playsinline preload="metadata" aria-label="{esc(label)}"{extra} '
               f'src="{uri}"></video>')


@contextmanager
def figure(width_in: float, height_in: float, **subplots: Any) -> Iterator[tuple[Any, Any]]:
    """A matplotlib ``(Figure, axes)`` with the report's fixed style (Agg canvas, no global pyplot figure).

    Args:
        width_in: figure width, inches (100 px each).
        height_in: figure height, inches.
        **subplots: passed to ``Figure.subplots`` (``nrows``, ``ncols``, ``squeeze``, …).
    """
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with matplotlib.rc_context(_RC):
        fig = Figure(figsize=(width_in, height_in), layout="constrained")
        FigureCanvasAgg(fig)
        yield fig, fig.subplots(**subplots)


def figure_png(fig: Any) -> bytes:
    """PNG bytes of a figure, without the ``Software`` metadata (so equal inputs give equal bytes)."""
    import matplotlib

    buf = io.BytesIO()
    with matplotlib.rc_context(_RC):
        fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def bgr_png(image: Any) -> bytes:
    """PNG bytes of a uint8 BGR (or gray) image array (OpenCV, default compression)."""
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - cv2 encodes any uint8 array
        raise ValueError("cannot encode the image as PNG")
    return buf.tobytes()
