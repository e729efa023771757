"""The front camera a policy's training frames were logged with: size, field of view, mount on the vehicle."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from datakit.errors import ConfigError
from datakit.formats.cameras import MOUNT_SOURCE, is_nominal, nominal_reason
from datakit.schema import CAMERAS

__all__ = ["FRONT", "FrontCamera"]

FRONT = CAMERAS[0]            # the camera the ensemble reads (paper: front camera)
_MOUNT_KEYS = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass(frozen=True)
class FrontCamera:
    """The front camera as the training data was logged: size, horizontal fov, mount in the vehicle frame.

    Native frame (``docs/raw-log-format.md``): x forward, y left, z up (m, z above the ground); roll, pitch,
    yaw in deg, yaw counter-clockwise, pitch positive looking up — the ``episode.json`` ``cameras`` entry.
    """

    width: int                # px
    height: int               # px
    fov: float = 90.0         # deg, horizontal
    x: float = 1.3            # m forward of the vehicle centre
    y: float = 0.0            # m left
    z: float = 2.3            # m above the ground
    roll: float = 0.0         # deg
    pitch: float = -10.0      # deg, positive looks up
    yaw: float = 0.0          # deg, counter-clockwise
    source: str = ""          # where the mount came from (``mount_source``: preset NAME, --camera, nominal); "" logged

    @property
    def nominal(self) -> bool:
        """The mount is not known (the raw format does not log it and no preset or --camera gave it)."""
        return is_nominal(self.to_dict())

    def require_mount(self, where: str, what: str) -> None:
        """Refuse a nominal mount in one line naming the ingest flags that give the real one.

        Raises:
            ConfigError: the mount is nominal.
        """
        if self.nominal:
            raise ConfigError(nominal_reason(FRONT, where, what))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "FrontCamera":
        """From an ``episode.json`` camera entry ``{"width", "height", "fov", "mount": {x, y, z, roll, pitch,
        yaw}}``."""
        mount = d.get("mount") or {}
        return cls(width=int(d["width"]), height=int(d["height"]), fov=float(d.get("fov", 90.0)),
                   source=str(d.get(MOUNT_SOURCE) or ""), **{k: float(mount[k]) for k in _MOUNT_KEYS if k in mount})

    def to_dict(self) -> dict[str, Any]:
        """The ``episode.json`` camera entry."""
        d = {"width": self.width, "height": self.height, "fov": self.fov,
             "mount": {k: getattr(self, k) for k in _MOUNT_KEYS}}
        return {**d, MOUNT_SOURCE: self.source} if self.source else d
