"""What a PNG or JPEG says about itself in its header — width, height, channels — read without decoding.

Checking the declared size first is what keeps a 2.6 MB PNG declaring 30000×30000 px (or a 3 KB
JPEG declaring 20000×20000 px) from being decoded into gigabytes: the ingest
validator (:func:`datakit.media.check_image`) and every reader that needs an image's shape use
:func:`declared_size` and compare it with ``Limits.max_image_pixels`` before any decoder runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from datakit.limits import format_bytes

__all__ = ["ImageHeader", "declared_size", "pixels_problem"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}      # IHDR colour type → channels after decoding (palette → 3)
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic); not DHT/JPG/DAC.
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE = frozenset({0x01, *range(0xD0, 0xD9)})   # TEM, RSTn, SOI: no length field


@dataclass(frozen=True)
class ImageHeader:
    """An image's declared geometry."""

    kind: str          # "png" | "jpg"
    width: int         # px
    height: int        # px
    channels: int      # after decoding (PNG palette → 3)
    bit_depth: int     # bits per sample (PNG IHDR; JPEG sample precision)
    # JPEG start-of-frame marker (0xC0 baseline, 0xC2 progressive, …); 0 for PNG
    marker: int = field(default=0, compare=False)

    @property
    def pixels(self) -> int:
        return self.width * self.height


def declared_size(data: bytes) -> ImageHeader | None:
    """The header of PNG or JPEG bytes, or None when there is no readable header (not an image,
    a PNG without its IHDR chunk first, a JPEG with no start-of-frame before its scan data)."""
    if data[:8] == _PNG_SIGNATURE:
        if len(data) < 33 or data[12:16] != b"IHDR":
            return None
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return ImageHeader("png", width, height, _PNG_CHANNELS.get(data[25], 0), data[24])
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None                                  # not at a marker: corrupt
        marker = data[i + 1]
        if marker == 0xFF:                               # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):                       # end of image / start of scan before any frame header
            return None
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _SOF:
            if i + 10 > n or length < 8:
                return None
            precision = data[i + 4]
            height = int.from_bytes(data[i + 5:i + 7], "big")
            width = int.from_bytes(data[i + 7:i + 9], "big")
            return ImageHeader("jpg", width, height, data[i + 9], precision, marker)
        if length < 2:
            return None
        i += 2 + length
    return None


def pixels_problem(header: ImageHeader | None, size: int, max_pixels: int) -> str | None:
    """Why an image must not be decoded, judged from its header alone; None when it may be.

    Args:
        header: :func:`declared_size` of the bytes.
        size: the number of bytes (for the message).
        max_pixels: ``Limits.max_image_pixels``.
    """
    if header is None:
        return f"has no readable image header (no PNG IHDR / JPEG frame header; {format_bytes(size)})"
    if header.width == 0 or header.height == 0:
        return f"declares an empty image ({header.width}x{header.height} px)"
    if header.pixels > max_pixels:
        return (f"declares {header.width}x{header.height} px ({header.pixels:,} pixels) in {format_bytes(size)}, "
                f"more than max_image_pixels ({max_pixels:,}); not decoded")
    return None
