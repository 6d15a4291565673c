"""`register_object` on real files: formats, units, repair, and every refused input (nothing written)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from karl.objects import RegistryError, find_object, list_objects, load_object, register_object
from karl.objects.mesh_import import MeshImportError, import_mesh
from karl.objects.registry import META_FILE


@pytest.fixture()
def reg(tmp_path, monkeypatch) -> Path:
    r = tmp_path / "registry"
    monkeypatch.setenv("KARL_OBJECTS_DIR", str(r))
    return r


def _box(path: Path, extents=(0.05, 0.04, 0.1), scale=1.0) -> Path:
    m = trimesh.creation.box(extents=np.asarray(extents) * scale)
    m.apply_translation([0, 0, extents[2] * scale / 2])
    m.export(path)
    return path


def _nothing_written(reg: Path) -> None:
    assert not reg.exists() or list(reg.iterdir()) == []


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply", ".off", ".glb"])
def test_register_formats(tmp_path, reg, suffix):
    src = _box(tmp_path / f"block{suffix}")
    e = register_object(src, "Test Block", ("brick",), units="m", mass=0.2)
    assert e.folder == reg / "test_block"
    assert find_object("BRICK").folder == e.folder
    m = e.meta
    assert np.allclose(2 * np.asarray(m.extent), [0.05, 0.04, 0.1], atol=1e-6)
    assert m.mass == pytest.approx(0.2) and len(m.source_sha256) == 64
    assert m.decomposition == "convex" and len(m.collision_parts) == 1
    # inertia of a solid box about its centre
    ixx = 0.2 * (0.04**2 + 0.1**2) / 12
    assert m.inertia[0] == pytest.approx(ixx, rel=1e-3)
    obj = load_object("test block")
    assert len(obj.T_obj_grasp) == 0  # no pool yet


def test_units_mm_and_density(tmp_path, reg):
    src = _box(tmp_path / "mm.stl", scale=1000.0)
    e = register_object(src, "mm block", units="mm", density=1000.0)
    assert np.allclose(2 * np.asarray(e.meta.extent), [0.05, 0.04, 0.1], atol=1e-6)
    assert e.meta.mass == pytest.approx(1000 * 0.05 * 0.04 * 0.1, rel=1e-6)
    assert e.meta.scale == 1e-3


def test_up_axis_y(tmp_path, reg):
    m = trimesh.creation.box(extents=(0.05, 0.1, 0.04))  # tall along y
    src = tmp_path / "y_up.obj"
    m.export(src)
    e = register_object(src, "y up", units="m", mass=0.1, up="y")
    assert 2 * e.meta.extent[2] == pytest.approx(0.1)


def test_repair_merges_and_fixes_normals(tmp_path, reg):
    m = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    faces = m.faces.copy()
    faces[::2] = faces[::2, ::-1]  # inconsistent winding
    v = m.vertices[faces].reshape(-1, 3)  # unmerged triangle soup
    soup = trimesh.Trimesh(v, np.arange(len(v)).reshape(-1, 3), process=False)
    src = tmp_path / "soup.stl"
    soup.export(src)
    imp = import_mesh(src, units="m", mass=0.1)
    assert imp.repair.merged_vertices > 0 and imp.repair.watertight
    assert imp.visual.volume > 0 and imp.mass.volume == pytest.approx(0.05**3, rel=1e-6)


def test_missing_file(tmp_path, reg):
    with pytest.raises(MeshImportError, match="not found"):
        register_object(tmp_path / "nope.obj", "x", units="m")
    _nothing_written(reg)


def test_non_mesh_files(tmp_path, reg):
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(MeshImportError, match="unsupported mesh format"):
        register_object(txt, "x", units="m")
    fake = tmp_path / "fake.stl"
    fake.write_bytes(b"\x00\x01 this is not an stl file at all" * 3)
    with pytest.raises(MeshImportError, match="fake.stl"):
        register_object(fake, "x", units="m")
    _nothing_written(reg)


def test_empty_mesh(tmp_path, reg):
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(MeshImportError, match="no triangles"):
        register_object(empty, "x", units="m")
    _nothing_written(reg)


def test_degenerate_flat_mesh(tmp_path, reg):
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 0.1 0 0\nv 0.1 0.1 0\nv 0 0.1 0\nf 1 2 3\nf 1 3 4\n")
    with pytest.raises(MeshImportError, match="degenerate"):
        register_object(flat, "x", units="m")
    _nothing_written(reg)


def test_nan_vertices(tmp_path, reg):
    bad = tmp_path / "nan.obj"
    bad.write_text("v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv nan 0 0.05\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    with pytest.raises(MeshImportError, match="NaN"):
        register_object(bad, "x", units="m")
    _nothing_written(reg)


def test_millimetres_without_units(tmp_path, reg):
    src = _box(tmp_path / "mm.obj", scale=1000.0)
    with pytest.raises(MeshImportError, match="looks like millimetres"):
        register_object(src, "x")
    _nothing_written(reg)


def test_too_large_for_gripper(tmp_path, reg):
    src = _box(tmp_path / "crate.obj", extents=(0.3, 0.2, 0.25))
    with pytest.raises(MeshImportError, match="too large for the 2F-85"):
        register_object(src, "crate", units="m")
    _nothing_written(reg)


def test_existing_name_refused_unless_force(tmp_path, reg):
    src = _box(tmp_path / "a.obj")
    register_object(src, "thing", ("gadget",), units="m", mass=0.1)
    before = sorted(p.name for p in reg.iterdir())
    for name, aliases in (("Thing", ()), ("other", ("GADGET",)), ("soda can", ()), ("box", ())):
        with pytest.raises(RegistryError):
            register_object(src, name, aliases, units="m", mass=0.1)
    assert sorted(p.name for p in reg.iterdir()) == before
    e = register_object(_box(tmp_path / "b.obj", extents=(0.06, 0.06, 0.06)), "thing", units="m", mass=0.3,
                        force=True)
    assert e.meta.mass == pytest.approx(0.3)
    assert sorted(p.name for p in reg.iterdir()) == ["thing"]
    # a user object may shadow a built-in one with --force
    register_object(src, "soda can", units="m", mass=0.1, force=True)
    assert find_object("Soda Can").builtin is False
    assert sum(e.name == "soda can" for e in list_objects()) == 1


def test_failure_midway_leaves_nothing(tmp_path, reg, monkeypatch):
    import karl.objects.registry as registry

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(registry, "write_meta", boom)
    with pytest.raises(RuntimeError):
        register_object(_box(tmp_path / "a.obj"), "thing", units="m", mass=0.1)
    assert list(reg.iterdir()) == []  # the temporary folder is gone too
    assert not (reg / "thing" / META_FILE).exists()
