"""The Wiimote IR camera as a pinhole model (paper section 2.1) and the sensor's coordinate quirks.

Intrinsics from the paper's offline calibration: fx = fy = 1320 px, skew 0, principal point (512, 384), image
1024x768. Image coordinates are OpenCV's (u right, v down, origin top-left); the sensor reports x mirrored
(x_sensor = 1023 - u, see :mod:`app.wiimote.reports`). Camera frame: OpenCV (x right, y down, z forward), mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["PAPER_CAMERA", "IRCamera"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class IRCamera:
    fx: float = 1320.0
    fy: float = 1320.0
    cx: float = 512.0
    cy: float = 384.0
    skew: float = 0.0
    width: int = 1024
    height: int = 768

    @property
    def K(self) -> F64:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam_mm: F64) -> F64:
        """(N, 3) points in the camera frame -> (N, 2) pixels (u, v). Points behind the camera give nan."""
        p = np.asarray(points_cam_mm, dtype=float)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = p[:, 0] / z
            y = p[:, 1] / z
        uv = np.stack([self.fx * x + self.skew * y + self.cx, self.fy * y + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv

    def normalize(self, uv: F64) -> F64:
        """(N, 2) pixels -> (N, 2) normalised image coordinates (x/z, y/z)."""
        uv = np.asarray(uv, dtype=float)
        y = (uv[:, 1] - self.cy) / self.fy
        x = (uv[:, 0] - self.cx - self.skew * y) / self.fx
        return np.stack([x, y], axis=1)

    def in_view(self, uv: F64) -> npt.NDArray[np.bool_]:
        """Which pixels fall on the sensor (the sensor reports 0..1023 x 0..767)."""
        uv = np.asarray(uv, dtype=float)
        ok = np.isfinite(uv).all(axis=1)
        u, v = np.where(ok, uv[:, 0], -1.0), np.where(ok, uv[:, 1], -1.0)
        return ok & (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)


PAPER_CAMERA = IRCamera()
