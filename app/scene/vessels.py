"""The vessel tree as the scene needs it: centerline points with radii, as one tree rooted at the insertion point.

The scene uses it to keep the fly-through camera inside the lumen, to know which way is "down the vessel" at
the tip, and to map 2D-only telemetry onto the centerline. Built from the simulator's phantom (centerlines +
radii, in the world frame, mm) or from any list of branches. :func:`tube_mesh` sweeps circles along the branches:
a small stand-in surface when no marching-cubes mesh is available (tests, a phantom without a mesh).

Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import PhantomError

__all__ = ["Branch", "VesselTree", "demo_tree", "tree_from_phantom", "tube_mesh"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Branch:
    """One vessel: centerline ``points_mm`` (N, 3) from its origin outwards, ``radii_mm`` (N,).

    ``parent`` is the index of the branch it leaves from (-1 for the root vessel, whose first point is the
    insertion point). Its first point should lie on (or inside) the parent vessel.
    """

    name: str
    points_mm: F64
    radii_mm: F64
    parent: int = -1
    parent_index: int | None = None  # the parent's point it leaves from (None: the nearest one)


class VesselTree:
    """All centerline points of a tree, each with its radius and its parent point towards the insertion point.

    ``points`` (M, 3) mm world, ``radii`` (M,), ``parent`` (M,) int (-1 at the root = insertion point),
    ``branch_of`` (M,) int. Immutable after construction.
    """

    def __init__(self, branches: Sequence[Branch]) -> None:
        if not branches:
            raise PhantomError("a vessel tree needs at least one branch")
        pts: list[F64] = []
        rad: list[F64] = []
        par: list[npt.NDArray[np.int64]] = []
        bof: list[npt.NDArray[np.int64]] = []
        offsets: list[int] = []
        n = 0
        for bi, b in enumerate(branches):
            p = np.asarray(b.points_mm, dtype=np.float64)
            r = np.asarray(b.radii_mm, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
                raise PhantomError(f"branch {b.name!r}: points must be (N>=2, 3) mm, got shape {p.shape}")
            if r.shape != (len(p),) or not np.all(r > 0) or not np.all(np.isfinite(p)):
                raise PhantomError(f"branch {b.name!r}: need one positive radius per point and finite points")
            if not (b.parent == -1 and bi == 0) and not (0 <= b.parent < bi):
                raise PhantomError(
                    f"branch {b.name!r} (#{bi}): parent must be an earlier branch (root first), got {b.parent}"
                )
            parent = np.arange(n - 1, n - 1 + len(p), dtype=np.int64)
            if b.parent == -1:
                parent[0] = -1
            else:
                s = offsets[b.parent]
                e = s + len(branches[b.parent].points_mm)
                if b.parent_index is not None and 0 <= b.parent_index < e - s:
                    parent[0] = s + b.parent_index
                else:  # attach to the nearest point of the parent branch
                    d = np.linalg.norm(np.concatenate(pts)[s:e] - p[0], axis=1)
                    parent[0] = s + int(np.argmin(d))
            offsets.append(n)
            pts.append(p)
            rad.append(r)
            par.append(parent)
            bof.append(np.full(len(p), bi, dtype=np.int64))
            n += len(p)
        self.branches: tuple[Branch, ...] = tuple(branches)
        self.points: F64 = np.concatenate(pts)
        self.radii: F64 = np.concatenate(rad)
        self.parent: npt.NDArray[np.int64] = np.concatenate(par)
        self.branch_of: npt.NDArray[np.int64] = np.concatenate(bof)
        for a in (self.points, self.radii, self.parent, self.branch_of):
            a.setflags(write=False)

    @property
    def insertion_point(self) -> F64:
        return np.asarray(self.points[0], dtype=np.float64)

    def bounds(self) -> tuple[F64, F64]:
        """Axis-aligned bounds ``(lo, hi)`` of the lumen (centerline ± radius)."""
        r = self.radii[:, None]
        return (self.points - r).min(axis=0), (self.points + r).max(axis=0)

    def nearest(self, p: npt.ArrayLike) -> tuple[int, float]:
        """Index of the centerline point nearest to ``p`` and its distance (mm)."""
        d = np.linalg.norm(self.points - np.asarray(p, dtype=np.float64), axis=1)
        i = int(np.argmin(d))
        return i, float(d[i])

    def tangent(self, i: int) -> F64:
        """Unit direction "down the vessel" (away from the insertion point) at point ``i``."""
        j = int(self.parent[i])
        if j < 0:
            # The root point: use the next point of the root branch.
            return _unit(self.points[1] - self.points[0])
        return _unit(self.points[i] - self.points[j])

    def path_to(self, i: int) -> npt.NDArray[np.int64]:
        """Point indices from the insertion point to ``i`` (inclusive)."""
        out: list[int] = []
        j = int(i)
        while j >= 0 and len(out) <= len(self.points):
            out.append(j)
            j = int(self.parent[j])
        return np.asarray(out[::-1], dtype=np.int64)

    def inside(self, p: npt.ArrayLike, margin_mm: float = 0.0) -> bool:
        """True when ``p`` is within ``radius - margin`` of some centerline point."""
        d = np.linalg.norm(self.points - np.asarray(p, dtype=np.float64), axis=1)
        return bool(np.any(d <= self.radii - margin_mm))

    def clamp_inside(self, p: npt.ArrayLike, margin_mm: float = 0.5) -> F64:
        """``p`` if it lies in the lumen (within ``radius - margin`` of some centerline point), else ``p`` pulled
        towards the centerline point it is least outside of, onto that point's ``radius - margin`` sphere.
        Keeps a camera off the wall."""
        q = np.asarray(p, dtype=np.float64)
        d = np.linalg.norm(self.points - q, axis=1)
        slack = self.radii - margin_mm - d
        j = int(np.argmax(slack))
        if slack[j] >= 0:
            return q
        c = self.points[j]
        lim = max(0.0, float(self.radii[j]) - margin_mm)
        out: F64 = c + (q - c) * (lim / float(d[j])) if d[j] > 0 else c.copy()
        return out

    def nearest_to_ray(
        self, origin: npt.ArrayLike, direction: npt.ArrayLike, prior: int | None = None, prior_weight: float = 0.05
    ) -> int:
        """The centerline point closest to a viewing ray (``origin + s·direction``, s >= 0).

        Used to lift a 2D tip onto the tree: the ray through the tip pixel passes through the lumen where the
        tip is. Where branches overlap in the view, ``prior`` (the last answer) breaks the tie: the score is
        ``ray distance + prior_weight · distance along the tree from prior`` (approximated by straight distance).
        """
        o = np.asarray(origin, dtype=np.float64)
        d = _unit(np.asarray(direction, dtype=np.float64))
        v = self.points - o
        s = np.clip(v @ d, 0.0, None)
        dist = np.linalg.norm(v - s[:, None] * d, axis=1)
        # The catheter runs near the centerline, so the best point is the one the ray passes closest to
        # (the ray also crosses the lumen of a parent vessel next to a branch, but further from its centerline).
        score = dist
        if prior is not None and 0 <= prior < len(self.points):
            score = score + prior_weight * np.linalg.norm(self.points - self.points[prior], axis=1)
        return int(np.argmin(score))


def _unit(v: F64) -> F64:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])


def tree_from_phantom(phantom: object) -> VesselTree:
    """Convert the simulator's phantom (:class:`app.sim.phantom.VesselTree`: branches with ``name``,
    ``points_mm``, ``radii_mm``, ``parent`` name, ``parent_index``) without importing the simulator.

    Raises :class:`PhantomError` for a mesh-only phantom (no centerlines) or a dangling parent name.
    """
    branches = tuple(getattr(phantom, "branches", ()) or ())
    if not branches:
        raise PhantomError(
            f"phantom {getattr(phantom, 'name', '?')!r} has no centerlines; the fly-through and 2D mapping need a "
            "phantom with centerlines and radii (JSON), a mesh alone can only be shown"
        )
    index = {b.name: i for i, b in enumerate(branches)}
    out = []
    for b in branches:
        parent = getattr(b, "parent", None)
        if parent is not None and parent not in index:
            raise PhantomError(f"branch {b.name!r} names an unknown parent {parent!r}")
        out.append(
            Branch(
                str(b.name),
                np.asarray(b.points_mm, dtype=np.float64),
                np.asarray(b.radii_mm, dtype=np.float64),
                -1 if parent is None else index[parent],
                None if parent is None else int(getattr(b, "parent_index", 0)),
            )
        )
    return VesselTree(out)


def demo_tree() -> VesselTree:
    """A small arch-like tree in mm, in the simulator's world convention (y down, so "up" is -y): the root
    runs 80 mm along +x, arches over (up, towards -y) and comes down; two branches leave the top upwards.
    For tests and as a stand-in when no phantom is available. Not anatomy."""
    straight = np.stack([np.linspace(0.0, 80.0, 20), np.zeros(20), np.zeros(20)], axis=1)
    ang = np.linspace(0.0, math.pi, 40)
    arch = np.stack([80.0 + 60.0 * np.sin(ang), -(60.0 - 60.0 * np.cos(ang)), np.zeros(40)], axis=1)
    root = np.concatenate([straight, arch[1:]])
    root_r = np.linspace(12.0, 10.0, len(root))
    b1 = arch[12] + np.stack([np.zeros(25), -np.linspace(0.0, 70.0, 25), np.zeros(25)], axis=1)
    b2 = arch[24] + np.stack([np.linspace(0.0, 15.0, 25), -np.linspace(0.0, 60.0, 25), np.zeros(25)], axis=1)
    return VesselTree(
        [
            Branch("root", root, root_r, -1),
            Branch("branch_a", b1, np.linspace(5.0, 4.0, 25), 0, 19 + 12),
            Branch("branch_b", b2, np.linspace(4.5, 3.5, 25), 0, 19 + 24),
        ]
    )


def tube_mesh(tree: VesselTree, sides: int = 16) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """A surface sweeping a circle of each point's radius along every branch: ``(vertices (V, 3), faces (F, 3))``.

    Open-ended and overlapping at junctions (not watertight): a display stand-in, not the phantom's mesh.
    """
    verts: list[F64] = []
    faces: list[npt.NDArray[np.int64]] = []
    base = 0
    ang = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    for b in tree.branches:
        p = np.asarray(b.points_mm, dtype=np.float64)
        tang = np.gradient(p, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        rings = []
        n1 = ref - (ref @ tang[0]) * tang[0]
        n1 /= np.linalg.norm(n1)
        for k in range(len(p)):
            # Parallel transport of the ring's reference normal keeps the tube from twisting.
            n1 = n1 - (n1 @ tang[k]) * tang[k]
            n1 /= np.linalg.norm(n1)
            n2 = np.cross(tang[k], n1)
            ring = p[k] + b.radii_mm[k] * (np.cos(ang)[:, None] * n1 + np.sin(ang)[:, None] * n2)
            rings.append(ring)
        verts.append(np.concatenate(rings))
        for k in range(len(p) - 1):
            for j in range(sides):
                a0 = base + k * sides + j
                a1 = base + k * sides + (j + 1) % sides
                b0, b1 = a0 + sides, a1 + sides
                faces.append(np.array([[a0, b0, a1], [a1, b0, b1]]))
        base += len(p) * sides
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)
