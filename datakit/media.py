"""Image bytes as logged: decoding (to RGB, gray or segmentation tags) and the checks ingest and verify share.

Every stage that turns JPEG/PNG bytes into arrays goes through this module, so an image is judged
the same way at ingest (:func:`check_image`), in ``datakit verify`` and in the loader; an image *file* a
command reads (a report's ``topdown.png``, ``curves.png``) comes through :func:`read_image_file`, within the
ingest's bounds.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import simplejpeg

from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, Limits, read_bytes_limited
from datakit.schema import NUM_SEG_CLASSES

__all__ = ["ImageCheck", "check_image", "decode_image", "decode_seg", "decode_gray", "jpeg_reduction",
           "single_thread_cv", "read_image_file", "decoder_identity"]

_CV_THREADS_SET = False


_MAGIC = {"jpg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
_KIND = {"jpg": "JPEG", "png": "PNG"}
_PNG_IEND = b"IEND\xaeB`\x82"          # IEND chunk type + its fixed CRC: the last 8 bytes of a PNG
_JPEG_EOI = b"\xff\xd9"
# JPEGs whose entropy-coded data is checked at 1/8 scale (below): 8-bit, grey or three components,
# Huffman-coded baseline / extended / progressive (SOF0-2) — what cameras write and where OpenCV's and
# simplejpeg's libjpeg-turbo agree. Anything else (CMYK, 12-bit, lossless, arithmetic) is decoded in full
# by OpenCV.
_FAST_SOF = frozenset({0xC0, 0xC1, 0xC2})
# libjpeg complaints that say nothing about the pixels: such a JPEG is judged by OpenCV's full decode.
# TurboJPEG's own API errors name their function ("tj3Decompress8(): ...").
_HARMLESS = ("Warning: unknown JFIF revision", "Unknown Adobe color transform")


class ImageCheck(NamedTuple):
    """What :func:`check_image` found out about one encoded image."""

    problems: list[str]                 # without file prefix; empty when the image is good
    size: tuple[int, int] | None        # (width, height) px when the image decoded, else None
    array: np.ndarray | None            # the pixels when they were decoded in full (every PNG, unusual JPEGs)


def check_image(data: bytes, ext: str, member: str, size: tuple[int, int] | None,
                max_pixels: int = DEFAULT_LIMITS.max_image_pixels) -> ImageCheck:
    """Check one encoded image: header first (never decode a bomb), then one decode.

    A JPEG camera image is not decoded in full: its size and channels come from the
    header, and libjpeg-turbo entropy-decodes every scan at 1/8 scale to grey (simplejpeg, strict),
    which finds what a full decode finds — truncation, undecodable data — plus the corrupt data
    that OpenCV decodes without an error (``Corrupt JPEG data: 89 extraneous bytes before marker
    0xd9`` from a few damaged bytes): such an image is a problem, ``corrupt JPEG data``, judged
    without a further decode (which would print libjpeg's warning to stderr). Only when libjpeg-turbo
    fails outright, or says something harmless, is the JPEG decoded in full by OpenCV, so what was
    undecodable before is reported as before. A PNG is decoded in full (segmentation ids must be read).

    Args:
        data: the encoded bytes as logged.
        ext: ``"jpg"`` or ``"png"`` (what the file name claims).
        member: ``rgb_*`` (must be 3-channel uint8) or ``seg_*`` (single-channel uint8 PNG, ids
            0..22).
        size: expected ``(width, height)`` in px, or None to skip the size check.
        max_pixels: ``Limits.max_image_pixels``; an image declaring more is not decoded.

    Returns:
        The problems (without file prefix), the image's size when it decoded, and the pixels when
        they were decoded in full.
    """
    if not data:
        return ImageCheck(["file is empty (0 bytes)"], None, None)
    magic = _MAGIC.get(ext)
    if magic is None:
        return ImageCheck([f"unsupported image type .{ext}, expected .jpg or .png"], None, None)
    if not data.startswith(magic):
        return ImageCheck([f"is not a {_KIND[ext]} file (starts with {data[:8].hex()})"], None, None)
    is_seg = member.startswith("seg_")
    if is_seg and ext != "png":
        return ImageCheck(["segmentation must be a PNG (lossless), got a JPEG"], None, None)
    header = declared_size(data)
    bomb = pixels_problem(header, len(data), max_pixels)
    if bomb is not None:
        return ImageCheck([bomb], None, None)
    complaint = None
    if ext == "jpg":
        # OpenCV decodes a truncated JPEG partially without error: require the end-of-image marker
        # (it cannot occur inside entropy-coded data thanks to 0xFF byte stuffing)
        if not (data.endswith(_JPEG_EOI) or data.rstrip(b"\x00").endswith(_JPEG_EOI)):
            return ImageCheck([f"truncated JPEG: no end-of-image marker FFD9 ({len(data)} bytes)"], None, None)
        assert header is not None  # pixels_problem refuses a missing header
        if header.marker in _FAST_SOF and header.bit_depth == 8 and header.channels in (1, 3):
            complaint = _jpeg_complaint(data)
            shape = (header.height, header.width) + ((3,) if header.channels == 3 else ())
            if complaint is None:
                return ImageCheck(_pixel_problems(shape, np.dtype(np.uint8), member, size), shape[1::-1], None)
            if _corrupt(complaint) and _decodes_despite(data):
                # a warning, not an error: libjpeg (OpenCV's too) would decode it, printing the same
                # warning to stderr — judged here without that decode, so a log with many damaged
                # frames does not spill libjpeg's messages over the progress bar
                problems = [_corrupt_problem(complaint), *_pixel_problems(shape, np.dtype(np.uint8), member, size)]
                return ImageCheck(problems, shape[1::-1], None)
    elif not data.endswith(_PNG_IEND):
        return ImageCheck([f"truncated PNG: no IEND chunk at the end ({len(data)} bytes)"], None, None)
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        return ImageCheck([f"cannot be decoded by OpenCV ({str(e).strip().splitlines()[-1]})"], None, None)
    if arr is None:
        return ImageCheck([f"cannot be decoded by OpenCV ({len(data)} bytes)"], None, None)
    problems = _pixel_problems(arr.shape, arr.dtype, member, size)
    if complaint is not None and _corrupt(complaint):
        problems.insert(0, _corrupt_problem(complaint))
    if is_seg and arr.ndim == 2 and arr.dtype == np.uint8:
        top = int(arr.max())
        if top >= NUM_SEG_CLASSES:
            bad = np.unique(arr[arr >= NUM_SEG_CLASSES])
            problems.append(f"segmentation ids must be in 0..{NUM_SEG_CLASSES - 1} (CARLA tags), "
                            f"got {', '.join(str(int(b)) for b in bad[:5])}{' ...' if len(bad) > 5 else ''}")
    return ImageCheck(problems, (arr.shape[1], arr.shape[0]), arr)


def read_image_file(path: Path | str, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """An image file's bytes, refused before they are decoded unless it is a regular file within
    ``limits.max_member_bytes`` whose header declares at most ``limits.max_image_pixels`` (issue 20 §3: a 2.6 MB
    PNG may declare 30000×30000 px, 2.7 GB decoded).

    Raises:
        LimitExceeded: too large, no readable image header, or too many pixels declared (the message names the file
            and the limit).
        OSError: missing, unreadable, or not a regular file (a FIFO is refused, not waited on).
    """
    data = read_bytes_limited(Path(path), limits.max_member_bytes, str(path))
    problem = pixels_problem(declared_size(data), len(data), limits.max_image_pixels)
    if problem is not None:
        raise LimitExceeded(f"{path}: {problem}")
    return data


def _corrupt(complaint: str) -> bool:
    """Whether a libjpeg complaint says the data is damaged (not a harmless note, not an API error)."""
    return not (complaint.startswith(_HARMLESS) or "(): " in complaint)


def _corrupt_problem(complaint: str) -> str:
    return (f"corrupt JPEG data: libjpeg reports \"{complaint}\" (OpenCV decodes it anyway, "
            f"to pixels the camera did not produce)")


def _decodes_despite(data: bytes) -> bool:
    """Whether libjpeg-turbo decodes the JPEG when its warnings are not errors (1/8 scale, grey)."""
    try:
        simplejpeg.decode_jpeg(data, colorspace="GRAY", min_height=1, min_width=1, min_factor=8, strict=False)
    except ValueError:
        return False
    return True


def _jpeg_complaint(data: bytes) -> str | None:
    """What libjpeg-turbo says while entropy-decoding every scan of a JPEG (at 1/8 scale, to grey:
    the IDCT of one coefficient per block is all that is left of the pixel work); None when it
    decodes without a warning or an error."""
    try:
        simplejpeg.decode_jpeg(data, colorspace="GRAY", min_height=1, min_width=1, min_factor=8, strict=True)
    except ValueError as e:
        return str(e).strip() or "unknown error"
    return None


def _pixel_problems(shape: tuple[int, ...], dtype: np.dtype, member: str, size: tuple[int, int] | None) -> list[str]:
    """Channels, sample type and size of a decoded (or header-described) image of ``member``."""
    problems = []
    channels = 1 if len(shape) == 2 else shape[2]
    if member.startswith("seg_"):
        if channels != 1:
            problems.append(f"segmentation must be single-channel, got {channels} channels")
    elif channels != 3:
        problems.append(f"must have 3 channels (BGR), got {channels}")
    if dtype != np.uint8:
        problems.append(f"must be 8-bit (uint8), got {dtype}")
    if size is not None and (shape[1], shape[0]) != size:
        problems.append(f"size must be {size[0]}x{size[1]} (episode.json cameras), got {shape[1]}x{shape[0]}")
    return problems


def single_thread_cv() -> None:
    # Loader workers are processes; OpenCV's own thread pool would oversubscribe the cores.
    global _CV_THREADS_SET
    if not _CV_THREADS_SET:
        cv2.setNumThreads(1)
        _CV_THREADS_SET = True


def decoder_identity() -> str:
    """Which decoder turns stored image bytes into the pixels the loader feeds a network: part of the
    preprocessing fingerprint, so a cache of vectors made from another decoder's pixels (another OpenCV, or a
    GPU decoder one day) fails the cache's key check instead of being used."""
    return f"opencv-imdecode {cv2.__version__}"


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
