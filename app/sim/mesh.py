"""Watertight surface mesh of a vessel tree: voxelised lumen + marching cubes (scikit-image).

As the second seed paper does with VTK on CT data, the lumen is turned into a volume and its iso-surface
extracted. Here the volume is a signed clearance field (radius minus distance to the nearest centerline
segment, max over segments), sampled on a ``voxel_mm`` grid with a margin, so the 0-level surface is closed:
branch ends are capped. Results are cached per (tree digest, voxel size).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.errors import PhantomError
from app.sim.phantom import VesselTree

__all__ = ["export_mesh", "phantom_mesh"]

Mesh = tuple[npt.NDArray[np.float32], npt.NDArray[np.int32]]
_CACHE: dict[tuple[str, float], Mesh] = {}


def _field(tree: VesselTree, voxel_mm: float) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
    lo, hi = tree.bounds_mm()
    lo = lo - 3 * voxel_mm
    hi = hi + 3 * voxel_mm
    shape = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    field = np.full(tuple(shape), -voxel_mm * 4, dtype=np.float32)
    for b in tree.branches:
        for a, c, ra, rc in zip(b.points_mm[:-1], b.points_mm[1:], b.radii_mm[:-1], b.radii_mm[1:], strict=True):
            r = max(ra, rc)
            blo = np.maximum(np.floor((np.minimum(a, c) - r - 2 * voxel_mm - lo) / voxel_mm).astype(int), 0)
            bhi = np.minimum(np.ceil((np.maximum(a, c) + r + 2 * voxel_mm - lo) / voxel_mm).astype(int) + 1, shape)
            gx, gy, gz = (lo[k] + voxel_mm * np.arange(blo[k], bhi[k]) for k in range(3))
            P = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), axis=-1)
            ab = c - a
            L2 = max(float(ab @ ab), 1e-12)
            t = np.clip(((P - a) @ ab) / L2, 0.0, 1.0)
            d = np.linalg.norm(P - (a + t[..., None] * ab), axis=-1)
            val = (ra + t * (rc - ra) - d).astype(np.float32)
            sl = tuple(slice(blo[k], bhi[k]) for k in range(3))
            np.maximum(field[sl], val, out=field[sl])
    return field, lo


def phantom_mesh(tree: VesselTree, voxel_mm: float = 1.0) -> Mesh:
    """Return ``(vertices (V, 3) float32 mm world, faces (F, 3) int32)``, closed and outward-facing.

    A mesh-only phantom returns its own mesh. Takes about a second for the default phantom at 1 mm.
    """
    if tree.mesh is not None and not tree.branches:
        return tree.mesh
    if not voxel_mm > 0:
        raise PhantomError(f"voxel_mm must be > 0, got {voxel_mm}")
    key = (tree.digest, float(voxel_mm))
    if key in _CACHE:
        return _CACHE[key]
    from skimage.measure import marching_cubes

    field, lo = _field(tree, voxel_mm)
    mc = marching_cubes(field, level=0.0, spacing=(voxel_mm,) * 3)  # type: ignore[no-untyped-call]
    verts, faces = mc[0], mc[1]
    verts = (verts + lo).astype(np.float32)
    # skimage orders triangles so that normals point towards increasing values (inside): flip to outward.
    faces = faces[:, ::-1].astype(np.int32)
    _CACHE[key] = (verts, faces)
    return verts, faces


def export_mesh(mesh: Mesh, path: str | Path) -> None:
    """Write a mesh as STL (binary), OBJ or PLY, chosen by the file suffix."""
    import trimesh

    p = Path(path)
    if p.suffix.lower() not in (".stl", ".obj", ".ply"):
        raise PhantomError(f"{p}: unknown mesh format; use .stl, .obj or .ply")
    trimesh.Trimesh(vertices=mesh[0], faces=mesh[1], process=False).export(p)
