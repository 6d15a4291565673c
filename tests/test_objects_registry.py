"""Registry lookup and the ObjectSpec built from the shipped built-in objects."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from karl.errors import UnknownNameError
from karl.grasping import load_target
from karl.objects import BUILTIN_DIR, GeomPart, find_object, list_objects, load_object
from karl.objects.registry import normalize_name, slug
from karl.sim.config import SceneConfig
from karl.sim.scene import build_scene

BUILTINS = ("coffee cup", "milk carton", "soda can", "bottle", "cereal box", "toy duck")


@pytest.fixture(autouse=True)
def _empty_user_registry(tmp_path, monkeypatch):
    monkeypatch.setenv("KARL_OBJECTS_DIR", str(tmp_path / "user"))


def test_six_builtins_listed():
    names = {e.name for e in list_objects()}
    assert set(BUILTINS) <= names
    for e in list_objects():
        assert e.builtin and e.folder.parent == BUILTIN_DIR


@pytest.mark.parametrize(
    "query, name",
    [("Coffee Cup", "coffee cup"), ("MUG", "coffee cup"), ("cup", "coffee cup"), ("coffee_cup", "coffee cup"),
     ("can", "soda can"), ("  Soda   Can ", "soda can"), ("cereal", "cereal box"), ("Duck", "toy duck")],
)
def test_lookup_is_case_insensitive_over_names_and_aliases(query, name):
    assert find_object(query).name == name


def test_unknown_name_suggests_closest():
    with pytest.raises(UnknownNameError) as e:
        load_object("coffe cup")
    assert "Did you mean 'coffee cup'" in str(e.value)
    with pytest.raises(UnknownNameError, match="toy duck"):
        find_object("toy duk")


def test_primitives_resolve():
    for name in ("box", "Cylinder", "SPHERE"):
        assert load_object(name).name == normalize_name(name)


def test_slug_and_normalize():
    assert slug("Coffee Cup") == "coffee_cup"
    assert normalize_name("Coffee-Cup") == normalize_name("coffee_cup") == "coffee cup"


@pytest.mark.parametrize("name", BUILTINS)
def test_object_spec_from_registry(name):
    obj = load_target(name)  # the spec with its verified grasp pool loaded
    coll = [p for p in obj.parts if not p.visual_only]
    vis = [p for p in obj.parts if p.visual_only]
    assert coll and all(isinstance(p, GeomPart) and p.kind == "mesh" and p.mesh_file.is_file() for p in coll)
    assert len(vis) == 1 and vis[0].mesh_file.is_file()
    assert sum(p.mass for p in coll) == pytest.approx(obj.mass, rel=1e-6)
    # origin = bbox centre: the object stands on the table with the origin ≈ extent[2] above it
    assert obj.rest_height == pytest.approx(obj.extent[2], abs=0.002)
    assert obj.keypoints_obj.shape == (9, 3)
    assert np.all(np.abs(obj.keypoints_obj) <= np.asarray(obj.extent) + 1e-6)
    # verified pool, best first; every grasp is a proper rigid transform
    G = len(obj.T_obj_grasp)
    assert G >= 50
    assert obj.grasp_scores is not None and np.all(np.diff(obj.grasp_scores) <= 1e-12)
    R = obj.T_obj_grasp[:, :3, :3]
    assert np.allclose(np.einsum("gji,gjk->gik", R, R), np.eye(3), atol=1e-6)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-6)
    # the 2F-85's stroke fits: every grasp's TCP sits inside the object's bounding box (+ pad length)
    assert np.all(np.abs(obj.T_obj_grasp[:, :3, 3]) <= np.asarray(obj.extent) + 0.03)


def test_realistic_sizes_and_masses():
    size = {n: 2 * np.asarray(load_object(n).extent) for n in BUILTINS}
    mass = {n: load_object(n).mass for n in BUILTINS}
    assert 0.06 <= size["soda can"][0] <= 0.07 and 0.11 <= size["soda can"][2] <= 0.13
    assert min(size["cereal box"][:2]) <= 0.07  # graspable across the thin side
    assert all(0.05 <= m <= 1.5 for m in mass.values())


@pytest.mark.parametrize("name", ["coffee cup", "toy duck"])
def test_builtin_object_in_physics_scene(name):
    """The scene compiles with the registry's mesh parts and the object rests on the table."""
    obj = load_object(name)
    model, info = build_scene(obj, SceneConfig(visual=False), mode="physics")
    d = mujoco.MjData(model)
    d.qpos[:] = info.home_qpos
    for _ in range(250):
        mujoco.mj_step(model, d)
    z = d.qpos[info.object_qpos_adr + 2]
    assert abs(z - obj.rest_height) < 0.005
    assert not any(w.number for w in d.warning)
