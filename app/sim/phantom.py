"""The vascular phantom: a vessel tree of centerlines with radii, in millimetres (world frame).

World frame (used by every simulator module): x to the right as the front camera sees the phantom, y down
(towards the feet), z away from the front camera; origin at the centre of the aortic arch. This mirrors the
EVE silicone phantom of the first seed paper (sections II.A and III.B) lying flat in front of the camera.

A :class:`VesselTree` is a tuple of :class:`Branch` es. The root branch starts at the insertion point (here the
distal end of the descending aorta, so the catheter enters from the femoral side); every other branch starts
at the centerline point ``parent_index`` of its ``parent``. Centerlines are sampled at about 1 mm.

Files: :func:`load_phantom` reads the JSON written by :func:`app.sim.mesh.save_phantom`::

    {"name": "...", "branches": [{"name": "...", "points_mm": [[x, y, z], ...], "radii_mm": [...],
                                  "parent": null | "name", "parent_index": 0}, ...]}

or a closed surface mesh (STL/OBJ/PLY, via trimesh) as a mesh-only phantom (no centerlines: it can be shown,
not driven). Problems raise :class:`app.errors.PhantomError` naming the branch and what to fix.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.errors import PhantomError

__all__ = [
    "Branch",
    "VesselTree",
    "default_phantom",
    "load_phantom",
    "phantom_by_name",
]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class Branch:
    """One vessel: ``points_mm`` (N, 3) centerline from its start, ``radii_mm`` (N,) lumen radius.

    ``parent`` is ``None`` for the root (whose first point is the insertion point); otherwise the branch
    leaves the parent's centerline at point ``parent_index`` (its first point equals that parent point).
    """

    name: str
    points_mm: F64
    radii_mm: F64
    parent: str | None = None
    parent_index: int = 0

    @property
    def arclength_mm(self) -> F64:
        """(N,) cumulative arc length from the first point."""
        d = np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(d)])


@dataclass(frozen=True, slots=True, eq=False)
class VesselTree:
    """A phantom: named branches (root first), or a mesh only (``mesh`` set, ``branches`` empty)."""

    name: str
    branches: tuple[Branch, ...]
    mesh: tuple[npt.NDArray[np.float32], npt.NDArray[np.int32]] | None = None
    _digest: list[str] = field(default_factory=list, repr=False)

    @property
    def root(self) -> Branch:
        if not self.branches:
            raise PhantomError(
                f"phantom {self.name!r} is a mesh only and has no centerlines; the catheter needs a JSON "
                "phantom with centerlines and radii (see docs/simulator.md)"
            )
        return self.branches[0]

    def branch(self, name: str) -> Branch:
        for b in self.branches:
            if b.name == name:
                return b
        raise PhantomError(f"phantom {self.name!r} has no branch {name!r}; branches: {self.branch_names}")

    @property
    def branch_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.branches)

    def children(self, name: str) -> tuple[Branch, ...]:
        """Branches leaving ``name``, ordered by where they leave it."""
        return tuple(sorted((b for b in self.branches if b.parent == name), key=lambda b: b.parent_index))

    @property
    def digest(self) -> str:
        """Content hash (used as a cache key by :mod:`app.sim.mesh`)."""
        if not self._digest:
            h = hashlib.sha1(self.name.encode())
            for b in self.branches:
                h.update(f"{b.name}|{b.parent}|{b.parent_index}".encode())
                h.update(np.ascontiguousarray(b.points_mm).tobytes())
                h.update(np.ascontiguousarray(b.radii_mm).tobytes())
            if self.mesh is not None:
                h.update(self.mesh[0].tobytes())
                h.update(self.mesh[1].tobytes())
            self._digest.append(h.hexdigest()[:16])
        return self._digest[0]

    def bounds_mm(self) -> tuple[F64, F64]:
        """(min xyz, max xyz) of the lumen (centerlines grown by their radii)."""
        if not self.branches:
            assert self.mesh is not None
            v = self.mesh[0].astype(np.float64)
            return v.min(axis=0), v.max(axis=0)
        lo = np.min([np.min(b.points_mm - b.radii_mm[:, None], axis=0) for b in self.branches], axis=0)
        hi = np.max([np.max(b.points_mm + b.radii_mm[:, None], axis=0) for b in self.branches], axis=0)
        return lo, hi

    def clearance_mm(self, points_mm: F64) -> F64:
        """(M,) for each point: max over all centerline segments of (interpolated radius - distance).

        Positive means inside the lumen by that much; used to check that the catheter stays inside.
        """
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        best = np.full(len(p), -np.inf)
        for b in self.branches:
            a, c = b.points_mm[:-1], b.points_mm[1:]
            ra, rc = b.radii_mm[:-1], b.radii_mm[1:]
            ab = c - a
            L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
            ap = p[:, None, :] - a[None, :, :]
            t = np.clip(np.einsum("mij,ij->mi", ap, ab) / L2, 0.0, 1.0)
            closest = a[None] + t[..., None] * ab[None]
            d = np.linalg.norm(p[:, None, :] - closest, axis=2)
            r = ra[None] + t * (rc - ra)[None]
            best = np.maximum(best, np.max(r - d, axis=1))
        return best


# --------------------------------------------------------------------------------------------------- default


def _resample(points: F64, step: float = 1.0) -> F64:
    """Resample a polyline at ``step`` mm (keeps both ends)."""
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(d)])
    n = max(2, math.ceil(s[-1] / step) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1)


def _bezier(p0: F64, p1: F64, p2: F64, p3: F64, n: int = 200) -> F64:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def _taper(n: int, r0: float, r1: float) -> F64:
    return np.linspace(r0, r1, n)


def default_phantom() -> VesselTree:
    """An EVE-like aortic arch (world frame above), built from smooth curves and sampled at 1 mm.

    - ``descending_aorta`` (root): from the insertion point (distal end, y = +130 mm) up to the arch,
      radius 11 -> 13.5 mm (22-27 mm diameter).
    - ``aortic_arch``: over the arch (radius of curvature 30 mm, rising 10 mm towards the camera) and down the
      ascending aorta to the aortic root (a dead end), radius 13.5 -> 15 mm (27-30 mm diameter).
    - ``left_subclavian`` (10 -> 8.5 mm diameter), ``left_common_carotid`` (9 -> 8 mm) and
      ``brachiocephalic`` (12 -> 10 mm) leave the top of the arch, met in that order from the femoral side.
    """
    R = 30.0
    desc_ctrl = np.array([[34.0, 130.0, 14.0], [36.0, 80.0, 12.0], [31.0, 30.0, 10.0], [R, 0.0, 10.0]])
    desc = _resample(_bezier(*desc_ctrl))
    phi = np.linspace(0.0, math.pi, 300)
    arch = np.stack([R * np.cos(phi), -R * np.sin(phi), 10.0 * np.cos(phi)], axis=1)
    asc = _bezier(
        np.array([-R, 0.0, -10.0]),
        np.array([-R, 20.0, -10.0]),
        np.array([-28.0, 40.0, -13.0]),
        np.array([-20.0, 62.0, -16.0]),
    )
    arch_full = _resample(np.concatenate([arch, asc[1:]]))
    desc_r = _taper(len(desc), 11.0, 13.5)
    n_arch = len(arch_full)
    arch_r = np.interp(np.arange(n_arch), [0, n_arch * 0.5, n_arch - 1], [13.5, 14.0, 15.0])
    branches = [
        Branch("descending_aorta", desc, desc_r),
        Branch("aortic_arch", arch_full, arch_r, "descending_aorta", len(desc) - 1),
    ]
    # Branch ostia on the arch (angle from the descending side) and their initial directions.
    specs = (
        ("left_subclavian", 58.0, (0.35, -1.0, 0.25), 60.0, 5.0, 4.25),
        ("left_common_carotid", 90.0, (0.05, -1.0, 0.05), 70.0, 4.5, 4.0),
        ("brachiocephalic", 122.0, (-0.35, -1.0, -0.25), 45.0, 6.0, 5.0),
    )
    arch_s = branches[1].arclength_mm
    for name, ang, direction, length, r0, r1 in specs:
        s_at = R * math.radians(ang) * math.hypot(1.0, 10.0 / R * math.sin(math.radians(ang)))
        j = int(np.argmin(np.abs(arch_s - s_at)))
        p0 = arch_full[j]
        d = np.asarray(direction) / np.linalg.norm(direction)
        up = np.array([0.0, -1.0, 0.0])
        p1 = p0 + d * length * 0.35
        p2 = p0 + (0.5 * d + 0.5 * up) / np.linalg.norm(0.5 * d + 0.5 * up) * length * 0.7
        p3 = p2 + up * length * 0.35
        pts = _resample(_bezier(p0, p1, p2, p3))
        pts[0] = p0
        branches.append(Branch(name, pts, _taper(len(pts), r0, r1), "aortic_arch", j))
    return VesselTree("eve_arch", tuple(branches))


# --------------------------------------------------------------------------------------------------- files


def _validate(tree: VesselTree, where: str) -> VesselTree:
    names = [b.name for b in tree.branches]
    if not names:
        raise PhantomError(f"{where}: no branches; give at least one branch with points_mm and radii_mm")
    if len(set(names)) != len(names):
        raise PhantomError(f"{where}: branch names must be unique, got {names}")
    roots = [b.name for b in tree.branches if b.parent is None]
    if roots != [tree.branches[0].name]:
        raise PhantomError(f"{where}: exactly one root branch (parent null) must come first; roots found: {roots}")
    by_name = {b.name: b for b in tree.branches}
    for b in tree.branches:
        if b.points_mm.ndim != 2 or b.points_mm.shape[1] != 3 or len(b.points_mm) < 2:
            raise PhantomError(f"{where}: branch {b.name!r}: points_mm must be a list of at least 2 [x, y, z]")
        if b.radii_mm.shape != (len(b.points_mm),):
            raise PhantomError(
                f"{where}: branch {b.name!r}: radii_mm has {b.radii_mm.size} values for {len(b.points_mm)} "
                "points; give one radius (mm) per centerline point"
            )
        if not (np.all(np.isfinite(b.points_mm)) and np.all(np.isfinite(b.radii_mm))):
            raise PhantomError(f"{where}: branch {b.name!r}: points or radii are not finite numbers")
        if np.any(b.radii_mm <= 0):
            raise PhantomError(f"{where}: branch {b.name!r}: radii_mm must be > 0 mm")
        if b.parent is None:
            continue
        parent = by_name.get(b.parent)
        if parent is None:
            raise PhantomError(f"{where}: branch {b.name!r}: parent {b.parent!r} is not a branch of this phantom")
        if not 0 <= b.parent_index < len(parent.points_mm):
            raise PhantomError(
                f"{where}: branch {b.name!r}: parent_index {b.parent_index} is outside its parent "
                f"{parent.name!r} (0..{len(parent.points_mm) - 1})"
            )
        gap = float(np.linalg.norm(b.points_mm[0] - parent.points_mm[b.parent_index]))
        if gap > float(parent.radii_mm[b.parent_index]):
            raise PhantomError(
                f"{where}: branch {b.name!r} is disconnected: its first point is {gap:.1f} mm from point "
                f"{b.parent_index} of {parent.name!r} (more than that vessel's radius); start it on the parent"
            )
    # cycles: walking up the parents must reach the root
    for b in tree.branches:
        seen = {b.name}
        cur = b
        while cur.parent is not None:
            cur = by_name[cur.parent]
            if cur.name in seen:
                raise PhantomError(f"{where}: branch {b.name!r}: parents form a cycle")
            seen.add(cur.name)
    return tree


def tree_to_dict(tree: VesselTree) -> dict[str, object]:
    return {
        "name": tree.name,
        "units": "mm",
        "frame": "world: x right, y down, z away from the front camera",
        "branches": [
            {
                "name": b.name,
                "parent": b.parent,
                "parent_index": int(b.parent_index),
                "points_mm": np.round(b.points_mm, 4).tolist(),
                "radii_mm": np.round(b.radii_mm, 4).tolist(),
            }
            for b in tree.branches
        ],
    }


def tree_from_dict(raw: object, where: str = "phantom") -> VesselTree:
    """Build and validate a tree from the JSON structure (see module docstring)."""
    if not isinstance(raw, dict) or not isinstance(raw.get("branches"), list):
        raise PhantomError(f"{where}: expected an object with a 'branches' list")
    branches = []
    for i, rb in enumerate(raw["branches"]):
        if not isinstance(rb, dict):
            raise PhantomError(f"{where}: branches[{i}] must be an object")
        name = rb.get("name", f"branch{i}")
        for key in ("points_mm", "radii_mm"):
            if key not in rb:
                raise PhantomError(f"{where}: branch {name!r} has no {key!r}; each branch needs points_mm and radii_mm")
        try:
            pts = np.asarray(rb["points_mm"], dtype=np.float64)
            radii = np.asarray(rb["radii_mm"], dtype=np.float64).reshape(-1)
            parent_index = int(rb.get("parent_index", 0))
        except (TypeError, ValueError) as exc:
            raise PhantomError(f"{where}: branch {name!r}: points_mm/radii_mm must be numbers ({exc})") from exc
        parent = rb.get("parent")
        if parent is not None and not isinstance(parent, str):
            raise PhantomError(f"{where}: branch {name!r}: parent must be a branch name or null")
        branches.append(Branch(str(name), pts, radii, parent, parent_index))
    return _validate(VesselTree(str(raw.get("name", Path(where).stem)), tuple(branches)), where)


def load_phantom(path: str | Path) -> VesselTree:
    """Load a phantom: ``.json`` (centerlines + radii) or ``.stl``/``.obj``/``.ply`` (closed surface mesh)."""
    p = Path(path)
    if not p.is_file():
        raise PhantomError(f"phantom file {str(p)!r} does not exist")
    suffix = p.suffix.lower()
    if suffix == ".json":
        try:
            raw = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise PhantomError(f"{p}: not readable JSON ({exc})") from exc
        return tree_from_dict(raw, str(p))
    if suffix in (".stl", ".obj", ".ply", ".off"):
        import trimesh

        try:
            mesh = trimesh.load(p, force="mesh", process=True)
        except Exception as exc:  # trimesh raises many types for corrupt files
            raise PhantomError(f"{p}: not a readable mesh ({exc})") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise PhantomError(f"{p}: contains no triangles")
        if not mesh.is_watertight:
            raise PhantomError(
                f"{p}: the mesh is not watertight (it has holes or open edges); close it (e.g. "
                "trimesh.repair.fill_holes or MeshLab 'close holes') so the lumen is a closed volume"
            )
        verts = np.asarray(mesh.vertices, dtype=np.float32)
        faces = np.asarray(mesh.faces, dtype=np.int32)
        return VesselTree(p.stem, (), (verts, faces))
    raise PhantomError(f"{p}: unknown phantom format {suffix!r}; use .json, .stl, .obj or .ply")


DEFAULT_PHANTOM_NAME = "eve_arch"


def phantom_by_name(name_or_path: str) -> VesselTree:
    """The phantom a ``HelloMsg.phantom`` names: ``""`` or ``"eve_arch"`` is :func:`default_phantom`, anything
    else a file for :func:`load_phantom`. Lets the operation site rebuild the surgery site's phantom."""
    if name_or_path in ("", DEFAULT_PHANTOM_NAME):
        return default_phantom()
    return load_phantom(name_or_path)
