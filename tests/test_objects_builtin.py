"""The procedural built-in objects and their generator."""

from __future__ import annotations

import numpy as np
import pytest

from karl.grasping import load_grasp_pool
from karl.objects import find_object
from karl.objects.builtin import BUILTIN_OBJECTS, generate_builtin
from karl.objects.registry import BUILTIN_DIR


@pytest.mark.parametrize("recipe", BUILTIN_OBJECTS, ids=lambda r: r.name)
def test_recipes_are_closed_solids_of_plausible_size(recipe):
    mesh = recipe.make()
    assert all(part.is_watertight for part in mesh.split(only_watertight=False))
    assert mesh.volume > 0
    size = mesh.bounds[1] - mesh.bounds[0]
    assert np.all(size > 0.03) and np.all(size < 0.3)
    # graspable across at least one horizontal side, at least low down (the cup tapers)
    low = mesh.vertices[mesh.vertices[:, 2] < mesh.bounds[0, 2] + 0.3 * size[2]]
    assert min(np.ptp(low[:, :2], axis=0)) <= 0.074


def test_assets_are_small_and_complete():
    for recipe in BUILTIN_OBJECTS:
        e = find_object(recipe.name)
        assert e.folder.parent == BUILTIN_DIR
        files = [p for p in e.folder.rglob("*") if p.is_file()]
        assert sum(p.stat().st_size for p in files) < 1_000_000
        assert e.has_grasps and (e.folder / e.meta.visual_mesh).is_file()
        assert all((e.folder / p).is_file() for p in e.meta.collision_parts)


def test_generate_builtin_regenerates_an_object(tmp_path):
    (folder,) = generate_builtin(tmp_path, names=("cereal box",), n_grasps=10, seed=1)
    assert (folder / "meta.toml").is_file() and (folder / "mesh.obj").is_file()
    pool = load_grasp_pool(folder / "grasps.npz")
    assert len(pool) == 10 and pool.n_held >= 8
