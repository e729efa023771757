"""Tests of datakit.load.preprocess: fingerprint stability, validation, decode and geometry."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import ConfigError
from datakit.imagesize import declared_size
from datakit.load.preprocess import Preprocess
from datakit.media import decode_gray, decode_image, decode_seg, jpeg_reduction

BASE = Preprocess(color="rgb", crop=(2, 3, 20, 24), resize=(16, 16), rotate=0.0, mean=(0.5, 0.4, 0.3),
                  std=(0.2, 0.2, 0.2))


@pytest.mark.parametrize("change", [
    {"color": "gray", "mean": 0.5, "std": 0.2},
    {"crop": (2, 3, 20, 23)}, {"crop": None},
    {"resize": (16, 15)}, {"resize": None},
    {"rotate": 90.0}, {"rotate": 0.5},
    {"mean": (0.5, 0.4, 0.31)}, {"std": (0.2, 0.2, 0.21)}, {"mean": None, "std": None},
    {"decode": "full"},
])
def test_fingerprint_changes_with_every_option(change):
    assert dataclasses.replace(BASE, **change).fingerprint() != BASE.fingerprint()


def test_fingerprint_only_changes_with_options():
    same = Preprocess(color="rgb", crop=[2, 3, 20, 24], resize=[16, 16], rotate=0, mean=[0.5, 0.4, 0.3],
                      std=[0.2, 0.2, 0.2])
    assert same.fingerprint() == BASE.fingerprint()
    assert Preprocess.from_dict(BASE.to_dict()).fingerprint() == BASE.fingerprint()
    # stable across processes (no hash randomisation, no object ids)
    code = ("from datakit.load.preprocess import Preprocess; print(Preprocess(color='rgb', crop=(2,3,20,24), "
            "resize=(16,16), mean=(0.5,0.4,0.3), std=(0.2,0.2,0.2)).fingerprint())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == BASE.fingerprint()
    assert len(BASE.fingerprint()) == 16


@pytest.mark.parametrize("kwargs, message", [
    ({"color": "bgr"}, "preprocess.color: expected one of rgb, gray, got 'bgr'"),
    ({"resize": (0, 4)}, "preprocess.resize: expected two positive integers"),
    ({"crop": (0, 0, 4)}, "preprocess.crop: expected (top ≥ 0, left ≥ 0, height > 0, width > 0)"),
    ({"mean": 0.5}, "preprocess.mean/std: give both"),
    ({"mean": (0.5, 0.5), "std": (1, 1)}, "preprocess.mean: expected 1 or 3 values"),
    ({"mean": 0.5, "std": 0.0}, "preprocess.std: expected values > 0"),
    ({"rotate": float("inf")}, "preprocess.rotate: expected finite degrees"),
])
def test_validation_names_the_option(kwargs, message):
    with pytest.raises(ConfigError, match=__import__("re").escape(message)):
        Preprocess(**kwargs)


def _jpeg(h: int, w: int, seed: int = 0) -> tuple[bytes, np.ndarray]:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)      # lossless, so the decoded pixels are known exactly
    assert ok
    return buf.tobytes(), img[:, :, ::-1]     # written as BGR, decoded as RGB


@settings(max_examples=40, deadline=None)
@given(h=st.integers(8, 40), w=st.integers(8, 40), color=st.sampled_from(["rgb", "gray"]),
       crop=st.booleans(), resize=st.one_of(st.none(), st.tuples(st.integers(1, 30), st.integers(1, 30))),
       turns=st.integers(0, 3), angle=st.sampled_from([0.0, 12.5]))
def test_output_shape_matches_output_size(h, w, color, crop, resize, turns, angle):
    data, _ = _jpeg(h, w)
    pre = Preprocess(color=color, crop=(1, 2, h - 2, w - 3) if crop else None, resize=resize,
                     rotate=90.0 * turns + angle)
    img = pre.image(data)
    assert img.shape == (*pre.output_size(h, w), pre.channels) and img.dtype == np.uint8


def test_geometry_is_exact_and_seg_uses_nearest():
    data, rgb = _jpeg(20, 30)
    pre = Preprocess(crop=(2, 4, 10, 20), rotate=270)
    assert np.array_equal(pre.image(data), np.rot90(rgb[2:12, 4:24], 3))
    seg = np.random.default_rng(1).integers(0, 23, (20, 30), dtype=np.uint8)
    out = Preprocess(resize=(40, 60), rotate=33.0).seg(cv2.imencode(".png", seg)[1].tobytes())
    assert out.shape == (40, 60) and set(np.unique(out)) <= set(range(23))


def test_normalise_per_channel():
    pre = Preprocess(mean=(0.5, 0.25, 0.0), std=(0.5, 0.25, 1.0))
    batch = np.full((2, 1, 3, 2, 2), 255, np.uint8)
    out = pre.normalise(batch)
    assert out.dtype == np.float32
    assert np.allclose(out[0, 0, :, 0, 0], [1.0, 3.0, 1.0])
    assert Preprocess().normalise(batch) is batch


def test_decoders_reject_garbage():
    with pytest.raises(ValueError, match="not a decodable image"):
        decode_image(b"\x00garbage" * 20)
    with pytest.raises(ValueError, match="not a decodable image \\(0 bytes\\)"):
        decode_image(b"")
    rgb_png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()
    with pytest.raises(ValueError, match="segmentation must be single-channel uint8"):
        decode_seg(rgb_png)
    with pytest.raises(ValueError, match="crop \\(0, 0, 8, 8\\) does not fit a 4×4 image"):
        Preprocess(crop=(0, 0, 8, 8)).image(rgb_png)


@pytest.mark.parametrize("pre", [Preprocess(), Preprocess(color="gray"), Preprocess(rotate=360.0),
                                 Preprocess(color="gray", resize=(4, 5)), Preprocess(color="gray", decode="full"),
                                 Preprocess(crop=(1, 2, 10, 12), resize=(8, 6), rotate=90.0)])
def test_decoder_equals_image_and_seg(pre):
    rng = np.random.default_rng(0)
    jpg = cv2.imencode(".jpg", rng.integers(0, 255, (16, 20, 3), dtype=np.uint8))[1].tobytes()
    png = cv2.imencode(".png", rng.integers(0, 23, (16, 20), dtype=np.uint8))[1].tobytes()
    image, seg = pre.decoder(), pre.decoder(seg=True)
    for data in (jpg, memoryview(jpg)):
        out = image(data)
        assert out.dtype == np.uint8 and np.array_equal(out, pre.image(jpg)) and out.shape == pre.image(jpg).shape
    assert np.array_equal(seg(memoryview(png)), pre.seg(png)) and seg(png).shape == pre.seg(png).shape
    with pytest.raises(ValueError, match="not a decodable image"):
        image(b"\x00garbage" * 20)
    with pytest.raises(ValueError, match="not a decodable image \\(0 bytes\\)"):
        seg(memoryview(b""))
    with pytest.raises(ValueError, match="segmentation must be single-channel uint8"):
        seg(jpg)


# ---- decoding only what the network needs -------------------------------------------

def _town_jpegs(tmp_path, size=256, frames=12):
    from datakit.synth import SynthConfig, synthesize

    synthesize(SynthConfig(out=tmp_path, episodes=1, frames=frames, size=size, seed=5))
    return [f.read_bytes() for f in sorted(tmp_path.glob("*/rgb_*/*.jpg"))]


@settings(max_examples=30, deadline=None)
@given(h=st.integers(1, 300), w=st.integers(1, 300), progressive=st.booleans(), exif=st.booleans())
def test_declared_size_reads_the_jpeg_frame_header(h, w, progressive, exif):
    img = np.random.default_rng(h * w).integers(0, 255, (h, w, 3), dtype=np.uint8)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])[1].tobytes()
    if exif:                                      # an APP1 segment before the frame header
        app1 = b"Exif\x00\x00" + bytes(200)
        data = data[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + data[2:]
    header = declared_size(data)
    assert (header.kind, header.height, header.width) == ("jpg", h, w) and decode_image(data).shape[:2] == (h, w)
    assert declared_size(data[:4]) is None


@settings(max_examples=60, deadline=None)
@given(src=st.tuples(st.integers(1, 2000), st.integers(1, 2000)),
       dst=st.tuples(st.integers(1, 600), st.integers(1, 600)))
def test_jpeg_reduction_keeps_two_pixels_per_output_pixel(src, dst):
    f = jpeg_reduction(src, dst)
    assert f in (1, 2, 4, 8)

    def ok(g: int) -> bool:
        h, w = -(-src[0] // g), -(-src[1] // g)
        return (h, w) == dst or (h >= 2 * dst[0] and w >= 2 * dst[1])
    assert f == 1 or ok(f)
    assert not any(ok(g) for g in (2, 4, 8) if g > f)      # the largest that qualifies


@pytest.mark.parametrize("size, mean_max, worst_max", [
    ((64, 64), 0.2, 2), ((128, 128), 0.2, 2), ((32, 32), 0.2, 2),       # exact DCT factors: measured ≤ 0.14, 1
    ((50, 50), 0.5, 16), ((33, 40), 0.5, 16), ((100, 80), 0.5, 16),     # reduced + area finish: ≤ 0.30, 12
])
def test_reduced_decode_is_close_to_full_decode_and_area_resize(tmp_path, size, mean_max, worst_max):
    auto, full = Preprocess(color="gray", resize=size), Preprocess(color="gray", resize=size, decode="full")
    diffs = []
    for data in _town_jpegs(tmp_path):
        a, b = auto.image(data), full.image(data)
        assert a.shape == b.shape == (*size, 1) and a.dtype == np.uint8
        diffs.append(np.abs(a.astype(np.int16) - b.astype(np.int16)))
    mean, worst = float(np.mean([d.mean() for d in diffs])), max(int(d.max()) for d in diffs)
    assert mean <= mean_max, f"mean |reduced − full| = {mean:.3f} grey levels"
    assert worst <= worst_max, f"max |reduced − full| = {worst} grey levels"


def test_reduced_decode_is_used_and_deterministic(tmp_path, monkeypatch):
    data = _town_jpegs(tmp_path, frames=1)[0]
    pre = Preprocess(color="gray", resize=(64, 64))
    flags = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flag: flags.append(flag) or real(buf, flag))
    first, again = pre.image(data), pre.decoder()(memoryview(data))
    assert flags == [cv2.IMREAD_REDUCED_GRAYSCALE_4] * 2 and np.array_equal(first, again)
    flags.clear()
    Preprocess(color="gray", resize=(64, 64), crop=(0, 0, 200, 200)).image(data)   # a crop: full-scale decode
    Preprocess(color="gray", resize=(200, 200)).image(data)                        # < 2× smaller: full scale
    assert flags == [cv2.IMREAD_GRAYSCALE] * 2
    png = cv2.imencode(".png", decode_gray(data))[1].tobytes()
    flags.clear()
    assert pre.image(png).shape == (64, 64, 1) and flags == [cv2.IMREAD_GRAYSCALE]       # PNG: never reduced


def test_the_loader_refuses_an_image_bomb_by_its_header():
    """A damaged shard's image that declares 30000×30000 px is refused before any decoder allocates."""
    png = bytearray(cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes())
    png[16:24] = (30000).to_bytes(4, "big") * 2                      # IHDR width, height
    for decode in (Preprocess().decoder(), Preprocess(color="gray").decoder(), Preprocess().decoder(seg=True),
                   Preprocess(color="gray", resize=(8, 8)).image):
        with pytest.raises(ValueError, match="declares 30000x30000 px"):
            decode(bytes(png))
