"""The 4-LED IR beacon the Wiimote looks at: geometry, JSON file format, recommended layouts.

Beacon frame (where ``leds_mm`` live): the frame an OpenCV camera looking straight at the beacon would have:
x right, y down, z away from the user (into the beacon), mm, origin at the beacon's reference point. The user
and the Wiimote are at negative z; a Wiimote pointing straight at the beacon has the identity rotation
relative to it (so rotations stay far from the 180° flip of Rodrigues vectors and quaternion signs).

An asymmetric, non-coplanar layout is recommended: a planar 4-LED beacon has a two-fold pose ambiguity
(Schweighofer & Pinz, TPAMI 2006) that grows with distance, and a symmetric layout makes the LED identities
ambiguous. :data:`DEFAULT_BEACON` is asymmetric (no two LED distances are equal), about 310 mm across, with one
LED on a 250 mm stalk in front of the plane of the other three (toward the user, z = -250): the tilt (rotation
about x and y) of a 4-point pose is observed only through perspective, so out-of-plane depth is what buys
rotation accuracy (its Cramér-Rao bound at 1.5 m and 0.58 px is 0.16° about x/y against 0.68° for a 60 mm
stalk; ``bench/pose.py``).
:data:`PLANAR_BEACON` is supported too (use ``--method ippe``).

File format: ``{"leds_mm": [[x, y, z], [x, y, z], [x, y, z], [x, y, z]]}``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.errors import InputFileError

__all__ = ["DEFAULT_BEACON", "PLANAR_BEACON", "Beacon", "load_beacon"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Beacon:
    """Four LED positions, ``leds_mm`` of shape (4, 3) in the beacon frame."""

    leds_mm: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        a = np.asarray(self.leds_mm, dtype=float)
        if a.shape != (4, 3) or not np.isfinite(a).all():
            raise ValueError(f"a beacon has 4 LEDs of 3 coordinates each, got shape {a.shape}")
        d = np.linalg.norm(a[:, None] - a[None], axis=2)[np.triu_indices(4, 1)]
        if d.min() < 1.0:
            raise ValueError("two beacon LEDs coincide (closer than 1 mm)")

    @property
    def points(self) -> F64:
        """(4, 3) float array of the LEDs."""
        return np.asarray(self.leds_mm, dtype=float)

    @property
    def planar(self) -> bool:
        """True when the four LEDs lie in a plane (within 1 % of the beacon size)."""
        p = self.points - self.points.mean(axis=0)
        s = np.linalg.svd(p, compute_uv=False)
        return bool(s[2] < 0.01 * s[0])

    @property
    def size_mm(self) -> float:
        """Largest LED-to-LED distance."""
        p = self.points
        return float(np.linalg.norm(p[:, None] - p[None], axis=2).max())

    def to_json(self) -> str:
        return json.dumps({"leds_mm": [list(map(float, p)) for p in self.leds_mm]})


def load_beacon(path: str | Path) -> Beacon:
    """Read a beacon JSON file; :class:`InputFileError` says what is wrong with it."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputFileError(f"cannot read beacon file {path}: {exc}") from exc
    leds = doc.get("leds_mm") if isinstance(doc, dict) else None
    try:
        return Beacon(tuple(tuple(float(c) for c in p) for p in leds))  # type: ignore[union-attr]  # None -> TypeError
    except (TypeError, ValueError) as exc:
        raise InputFileError(f'beacon file {path}: expected {{"leds_mm": [[x, y, z] x 4]}} in mm ({exc})') from exc


DEFAULT_BEACON = Beacon(((-150.0, 90.0, 0.0), (160.0, 70.0, 0.0), (-50.0, -120.0, 0.0), (40.0, -10.0, -250.0)))
PLANAR_BEACON = Beacon(((-150.0, 90.0, 0.0), (160.0, 70.0, 0.0), (-50.0, -120.0, 0.0), (100.0, -80.0, 0.0)))
