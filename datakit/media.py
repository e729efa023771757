"""Image bytes as logged: decoding (to RGB, gray or segmentation tags) and the checks ingest and verify share.

Every stage that turns JPEG/PNG bytes into arrays goes through this module, so an image is judged
the same way at ingest (:func:`check_image`), in ``datakit verify`` and in the loader.
"""

from __future__ import annotations

import cv2
import numpy as np

from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS
from datakit.schema import NUM_SEG_CLASSES

__all__ = ["check_image", "decode_image", "decode_seg", "decode_gray", "jpeg_reduction", "single_thread_cv"]

_CV_THREADS_SET = False


_MAGIC = {"jpg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
_KIND = {"jpg": "JPEG", "png": "PNG"}
_PNG_IEND = b"IEND\xaeB`\x82"          # IEND chunk type + its fixed CRC: the last 8 bytes of a PNG
_JPEG_EOI = b"\xff\xd9"


def check_image(data: bytes, ext: str, member: str, size: tuple[int, int] | None,
                max_pixels: int = DEFAULT_LIMITS.max_image_pixels) -> tuple[list[str], np.ndarray | None]:
    """Decode one encoded image once and check it; its header first (issue 13 §3: never decode a bomb).

    Args:
        data: the encoded bytes as logged.
        ext: ``"jpg"`` or ``"png"`` (what the file name claims).
        member: ``rgb_*`` (must be 3-channel uint8) or ``seg_*`` (single-channel uint8 PNG, ids
            0..22).
        size: expected ``(width, height)`` in px, or None to skip the size check.
        max_pixels: ``Limits.max_image_pixels``; an image declaring more is not decoded.

    Returns:
        ``(problems, array)``: problems without file prefix, and the decoded array (None when it
        could not be decoded or the bytes are not what the extension says).
    """
    if not data:
        return ["file is empty (0 bytes)"], None
    magic = _MAGIC.get(ext)
    if magic is None:
        return [f"unsupported image type .{ext}, expected .jpg or .png"], None
    if not data.startswith(magic):
        return [f"is not a {_KIND[ext]} file (starts with {data[:8].hex()})"], None
    is_seg = member.startswith("seg_")
    if is_seg and ext != "png":
        return ["segmentation must be a PNG (lossless), got a JPEG"], None
    bomb = pixels_problem(declared_size(data), len(data), max_pixels)
    if bomb is not None:
        return [bomb], None
    if ext == "jpg":
        # OpenCV decodes a truncated JPEG partially without error: require the end-of-image marker
        # (it cannot occur inside entropy-coded data thanks to 0xFF byte stuffing)
        if not (data.endswith(_JPEG_EOI) or data.rstrip(b"\x00").endswith(_JPEG_EOI)):
            return [f"truncated JPEG: no end-of-image marker FFD9 ({len(data)} bytes)"], None
    elif not data.endswith(_PNG_IEND):
        return [f"truncated PNG: no IEND chunk at the end ({len(data)} bytes)"], None
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        return [f"cannot be decoded by OpenCV ({str(e).strip().splitlines()[-1]})"], None
    if arr is None:
        return [f"cannot be decoded by OpenCV ({len(data)} bytes)"], None
    problems = []
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    if is_seg:
        if channels != 1:
            problems.append(f"segmentation must be single-channel, got {channels} channels")
    elif channels != 3:
        problems.append(f"must have 3 channels (BGR), got {channels}")
    if arr.dtype != np.uint8:
        problems.append(f"must be 8-bit (uint8), got {arr.dtype}")
    if size is not None and (arr.shape[1], arr.shape[0]) != size:
        problems.append(f"size must be {size[0]}x{size[1]} (episode.json cameras), got {arr.shape[1]}x{arr.shape[0]}")
    if is_seg and channels == 1 and arr.dtype == np.uint8:
        top = int(arr.max())
        if top >= NUM_SEG_CLASSES:
            bad = np.unique(arr[arr >= NUM_SEG_CLASSES])
            problems.append(f"segmentation ids must be in 0..{NUM_SEG_CLASSES - 1} (CARLA tags), "
                            f"got {', '.join(str(int(b)) for b in bad[:5])}{' ...' if len(bad) > 5 else ''}")
    return problems, arr


def single_thread_cv() -> None:
    # Loader workers are processes; OpenCV's own thread pool would oversubscribe the cores.
    global _CV_THREADS_SET
    if not _CV_THREADS_SET:
        cv2.setNumThreads(1)
        _CV_THREADS_SET = True


def decode_image(data: bytes, color: str = "rgb") -> np.ndarray:
    """Decode JPEG/PNG bytes to ``(H, W, 3)`` RGB or ``(H, W)`` grayscale ``uint8``.

    Raises:
        ValueError: the bytes are empty or not a decodable image.
    """
    single_thread_cv()
    flag = cv2.IMREAD_COLOR_RGB if color == "rgb" else cv2.IMREAD_GRAYSCALE
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag) if data else None
    if img is None:
        raise ValueError(f"not a decodable image ({len(data)} bytes)")
    return img


def decode_seg(data: bytes) -> np.ndarray:
    """Decode a single-channel segmentation PNG to ``(H, W)`` ``uint8`` tags, unchanged.

    Raises:
        ValueError: the bytes are not a decodable image or not single-channel 8-bit.
    """
    single_thread_cv()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise ValueError(f"not a decodable image ({len(data)} bytes)")
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"segmentation must be single-channel uint8, got shape {img.shape} {img.dtype}")
    return img


# libjpeg's DCT-domain scaling (OpenCV IMREAD_REDUCED_*): the IDCT itself produces the 1/f image, so
# a 4× smaller decode costs a fraction of a full one and is close to a full decode + area resize.
_REDUCED_GRAY = {2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
                 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}


def jpeg_reduction(source: tuple[int, int], target: tuple[int, int]) -> int:
    """The DCT scale-down 1/f (f in 8, 4, 2) for decoding a ``source`` (h, w) JPEG that is resized to
    ``target`` (h, w) px; 1 = decode at full scale.

    The largest f whose reduced image (libjpeg rounds up: ⌈side / f⌉) is the target exactly, or at
    least twice the target on both sides, so the area resize that finishes it still averages ≥ 2×2
    pixels per output pixel (close to a full decode + area resize: on synthetic-town frames the mean
    difference is ≤ 0.15 grey levels at exact factors, ≤ 0.3 otherwise; bounded in the tests).
    """
    for f in (8, 4, 2):
        h, w = -(-source[0] // f), -(-source[1] // f)
        if (h, w) == tuple(target) or (h >= 2 * target[0] and w >= 2 * target[1]):
            return f
    return 1


def decode_gray(data: bytes | memoryview, reduce: int = 1) -> np.ndarray:
    """Decode JPEG/PNG bytes straight to ``(H, W)`` gray ``uint8``, a JPEG at 1/``reduce`` scale (2, 4, 8).

    Raises:
        ValueError: the bytes are empty or not a decodable image.
    """
    single_thread_cv()
    flag = _REDUCED_GRAY[reduce] if reduce > 1 else cv2.IMREAD_GRAYSCALE
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag) if len(data) else None
    if img is None:
        raise ValueError(f"not a decodable image ({len(data)} bytes)")
    return img
