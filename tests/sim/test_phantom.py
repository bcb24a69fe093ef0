"""Phantom geometry, files and the watertight mesh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from app.errors import PhantomError
from app.sim.mesh import export_mesh, phantom_mesh, save_phantom
from app.sim.phantom import VesselTree, load_phantom, phantom_by_name, tree_to_dict


def test_default_phantom_has_realistic_anatomy(tree: VesselTree) -> None:
    assert tree.branch_names[0] == "descending_aorta"
    assert {"aortic_arch", "brachiocephalic", "left_common_carotid", "left_subclavian"} <= set(tree.branch_names)
    arch = tree.branch("aortic_arch")
    assert 2 * arch.radii_mm.min() >= 25.0 and 2 * arch.radii_mm.max() <= 30.0
    for name in ("brachiocephalic", "left_common_carotid", "left_subclavian"):
        b = tree.branch(name)
        assert 8.0 <= 2 * b.radii_mm.min() <= 2 * b.radii_mm.max() <= 12.0
        assert b.radii_mm[-1] < b.radii_mm[0]  # tapering
        assert np.allclose(b.points_mm[0], arch.points_mm[b.parent_index])
    # the insertion point is the distal (lowest, y down) end of the descending aorta
    root = tree.root
    assert root.points_mm[0, 1] == max(b.points_mm[:, 1].max() for b in tree.branches)
    steps = np.linalg.norm(np.diff(arch.points_mm, axis=0), axis=1)
    assert steps.min() > 0.8 and steps.max() < 1.2


def test_json_round_trip(tree: VesselTree, tmp_path: Path) -> None:
    p = tmp_path / "p.json"
    save_phantom(tree, p)
    back = load_phantom(p)
    assert back.branch_names == tree.branch_names
    for a, b in zip(tree.branches, back.branches, strict=True):
        assert np.allclose(a.points_mm, b.points_mm, atol=1e-3)
        assert a.parent == b.parent and a.parent_index == b.parent_index


def test_mesh_is_watertight_and_encloses_the_centerlines(tree: VesselTree, tmp_path: Path) -> None:
    verts, faces = phantom_mesh(tree)
    assert verts.dtype == np.float32 and faces.dtype == np.int32
    mesh = trimesh.Trimesh(verts, faces, process=False)
    assert mesh.is_watertight
    assert mesh.volume > 0  # outward normals
    # every surface point lies on the lumen wall (radius from the nearest centerline) to within a voxel
    clearance = tree.clearance_mm(verts[::25].astype(np.float64))
    assert np.abs(clearance).max() < 1.0
    assert phantom_mesh(tree) is phantom_mesh(tree)  # cached
    for suffix in (".stl", ".obj"):
        export_mesh((verts, faces), tmp_path / f"m{suffix}")
        loaded = load_phantom(tmp_path / f"m{suffix}")
        assert loaded.mesh is not None and not loaded.branches


def _write(tmp_path: Path, raw: object) -> Path:
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(raw))
    return p


def test_missing_radii_is_refused(tree: VesselTree, tmp_path: Path) -> None:
    raw = tree_to_dict(tree)
    del raw["branches"][2]["radii_mm"]  # type: ignore[index]
    with pytest.raises(PhantomError, match="radii_mm"):
        load_phantom(_write(tmp_path, raw))


def test_wrong_radii_count_is_refused(tree: VesselTree, tmp_path: Path) -> None:
    raw = tree_to_dict(tree)
    raw["branches"][1]["radii_mm"] = raw["branches"][1]["radii_mm"][:-3]  # type: ignore[index]
    with pytest.raises(PhantomError, match="one radius"):
        load_phantom(_write(tmp_path, raw))


def test_disconnected_branch_is_refused(tree: VesselTree, tmp_path: Path) -> None:
    raw = tree_to_dict(tree)
    pts = np.asarray(raw["branches"][3]["points_mm"]) + np.array([0.0, -40.0, 0.0])  # type: ignore[index]
    raw["branches"][3]["points_mm"] = pts.tolist()  # type: ignore[index]
    with pytest.raises(PhantomError, match="disconnected"):
        load_phantom(_write(tmp_path, raw))


def test_unknown_parent_and_bad_index_are_refused(tree: VesselTree, tmp_path: Path) -> None:
    raw = tree_to_dict(tree)
    raw["branches"][3]["parent"] = "nowhere"  # type: ignore[index]
    with pytest.raises(PhantomError, match="nowhere"):
        load_phantom(_write(tmp_path, raw))
    raw = tree_to_dict(tree)
    raw["branches"][3]["parent_index"] = 10_000  # type: ignore[index]
    with pytest.raises(PhantomError, match="parent_index"):
        load_phantom(_write(tmp_path, raw))


def test_corrupt_and_unknown_files_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(PhantomError, match="JSON"):
        load_phantom(p)
    with pytest.raises(PhantomError, match="does not exist"):
        load_phantom(tmp_path / "missing.json")
    q = tmp_path / "x.vtk"
    q.write_text("")
    with pytest.raises(PhantomError, match="unknown phantom format"):
        load_phantom(q)
    r = tmp_path / "garbage.stl"
    r.write_bytes(b"\x00\x01garbage")
    with pytest.raises(PhantomError):
        load_phantom(r)


def test_open_mesh_is_refused(tmp_path: Path) -> None:
    box = trimesh.creation.box((10, 10, 10))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)  # remove one side
    p = tmp_path / "open.stl"
    open_box.export(p)
    with pytest.raises(PhantomError, match="not watertight"):
        load_phantom(p)


def test_mesh_only_phantom_cannot_drive_a_catheter(tmp_path: Path) -> None:
    from app.sim.world import SimWorld

    p = tmp_path / "box.stl"
    trimesh.creation.box((10, 10, 10)).export(p)
    mesh_only = load_phantom(p)
    assert phantom_mesh(mesh_only)[1].shape[0] == 12
    with pytest.raises(PhantomError, match="centerlines"):
        SimWorld(("front",), mesh_only)


def test_phantom_by_name(tree: VesselTree, tmp_path: Path) -> None:
    assert phantom_by_name("").branch_names == phantom_by_name("eve_arch").branch_names == tree.branch_names
    save_phantom(tree, tmp_path / "mine.json")
    assert phantom_by_name(str(tmp_path / "mine.json")).name == "eve_arch"
    with pytest.raises(PhantomError, match="does not exist"):
        phantom_by_name("no_such_phantom")
