"""Image preprocessing of the loader (decode, crop, resize, rotate, normalise) and its fingerprint.

The same :class:`Preprocess` config is applied to every camera member a loader decodes; the
segmentation member gets the same geometry (crop, resize, rotation) with nearest-neighbour
interpolation and no colour or normalisation. :meth:`Preprocess.fingerprint` is a stable hash of
this config only, so later stages (the embedding cache) can key their outputs by it
(``docs/loader.md``).

Order of operations on a camera image: decode (RGB or grayscale) → crop → resize → rotate, all on
``uint8`` HWC arrays; normalisation ``(x / 255 - mean) / std`` is applied per batch
(:meth:`Preprocess.normalise`), which is cheaper than per frame.

Decoding only what the network needs (``decode="auto"``, the default): a gray image is decoded
straight to gray (libjpeg skips the chroma), and when the resize shrinks a JPEG by 2×, 4× or 8×
(no crop) it is decoded at that reduced scale by libjpeg's DCT scaling and finished with the exact
(area) resize — 3–4× cheaper than a full colour decode at 256 → 64 px, within about a tenth of a grey
level of it on average (``tests/datakit/load/test_preprocess.py``). ``decode="full"`` is the
reference path: the full-resolution colour image, converted and resized. The choice is a pure
function of the image bytes and the config, so equal inputs give equal arrays.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping

import cv2
import numpy as np

from datakit.errors import ConfigError, refuse_unknown_options
from datakit.imagesize import declared_size
from datakit.limits import Limits
from datakit.media import decode_gray, decode_image, decode_seg, decoder_identity, jpeg_reduction, single_thread_cv

__all__ = ["COLORS", "DECODES", "PREPROCESS_VERSION", "Preprocess"]

COLORS: tuple[str, ...] = ("rgb", "gray")
DECODES: tuple[str, ...] = ("auto", "full")
# Bumped whenever the code below changes what a given config produces, so fingerprints of
# caches made by older code stop matching (2: direct gray and reduced-scale JPEG decode).
PREPROCESS_VERSION = 2


def _as_pair(name: str, value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        pair = tuple(int(v) for v in value)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"preprocess.{name}: expected two integers (height, width), got {value!r}") from e
    if len(pair) != 2 or min(pair) <= 0:
        raise ConfigError(f"preprocess.{name}: expected two positive integers (height, width), got {value!r}")
    return pair  # type: ignore[return-value]


def _as_floats(name: str, value: Any) -> tuple[float, ...] | None:
    if value is None:
        return None
    if isinstance(value, (int, float)):
        value = (value,)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"preprocess.{name}: expected a number or a list of numbers, got {value!r}") from e
    if not out or not all(math.isfinite(v) for v in out):
        raise ConfigError(f"preprocess.{name}: expected finite numbers, got {value!r}")
    return out


_MAX_PIXELS = Limits().max_image_pixels


def check_declared(data: Any) -> None:
    """Refuse bytes whose image header declares more than ``Limits.max_image_pixels`` (or has none), before
    any decoder allocates for them: a shard written by ingest never holds such an image (ingest checks
    every header), so this guards against damaged or hand-made shards.

    Raises:
        ValueError: naming the declared size.
    """
    header = declared_size(data)
    if header is None:
        raise ValueError(f"not a decodable image ({len(data)} bytes), no PNG or JPEG header")
    if not 0 < header.pixels <= _MAX_PIXELS:
        raise ValueError(f"not decoded: the header declares {header.width}x{header.height} px (at most "
                         f"{_MAX_PIXELS:,} pixels, Limits.max_image_pixels)")


@dataclass(frozen=True)
class Preprocess:
    """How camera (and segmentation) images are turned into arrays; recorded by :meth:`fingerprint`."""

    color: str = "rgb"                              # "rgb" (3 channels) | "gray" (1 channel)
    crop: tuple[int, int, int, int] | None = None   # (top, left, height, width) px of the decoded image
    resize: tuple[int, int] | None = None           # (height, width) px after the crop; None keeps it
    rotate: float = 0.0                             # deg counter-clockwise after the resize; multiples
    #                                                 of 90 are exact (H, W swap at 90/270), others keep
    #                                                 the size and fill the corners with 0
    mean: tuple[float, ...] | None = None           # per channel on the [0, 1] scale (1 value broadcasts)
    std: tuple[float, ...] | None = None            # per channel, > 0; with mean → float32 output
    decode: str = "auto"                            # "auto": gray decoded as gray, JPEGs shrunk ≥ 2× decoded
    #                                                 at reduced DCT scale; "full": full colour decode first

    def __post_init__(self) -> None:
        if self.color not in COLORS:
            raise ConfigError(f"preprocess.color: expected one of {', '.join(COLORS)}, got {self.color!r}")
        if self.decode not in DECODES:
            raise ConfigError(f"preprocess.decode: expected one of {', '.join(DECODES)}, got {self.decode!r}")
        if self.crop is not None:
            try:
                crop = tuple(int(v) for v in self.crop)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"preprocess.crop: expected (top, left, height, width), got {self.crop!r}") from e
            if len(crop) != 4 or min(crop[:2]) < 0 or min(crop[2:]) <= 0:
                raise ConfigError(f"preprocess.crop: expected (top ≥ 0, left ≥ 0, height > 0, width > 0) px, "
                                  f"got {self.crop!r}")
            object.__setattr__(self, "crop", crop)
        object.__setattr__(self, "resize", _as_pair("resize", self.resize))
        try:
            rotate = float(self.rotate)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"preprocess.rotate: expected degrees, got {self.rotate!r}") from e
        if not math.isfinite(rotate):
            raise ConfigError(f"preprocess.rotate: expected finite degrees, got {self.rotate!r}")
        object.__setattr__(self, "rotate", rotate)
        mean, std = _as_floats("mean", self.mean), _as_floats("std", self.std)
        if (mean is None) != (std is None):
            raise ConfigError("preprocess.mean/std: give both (normalised float32 output) or neither "
                              "(uint8 output)")
        for name, v in (("mean", mean), ("std", std)):
            if v is not None and len(v) not in (1, self.channels):
                raise ConfigError(f"preprocess.{name}: expected 1 or {self.channels} values for "
                                  f"color={self.color!r}, got {len(v)}")
        if std is not None and min(std) <= 0:
            raise ConfigError(f"preprocess.std: expected values > 0, got {std!r}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def channels(self) -> int:
        """Channels of a preprocessed camera image (3 for RGB, 1 for grayscale)."""
        return 3 if self.color == "rgb" else 1

    @property
    def normalised(self) -> bool:
        """True when camera batches are float32 ``(x / 255 - mean) / std``, False for uint8."""
        return self.mean is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (tuples become lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Preprocess":
        """Inverse of :meth:`to_dict`; unknown keys are a :class:`ConfigError`."""
        refuse_unknown_options(cls, d, "preprocess")
        return cls(**dict(d))

    def fingerprint(self) -> str:
        """A stable 16-hex-digit hash of this config, :data:`PREPROCESS_VERSION` and the image decoder's identity
        (:func:`datakit.media.decoder_identity`).

        Equal configs give equal fingerprints across processes and runs; any change of an option
        changes it.
        """
        doc = {"version": PREPROCESS_VERSION, "decoder": decoder_identity(), **self.to_dict()}
        text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def output_size(self, height: int, width: int) -> tuple[int, int]:
        """(height, width) px of a preprocessed image decoded at ``height × width``."""
        if self.crop is not None:
            height, width = self.crop[2], self.crop[3]
        if self.resize is not None:
            height, width = self.resize
        if self._quarter_turns() % 2:
            height, width = width, height
        return height, width

    def _quarter_turns(self) -> int:
        turns = self.rotate / 90.0
        return int(round(turns)) % 4 if abs(turns - round(turns)) < 1e-9 else 0

    def geometry(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Crop, resize and rotate one HW or HWC ``uint8`` image.

        Raises:
            ValueError: the crop window does not fit inside the image.
        """
        if self.crop is not None:
            top, left, h, w = self.crop
            if top + h > img.shape[0] or left + w > img.shape[1]:
                raise ValueError(f"crop {self.crop} does not fit a {img.shape[0]}×{img.shape[1]} image")
            img = img[top:top + h, left:left + w]
        if self.resize is not None and img.shape[:2] != self.resize:
            h, w = self.resize
            shrink = h <= img.shape[0] and w <= img.shape[1]
            interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            img = cv2.resize(img, (w, h), interpolation=interp)
        if self.rotate % 360.0:
            turns = self._quarter_turns()
            if turns:
                img = np.rot90(img, turns)
            else:
                h, w = img.shape[:2]
                m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), self.rotate, 1.0)
                img = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return img

    def image(self, data: bytes) -> np.ndarray:
        """Decode and preprocess one camera image: ``(H, W, C)`` ``uint8`` (C = :attr:`channels`).

        Raises:
            ValueError: the bytes are not a decodable image, declare more than ``Limits.max_image_pixels``,
                or the crop does not fit.
        """
        check_declared(data)
        if self.decode == "full":
            img = decode_image(data, "rgb")
            if self.color == "gray":
                img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        elif self.color == "gray":
            img = decode_gray(data, self._reduction(data))
        else:
            img = decode_image(data, self.color)
        img = self.geometry(img)
        return img.reshape(img.shape[0], img.shape[1], self.channels)

    def _reduction(self, data: bytes) -> int:
        """The DCT scale-down of a gray JPEG decode (1 = none): only with a resize, no crop."""
        if self.resize is None or self.crop is not None:
            return 1
        header = declared_size(data)
        if header is None or header.kind != "jpg":
            return 1
        return jpeg_reduction((header.height, header.width), self.resize)   # the resize comes before any rotation

    def seg(self, data: bytes) -> np.ndarray:
        """Decode and geometrically preprocess one segmentation PNG: ``(H, W)`` ``uint8`` tags.

        Raises:
            ValueError: the bytes are not a decodable image, or the crop does not fit.
        """
        check_declared(data)
        return self.geometry(decode_seg(data), nearest=True)

    def decoder(self, seg: bool = False) -> Callable[[Any], np.ndarray]:
        """The function :meth:`seg` (``seg=True``) or :meth:`image` is, as one callable.

        Without crop, resize or rotation it decodes straight to the same array with no further
        steps: the loader calls it once per member and frame, where each Python call counts
        (the loader's per-sample overhead is dominated by such calls).
        """
        if self.crop is not None or self.resize is not None or self.rotate % 360.0 or self.decode == "full":
            return self.seg if seg else self.image
        single_thread_cv()
        imdecode, frombuffer, u8 = cv2.imdecode, np.frombuffer, np.uint8
        if seg:
            def decode(data: Any) -> np.ndarray:
                check_declared(data)
                img = imdecode(frombuffer(data, u8), cv2.IMREAD_UNCHANGED)
                if img is None or img.ndim != 2 or img.dtype != u8:
                    return decode_seg(data)        # raises the precise ValueError
                return img
        elif self.color == "rgb":
            def decode(data: Any) -> np.ndarray:
                check_declared(data)
                img = imdecode(frombuffer(data, u8), cv2.IMREAD_COLOR_RGB)
                if img is None:
                    raise ValueError(f"not a decodable image ({len(data)} bytes)")
                return img
        else:
            def decode(data: Any) -> np.ndarray:
                check_declared(data)
                img = imdecode(frombuffer(data, u8), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise ValueError(f"not a decodable image ({len(data)} bytes)")
                return img.reshape(*img.shape, 1)
        return decode

    def normalise(self, batch: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(x / 255 - mean) / std`` over a ``(..., C, H, W)`` ``uint8`` batch → float32.

        Args:
            batch: the uint8 images.
            out: a float32 array of the same shape to write into (else one is allocated).

        Returns:
            The normalised batch (``out`` when given); the input unchanged when no mean/std is set.
        """
        if self.mean is None or self.std is None:
            return batch
        shape = (self.channels, 1, 1)
        mean = np.broadcast_to(np.asarray(self.mean, np.float32).reshape(-1, 1, 1), shape) * 255.0
        scale = 1.0 / (np.broadcast_to(np.asarray(self.std, np.float32).reshape(-1, 1, 1), shape) * 255.0)
        out = np.empty(batch.shape, np.float32) if out is None else out
        np.subtract(batch, mean, out=out, dtype=np.float32)
        out *= scale
        return out
