"""Watertight surface mesh of a vessel tree: voxelised lumen + marching cubes (scikit-image).

As the second seed paper does with VTK on CT data, the lumen is turned into a volume and its iso-surface
extracted. Here the volume is a signed clearance field (radius minus distance to the nearest centerline
segment, max over segments), sampled on a ``voxel_mm`` grid with a margin, so the 0-level surface is closed:
branch ends are capped. Results are cached per (tree digest, voxel size).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.errors import PhantomError
from app.sim.phantom import VesselTree, tree_to_dict

__all__ = ["export_mesh", "phantom_mesh", "save_phantom"]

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
            # Grid axes relative to a, broadcast (x, 1, 1), (1, y, 1), (1, 1, z): no (x, y, z, 3) point array,
            # ~7x faster than a meshgrid and bit-identical (`telecath sim record` writes this mesh every run).
            gx, gy, gz = (lo[k] + voxel_mm * np.arange(blo[k], bhi[k]) - a[k] for k in range(3))
            gx, gy, gz = gx[:, None, None], gy[None, :, None], gz[None, None, :]
            ab = c - a
            L2 = max(float(ab @ ab), 1e-12)
            t = np.clip((gx * ab[0] + gy * ab[1] + gz * ab[2]) / L2, 0.0, 1.0)
            d = np.sqrt((gx - t * ab[0]) ** 2 + (gy - t * ab[1]) ** 2 + (gz - t * ab[2]) ** 2)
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


_STL_TRIANGLE = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attributes", "<u2")])


def _write_binary_stl(mesh: Mesh, path: Path) -> None:
    """Binary STL: an 80-byte header, a u32 count, then one 50-byte record per triangle (unit normal, three
    vertices, u16 0). Written with numpy here, not trimesh, because importing trimesh alone costs about 0.5 s of
    CPU, a sixth of a 3-second ``telecath sim record``; trimesh reads (and checks) the file in ``load_phantom``."""
    verts, faces = mesh
    tri = np.asarray(verts, np.float32)[np.asarray(faces)]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    records = np.zeros(len(tri), _STL_TRIANGLE)
    records["normal"] = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    records["vertices"] = tri
    with path.open("wb") as fh:
        fh.write(b"telecath phantom mesh (binary STL, mm)".ljust(80, b" "))
        fh.write(np.uint32(len(tri)).tobytes())
        fh.write(records.tobytes())


def export_mesh(mesh: Mesh, path: str | Path) -> None:
    """Write a mesh as STL (binary), OBJ or PLY, chosen by the file suffix."""
    p = Path(path)
    if p.suffix.lower() not in (".stl", ".obj", ".ply"):
        raise PhantomError(f"{p}: unknown mesh format; use .stl, .obj or .ply")
    if p.suffix.lower() == ".stl":
        _write_binary_stl(mesh, p)
        return
    import trimesh

    trimesh.Trimesh(vertices=mesh[0], faces=mesh[1], process=False).export(p)


def save_phantom(tree: VesselTree, path: str | Path) -> None:
    """Write ``tree`` as JSON (centerlines) or, for ``.stl``/``.obj``, as its surface mesh."""
    p = Path(path)
    if p.suffix.lower() == ".json":
        if not tree.branches:
            raise PhantomError(f"phantom {tree.name!r} is mesh-only; save it as .stl or .obj")
        p.write_text(json.dumps(tree_to_dict(tree)), encoding="utf-8")
        return
    export_mesh(phantom_mesh(tree), p)
