"""Antipodal sampling on real meshes: widths, friction cone, collision-free candidates."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from karl.grasping import AntipodalSampler, GraspGenerator, SamplerConfig
from karl.grasping.gripper_rig import GripperRig
from karl.grasping.sampling import MeshRaycaster, antipodal_pairs, max_antipodal_check
from karl.objects import find_object, load_object
from karl.objects.builtin import make_coffee_cup
from karl.objects.mesh_import import MeshImportError


def _mesh(name: str) -> trimesh.Trimesh:
    e = find_object(name)
    return trimesh.load(e.folder / e.meta.visual_mesh, force="mesh", process=False)


def test_box_pairs_span_the_thin_side():
    box = trimesh.creation.box(extents=(0.19, 0.065, 0.28))
    pairs = antipodal_pairs(box, MeshRaycaster(box), 800, np.random.default_rng(0), friction=0.4,
                            max_width=0.074, min_width=0.01, max_opening=0.086)
    assert len(pairs.width) > 50
    assert np.allclose(np.abs(pairs.axis[:, 1]), 1.0, atol=0.25)  # across y only
    assert np.all((pairs.width >= 0.065 - 1e-6) & (pairs.width <= 0.065 / np.cos(np.arctan(0.2)) + 1e-6))


def test_cup_is_grasped_across_its_cavity():
    """Rays through a hollow cup find the far outer wall, not just the 6 mm wall."""
    cup = make_coffee_cup()
    cup.apply_translation(-cup.bounds.mean(axis=0))
    pairs = antipodal_pairs(cup, MeshRaycaster(cup), 1500, np.random.default_rng(0), friction=0.4,
                            max_width=0.074, min_width=0.01, max_opening=0.086)
    assert np.sum(pairs.width > 0.055) > 50


def test_too_large_check():
    with pytest.raises(MeshImportError, match="too large"):
        max_antipodal_check(trimesh.creation.box(extents=(0.2, 0.2, 0.2)), 0.086)
    max_antipodal_check(trimesh.creation.box(extents=(0.2, 0.05, 0.2)), 0.086)


def test_sampler_candidates_are_antipodal_and_collision_free():
    obj = load_object("cereal box")
    rig = GripperRig(obj)
    sampler = AntipodalSampler(SamplerConfig(), rig=rig)
    assert isinstance(sampler, GraspGenerator)
    g = sampler.generate(obj, _mesh("cereal box"), 30, np.random.default_rng(1))
    assert len(g) == 30
    assert np.all(np.diff(g.score) <= 0) and np.all((g.score >= 0) & (g.score <= 1))
    # closing axis (TCP x) along the contacts; the contacts lie on the pads' line
    axis = g.contacts[:, 1] - g.contacts[:, 0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    assert np.allclose(np.abs(np.sum(axis * g.T_obj_grasp[:, :3, 0], axis=1)), 1.0, atol=1e-9)
    assert np.all(g.width <= rig.geo.max_opening - SamplerConfig().width_margin + 1e-9)
    for T in g.T_obj_grasp:
        assert not rig.grasp_collides(T)
    # nothing from below: with the object upright the approach points at most 10° upwards
    assert np.all(g.T_obj_grasp[:, 2, 2] <= np.sin(np.deg2rad(10.0)) + 1e-9)


def test_collision_check_rejects_a_grasp_inside_the_object():
    obj = load_object("soda can")
    rig = GripperRig(obj)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # approach straight down ...
    T[2, 3] = 0.0  # ... with the TCP at the can's centre: the palm is inside the can
    assert rig.grasp_collides(T, table=False)
    T[2, 3] = obj.extent[2] + 0.005  # TCP just above the lid: fingers straddle nothing, palm above
    assert not rig.grasp_collides(T, table=False, approach_offsets=(0.0,))
