"""The 3D shape on the wire: resample to at most ``max_points`` and quantise (telemetry SHAPE + TIP3D).

Budget (issue 5): <= 600 bytes per frame for the shape. A SHAPE section is 3 (tag, length) + 18 (quantum,
origin, count) + 6 per point, so 90 points take 561 bytes, 80 take 501; TIP3D adds 15. At the default
0.05 mm quantum the rounding adds 0.05/sqrt(12) = 0.014 mm RMS per coordinate; resampling a smooth centerline
at ~2-3 mm spacing adds less than 0.05 mm more (``bench/stereo.py`` measures both).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.interfaces import Shape3D
from app.protocol.telemetry import Shape, quantise_shape
from app.stereo.centerline import resample

__all__ = ["MAX_WIRE_POINTS", "shape_section_bytes", "to_wire", "wire_error_mm"]

MAX_WIRE_POINTS = 90
_SECTION_OVERHEAD = 3 + 18


def to_wire(shape: Shape3D, max_points: int = 80, quantum_mm: float = 0.05) -> tuple[Shape, tuple[float, float, float]]:
    """``(Shape, tip_mm)`` for :class:`app.protocol.telemetry.Telemetry` (``shape=``, ``tip_mm=``)."""
    n = min(max_points, MAX_WIRE_POINTS)
    pts = shape.points_mm if len(shape.points_mm) <= n else resample(shape.points_mm, n)
    return quantise_shape(pts, quantum_mm), shape.tip_mm


def shape_section_bytes(q: Shape) -> int:
    """Bytes the SHAPE section takes in a telemetry frame."""
    return _SECTION_OVERHEAD + 6 * len(q.q)


def wire_error_mm(dense_mm: npt.ArrayLike, wire: Shape) -> float:
    """RMS distance (mm) from points of a dense reference polyline (N, 3) to the decoded wire polyline."""
    ref = np.asarray(dense_mm, np.float64)
    poly = wire.points_mm
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip(((ref[:, None, :] - a[None]) * ab[None]).sum(axis=2) / L2[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(ref[:, None, :] - closest, axis=2).min(axis=1)
    return float(np.sqrt(np.mean(d * d)))
