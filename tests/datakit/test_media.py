"""Tests of datakit.media.check_image: JPEGs validated at entropy-decode cost, corrupt data found,
and nothing the full OpenCV decode of before caught escapes."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS
from datakit.media import check_image
from datakit.schema import NUM_SEG_CLASSES, SEG_MEMBER

SIZE = (256, 256)


def reference_check(data: bytes, ext: str, member: str,
                    size: tuple[int, int] | None) -> tuple[list[str], np.ndarray | None]:
    """The image check decoding every image in full with OpenCV, kept as the oracle."""
    if not data:
        return ["file is empty (0 bytes)"], None
    magic = {"jpg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}[ext]
    if not data.startswith(magic):
        return ["is not a ... file"], None
    is_seg = member.startswith("seg_")
    if is_seg and ext != "png":
        return ["segmentation must be a PNG"], None
    bomb = pixels_problem(declared_size(data), len(data), DEFAULT_LIMITS.max_image_pixels)
    if bomb is not None:
        return [bomb], None
    if ext == "jpg":
        if not (data.endswith(b"\xff\xd9") or data.rstrip(b"\x00").endswith(b"\xff\xd9")):
            return ["truncated JPEG"], None
    elif not data.endswith(b"IEND\xaeB`\x82"):
        return ["truncated PNG"], None
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        arr = None
    if arr is None:
        return ["cannot be decoded by OpenCV"], None
    problems = []
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    if channels != (1 if is_seg else 3):
        problems.append("channels")
    if arr.dtype != np.uint8:
        problems.append("dtype")
    if size is not None and (arr.shape[1], arr.shape[0]) != size:
        problems.append("size")
    if is_seg and channels == 1 and arr.dtype == np.uint8 and int(arr.max()) >= NUM_SEG_CLASSES:
        problems.append("ids")
    return problems, arr


@functools.lru_cache(maxsize=1)
def town_images() -> dict[str, tuple[bytes, ...]]:
    """Real synthetic-town images: camera JPEGs as `datakit synth` writes them (baseline), the same pixels
    re-encoded progressive and with restart markers, and segmentation PNGs (made once per test process)."""
    from datakit.synth import SynthConfig, synthesize

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        synthesize(SynthConfig(out=root, episodes=1, frames=3, size=SIZE[0], seed=3))
        jpgs = tuple(p.read_bytes() for p in sorted(root.glob("*/rgb_*/*.jpg")))
        segs = tuple(p.read_bytes() for p in sorted(root.glob(f"*/{SEG_MEMBER}/*.png")))
    pixels = [cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR) for d in jpgs[:4]]
    return {
        "baseline": jpgs,
        "progressive": tuple(cv2.imencode(".jpg", p, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes() for p in pixels),
        "restart": tuple(cv2.imencode(".jpg", p, [cv2.IMWRITE_JPEG_RST_INTERVAL, 4])[1].tobytes() for p in pixels),
        "seg": segs,
    }


@pytest.fixture
def town() -> dict[str, tuple[bytes, ...]]:
    return town_images()


def _scan(data: bytes) -> tuple[int, int]:
    """(first, end) byte of the entropy-coded data after a JPEG's last SOS header."""
    sos = data.rindex(b"\xff\xda")
    return sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big"), len(data) - 2


def _flip(data: bytes, first: int, n: int) -> bytes:
    out = bytearray(data)
    out[first:first + n] = bytes(b ^ 0xFF for b in out[first:first + n])
    return bytes(out)


# ---- the corrupt JPEG OpenCV decodes "successfully" -------------------------------------------------

def test_flipped_bytes_in_the_scan_are_corrupt_data_opencv_decodes_anyway(town, capfd):
    flagged = 0
    for data in town["baseline"]:
        first, end = _scan(data)
        bad = _flip(data, (first + end) // 2, 40)          # 40 bytes inverted in the middle of the scan
        for flag in (cv2.IMREAD_UNCHANGED, cv2.IMREAD_GRAYSCALE, cv2.IMREAD_REDUCED_GRAYSCALE_8):
            assert cv2.imdecode(np.frombuffer(bad, np.uint8), flag) is not None   # why OpenCV alone cannot tell
        assert reference_check(bad, "jpg", "rgb_front", SIZE)[0] == []            # and why it passed before
        capfd.readouterr()                                   # OpenCV's decodes above print libjpeg's warning
        problems, size, arr = check_image(bad, "jpg", "rgb_front", SIZE)
        if problems:
            flagged += 1
            assert len(problems) == 1 and problems[0].startswith('corrupt JPEG data: libjpeg reports "')
            assert problems[0].endswith("(OpenCV decodes it anyway, to pixels the camera did not produce)")
            assert size == SIZE and arr is None            # judged from the header and the 1/8-scale decode
        assert capfd.readouterr().err == ""                  # no libjpeg message over the user's progress bar
    # JPEG has no checksum: damage after which the Huffman decoder falls back into step is invisible to any
    # decoder (about 1 in 5 of such damages on town frames, docs/raw-log-format.md § Validation)
    assert flagged >= 2 * len(town["baseline"]) // 3, flagged


def test_truncated_jpeg_with_an_end_marker_appended_is_corrupt(town):
    data = town["baseline"][1]
    cut = data[: len(data) * 2 // 3] + b"\xff\xd9"
    assert reference_check(cut, "jpg", "rgb_front", SIZE)[0] == []
    assert check_image(cut, "jpg", "rgb_front", SIZE).problems == [
        'corrupt JPEG data: libjpeg reports "Corrupt JPEG data: premature end of data segment" '
        '(OpenCV decodes it anyway, to pixels the camera did not produce)']


# ---- nothing caught before escapes ------------------------------------------------------------------

def _damage(data: bytes, kind: str, at: float, value: int, n: int) -> bytes:
    k = int(at * (len(data) - n - 1))
    if kind == "byte":
        return data[:k] + bytes([value]) + data[k + 1:]
    if kind == "bit":
        return data[:k] + bytes([data[k] ^ (1 << (value % 8))]) + data[k + 1:]
    if kind == "flip":
        return _flip(data, k, n)
    if kind == "delete":
        return data[:k] + data[k + n:]
    if kind == "insert":
        return data[:k] + bytes([value]) * n + data[k:]
    return data[: max(1, k)] + (b"\xff\xd9" if value % 2 else b"")          # "cut", maybe end marker appended


@settings(max_examples=300, deadline=None)
@given(source=st.sampled_from(["baseline", "progressive", "restart", "seg"]), pick=st.integers(0, 11),
       kind=st.sampled_from(["byte", "bit", "flip", "delete", "insert", "cut"]), at=st.floats(0, 1),
       value=st.integers(0, 255), n=st.integers(1, 40))
def test_whatever_the_full_decode_rejected_is_still_rejected(source, pick, kind, at, value, n):
    images = town_images()[source]
    data = _damage(images[pick % len(images)], kind, at, value, n)
    ext, member = ("png", SEG_MEMBER) if source == "seg" else ("jpg", "rgb_front")
    before, arr = reference_check(data, ext, member, SIZE)
    now = check_image(data, ext, member, SIZE)
    if before:
        assert now.problems, (before, kind)
    elif now.problems:     # stricter only where libjpeg reports corrupt data
        assert ext == "jpg" and now.problems[0].startswith("corrupt JPEG data"), now.problems
    else:
        assert now.size == (arr.shape[1], arr.shape[0])


@pytest.mark.parametrize("source", ["baseline", "progressive", "restart", "seg"])
def test_good_town_images_pass_with_their_size(town, source):
    for data in town[source]:
        ext, member = ("png", SEG_MEMBER) if source == "seg" else ("jpg", "rgb_front")
        problems, size, arr = check_image(data, ext, member, SIZE)
        assert problems == [] and size == SIZE
        assert (arr is not None) == (ext == "png")       # a camera JPEG is not decoded in full


# ---- the header stands in for the decode -------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 90), w=st.integers(1, 90), gray=st.booleans(), progressive=st.booleans(),
       restart=st.integers(0, 3), sampling=st.sampled_from([0x411111, 0x221111, 0x211111, 0x121111, 0x111111]))
def test_header_size_and_channels_are_what_opencv_decodes(h, w, gray, progressive, restart, sampling):
    img = np.random.default_rng(h * 97 + w).integers(0, 255, (h, w) if gray else (h, w, 3), dtype=np.uint8)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive), cv2.IMWRITE_JPEG_RST_INTERVAL,
                                      restart, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling])[1].tobytes()
    full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    problems, size, _ = check_image(data, "jpg", "rgb_front", (w, h))
    assert size == (full.shape[1], full.shape[0]) == (w, h)
    assert problems == ([] if full.ndim == 3 else ["must have 3 channels (BGR), got 1"])


def test_unusual_jpegs_are_decoded_in_full_by_opencv_as_before():
    pil = pytest.importorskip("PIL.Image")
    import io

    buf = io.BytesIO()
    pil.new("CMYK", (24, 16), (10, 200, 30, 0)).save(buf, format="JPEG")       # 4 components: not the fast path
    data = buf.getvalue()
    problems, size, arr = check_image(data, "jpg", "rgb_front", (24, 16))
    assert (problems, size) == (reference_check(data, "jpg", "rgb_front", (24, 16))[0], (24, 16))
    assert arr is not None and arr.shape == (16, 24, 3)


def test_a_harmless_libjpeg_warning_leaves_the_verdict_to_opencv():
    data = bytearray(cv2.imencode(".jpg", np.full((16, 16, 3), 90, np.uint8))[1].tobytes())
    app0 = data.index(b"JFIF\x00")
    data[app0 + 5] = 2                                   # JFIF version 2.01: libjpeg warns, nothing is wrong
    problems, size, arr = check_image(bytes(data), "jpg", "rgb_front", (16, 16))
    assert problems == [] and size == (16, 16) and arr is not None
