"""Image headers read without decoding: what a PNG/JPEG declares, and bombs judged by it."""

from __future__ import annotations

import struct
import time
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.imagesize import ImageHeader, declared_size, pixels_problem
from datakit.media import check_image


def png_bomb(w: int, h: int) -> bytes:
    """A valid-looking PNG declaring w×h px whose IDAT inflates to megabytes (as a hostile logger writes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * (2 << 20), 9)) + chunk(b"IEND", b""))


def jpeg_bomb(w: int, h: int) -> bytes:
    """A small real JPEG whose frame header is rewritten to declare w×h px."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5:i + 7], data[i + 7:i + 9] = h.to_bytes(2, "big"), w.to_bytes(2, "big")
    return bytes(data)


@pytest.mark.parametrize("ext, shape, channels", [(".png", (10, 20, 3), 3), (".png", (7, 5), 1),
                                                  (".jpg", (10, 20, 3), 3), (".jpg", (9, 4), 1)])
def test_declared_size_matches_what_opencv_decodes(ext: str, shape: tuple, channels: int) -> None:
    data = cv2.imencode(ext, np.zeros(shape, np.uint8))[1].tobytes()
    header = declared_size(data)
    assert header == ImageHeader(ext[1:].replace("jpeg", "jpg"), shape[1], shape[0], channels, 8)


def test_bombs_are_refused_by_their_header_before_any_decoder_runs() -> None:
    png, jpg = png_bomb(30000, 30000), jpeg_bomb(20000, 20000)
    assert len(png) < 3 * 2**20 and len(jpg) < 4096
    t0 = time.perf_counter()
    for data, ext, want in ((png, "png", "declares 30000x30000 px (900,000,000 pixels)"),
                            (jpg, "jpg", "declares 20000x20000 px (400,000,000 pixels)")):
        problems, size, arr = check_image(data, ext, "rgb_front", None)
        assert arr is None and size is None and problems[0].startswith(want)
        assert "more than max_image_pixels (67,108,864); not decoded" in problems[0]
    assert time.perf_counter() - t0 < 1.0            # a decode of either would take seconds and gigabytes
    assert check_image(png_bomb(64, 64), "png", "rgb_front", None, max_pixels=1000).problems[0].startswith(
        "declares 64x64 px (4,096 pixels)")


def test_headerless_or_empty_images_are_problems() -> None:
    assert pixels_problem(None, 10, 100).startswith("has no readable image header")
    assert pixels_problem(ImageHeader("png", 0, 5, 3, 8), 10, 100) == "declares an empty image (0x5 px)"
    assert declared_size(b"\xff\xd8\xff\xda\x00\x02") is None          # scan data before any frame header


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64), st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8", b"\xff\xd8\xff\xc0"]))
def test_arbitrary_bytes_never_raise(tail: bytes, head: bytes) -> None:
    header = declared_size(head + tail)
    assert header is None or (header.width >= 0 and header.height >= 0)
    pixels_problem(header, len(tail), 100)
