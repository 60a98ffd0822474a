"""Pinhole camera in the optical frame convention (x right, y down, z forward), no distortion.

Pixel ``(u, v)`` has its origin at the top-left corner of the top-left pixel's centre grid, i.e. the
OpenCV convention: the centre of pixel column ``i`` is at ``u = i``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    fx: float  # focal length along x, pixels
    fy: float  # focal length along y, pixels
    cx: float  # principal point x, pixels
    cy: float  # principal point y, pixels
    width: int  # image width, pixels
    height: int  # image height, pixels

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PinholeCamera:
        """Build from a ``{"fx", "fy", "cx", "cy", "width", "height"}`` mapping (raw ``meta.json``)."""
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
        if missing:
            raise KeyError(f"camera intrinsics lack {missing}")
        return cls(
            float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"])
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points ``(..., 3)`` to pixels ``(..., 2)`` and depth ``z (...)``.

        Points at or behind the camera (``z <= 0``) get NaN pixels so that no in-image test passes.
        """
        p = np.asarray(p_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(z > 0, 1.0 / z, np.nan)
        uv = np.stack([self.fx * p[..., 0] * inv_z + self.cx, self.fy * p[..., 1] * inv_z + self.cy], axis=-1)
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` with planar depth ``(...)`` (metres along z) to camera-frame points."""
        uv = np.asarray(uv, dtype=np.float64)
        z = np.asarray(depth, dtype=np.float64)
        x = (uv[..., 0] - self.cx) / self.fx * z
        y = (uv[..., 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=-1)

    def in_image(self, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """True where ``margin_px <= u < width - margin_px`` and likewise for ``v`` (NaN is outside)."""
        uv = np.asarray(uv, dtype=np.float64)
        u, v = uv[..., 0], uv[..., 1]
        with np.errstate(invalid="ignore"):
            return (
                (u >= margin_px)
                & (u < self.width - margin_px)
                & (v >= margin_px)
                & (v < self.height - margin_px)
            )

    def sees(self, p_cam: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Field-of-view test for camera-frame points: in front of the camera and inside the image."""
        uv, z = self.project(p_cam)
        return (z > 0) & self.in_image(uv, margin_px)

    def pixel_rays(self) -> np.ndarray:
        """Camera-frame ray directions ``(height, width, 3)`` through pixel centres, scaled to ``z = 1``."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return self.unproject(np.stack([u, v], axis=-1), np.ones((self.height, self.width)))

    def scaled(self, factor: float) -> PinholeCamera:
        """The same camera at another resolution (intrinsics scale with the image)."""
        return PinholeCamera(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            round(self.width * factor),
            round(self.height * factor),
        )


# RealSense D435 colour stream, 640x480 (the public EgoAVFlow code's calibration; no distortion).
D435_COLOR = PinholeCamera(fx=587.91, fy=586.79, cx=335.57, cy=242.20, width=640, height=480)
