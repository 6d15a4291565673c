"""Procedural objects: seeded generation, the shipped training / held-out sets, object sets, and
the registry ↔ grasp-pool split (the registry never imports karl.grasping)."""

from __future__ import annotations

import ast
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from karl.errors import UnknownNameError
from karl.grasping import GraspPoolError, load_grasp_pool, load_target
from karl.objects import find_object, load_object, object_sets, register_object, resolve_objects
from karl.objects.builtin import BUILTIN_OBJECTS
from karl.objects.procedural import (
    FAMILIES,
    GRASP_WIDTH,
    HELDOUT_SET,
    MAX_EXTENT,
    MAX_MASS,
    MIN_HELD,
    MIN_MASS,
    MIN_WIDTH,
    PROCEDURAL_OBJECTS,
    TRAIN_SET,
    build_procedural,
    check_envelope,
    generate_shape,
)
from karl.objects.registry import BUILTIN_DIR

STROKE = 0.085  # m, Robotiq 2F-85
SYMMETRY = {"box": "none", "cylinder": "z", "sphere": "full", "capsule": "none", "blob": "none"}


@pytest.fixture(autouse=True)
def _empty_user_registry(tmp_path, monkeypatch):
    monkeypatch.setenv("KARL_OBJECTS_DIR", str(tmp_path / "user"))


# ------------------------------------------------------------------ generation


@pytest.mark.parametrize("family", FAMILIES)
def test_generation_is_deterministic_per_seed(family):
    a, b = generate_shape(family, 7), generate_shape(family, 7)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.mesh.faces, b.mesh.faces)
    assert a.params == b.params and a.mass == b.mass and a.density == b.density and a.rgba == b.rgba
    other, redraw = generate_shape(family, 8), generate_shape(family, 7, draw=1)
    assert not np.allclose(a.size, other.size) and not np.allclose(a.size, redraw.size)


@pytest.mark.parametrize("family", FAMILIES)
def test_generated_shapes_stay_inside_the_envelope(family):
    for seed in range(25):
        s = generate_shape(family, seed)
        size = s.size
        assert check_envelope(size) is None, (family, seed, size)
        assert size.min() >= MIN_WIDTH - 1e-9 and size.max() <= MAX_EXTENT + 1e-9
        assert size[:2].min() <= GRASP_WIDTH + 1e-9  # the pads close on it with margin
        assert np.allclose(s.mesh.bounds[0], -s.mesh.bounds[1])  # origin at the bbox centre
        assert s.mesh.is_watertight and s.mesh.volume > 0
        assert s.mesh.convex_hull.volume <= 1.01 * s.mesh.volume  # convex
        assert MIN_MASS <= s.mass <= MAX_MASS
        assert s.symmetric == SYMMETRY[family]


def test_envelope_rejects_bad_sizes():
    assert check_envelope([0.05, 0.05, 0.1]) is None
    assert "thinnest" in check_envelope([0.01, 0.05, 0.1])
    assert "longest" in check_envelope([0.05, 0.05, 0.3])
    assert "horizontal" in check_envelope([0.08, 0.09, 0.1])
    with pytest.raises(UnknownNameError, match="cylinder"):
        generate_shape("cylindre", 0)


# ------------------------------------------------------------------ shipped sets


def test_shipped_sets_are_fixed_and_disjoint():
    assert len(TRAIN_SET) == 12 and len(HELDOUT_SET) == 6
    assert {r.family for r in TRAIN_SET} == set(FAMILIES) == {r.family for r in HELDOUT_SET}
    assert not {r.seed for r in TRAIN_SET} & {r.seed for r in HELDOUT_SET}
    assert not {r.name for r in TRAIN_SET} & {r.name for r in HELDOUT_SET}
    assert all(r.name.startswith("proc ") for r in TRAIN_SET)
    assert all(r.name.startswith("heldout ") for r in HELDOUT_SET)


@pytest.mark.parametrize("recipe", PROCEDURAL_OBJECTS, ids=lambda r: r.name)
def test_shipped_object_loads_with_a_verified_pool(recipe):
    obj = load_target(recipe.name)
    assert obj.name == recipe.name
    assert obj.grasps_file is not None and obj.grasps_file.parent.parent == BUILTIN_DIR
    assert len(obj.T_obj_grasp) >= MIN_HELD and len(obj.grasp_scores) == len(obj.T_obj_grasp)
    assert np.all(np.diff(obj.grasp_scores) <= 1e-12)  # best first
    R = obj.T_obj_grasp[:, :3, :3]
    assert np.allclose(np.einsum("gji,gjk->gik", R, R), np.eye(3), atol=1e-6)
    pool = load_grasp_pool(obj.grasps_file)
    assert pool.n_held == len(obj.T_obj_grasp)
    assert np.all(pool.width[pool.held] < STROKE)
    size = 2 * np.asarray(obj.extent)
    assert size[:2].min() < STROKE and check_envelope(size) is None
    assert MIN_MASS <= obj.mass <= MAX_MASS and obj.symmetric == SYMMETRY[recipe.family]
    assert obj.rest_height == pytest.approx(obj.extent[2], abs=0.002)
    # meta.toml records the generator; regenerating from it gives the shipped shape
    gen = find_object(recipe.name).meta.generator
    assert (gen["family"], gen["seed"], gen["set"]) == (recipe.family, recipe.seed, recipe.object_set)
    shape = generate_shape(gen["family"], gen["seed"], gen["draw"])
    assert np.allclose(shape.size, size, atol=2e-4) and shape.mass == pytest.approx(obj.mass)


@pytest.mark.parametrize("recipe", PROCEDURAL_OBJECTS, ids=lambda r: r.name)
def test_procedural_object_rests_upright_in_a_physics_scene(recipe):
    """The scene compiles with the generated mesh; on the table the object stays at rest, z up."""
    import mujoco

    from karl.sim.config import SceneConfig
    from karl.sim.scene import build_scene

    obj = load_target(recipe.name)
    model, info = build_scene(obj, SceneConfig(visual=False), mode="physics")
    d = mujoco.MjData(model)
    d.qpos[:] = info.home_qpos
    adr = info.object_qpos_adr
    d.qpos[adr + 1] += 0.35  # beside the arm's home pose, which reaches down to ≈ 0.12 m over the default spot
    for _ in range(400):
        mujoco.mj_step(model, d)
    assert abs(d.qpos[adr + 2] - obj.rest_height) < 0.002
    q = d.qpos[adr + 3: adr + 7]
    tilt = 2 * np.degrees(np.arccos(np.clip(np.hypot(q[0], q[3]), 0, 1)))  # body z vs world z
    assert tilt < 2.0 or obj.symmetric == "full"
    touching = {model.geom(g).name for c in d.contact[: d.ncon] for g in (c.geom1, c.geom2)}
    assert "table" in touching
    assert not any(w.number for w in d.warning)


def test_procedural_assets_stay_small():
    total = 0
    for recipe in PROCEDURAL_OBJECTS:
        folder = find_object(recipe.name).folder
        total += sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    assert total < 3_000_000


def test_build_procedural_writes_one_object(tmp_path):
    (folder,) = build_procedural(tmp_path, names=("heldout sphere 0",), n_grasps=8, min_held=1)
    e = find_object("heldout sphere 0", tmp_path)
    assert e.folder == folder and e.has_grasps
    assert e.meta.generator["seed"] == 902 and e.meta.generator["n_grasps"] == 8
    assert len(load_target("heldout sphere 0", tmp_path).T_obj_grasp) >= 1


def test_build_procedural_rejects_and_redraws_thin_pools(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="karl.objects.procedural"):
        with pytest.raises(GraspPoolError, match="no draw of 2"):
            build_procedural(tmp_path, names=("proc box 1",), n_grasps=4, min_held=5, max_draws=2)
    rejected = [r.getMessage() for r in caplog.records if "rejecting" in r.getMessage()]
    assert len(rejected) == 2 and "draw 0" in rejected[0] and "draw 1" in rejected[1]
    assert not (tmp_path / "proc_box_1").exists()
    with pytest.raises(UnknownNameError):
        build_procedural(tmp_path, names=("proc teapot 0",))


# ------------------------------------------------------------------ object sets


def test_sets_resolve():
    builtin = resolve_objects("builtin")
    assert builtin == [r.name for r in BUILTIN_OBJECTS]
    assert resolve_objects("procedural") == [r.name for r in TRAIN_SET]
    assert resolve_objects("train") == builtin + [r.name for r in TRAIN_SET]
    assert resolve_objects("heldout") == [r.name for r in HELDOUT_SET]
    assert resolve_objects("all") == resolve_objects("train") + resolve_objects("heldout")
    assert resolve_objects("ALL") == resolve_objects("all")
    assert list(object_sets()) == ["builtin", "procedural", "train", "heldout", "all"]


def test_heldout_never_in_train():
    train, heldout = set(resolve_objects("train")), set(resolve_objects("heldout"))
    assert heldout and train and not (train & heldout)
    assert not set(object_sets()["train"]) & set(object_sets()["heldout"])


def test_names_aliases_and_mixes_resolve():
    assert resolve_objects("mug") == ["coffee cup"]
    assert resolve_objects("Proc_Box_0") == ["proc box 0"]
    assert resolve_objects("box") == ["box"]  # the primitive
    mix = resolve_objects("builtin, mug, heldout blob 1")
    assert mix == [r.name for r in BUILTIN_OBJECTS] + ["heldout blob 1"]  # "mug" is already in


def test_unknown_set_or_name_lists_the_known_ones():
    with pytest.raises(UnknownNameError) as e:
        resolve_objects("trian")
    msg = str(e.value)
    assert "heldout" in msg and "coffee cup" in msg and "Did you mean 'train'" in msg
    with pytest.raises(UnknownNameError):
        resolve_objects(" , ")


def test_set_members_missing_from_the_registry_are_an_error(monkeypatch, tmp_path):
    import karl.objects.registry as registry

    monkeypatch.setattr(registry, "BUILTIN_DIR", tmp_path / "nothing")
    with pytest.raises(UnknownNameError, match="proc box 0"):
        resolve_objects("procedural")


def test_cli_lists_sets(monkeypatch):
    from karl_cli.objects import app as objects_app

    app = typer.Typer()
    app.add_typer(objects_app, name="objects")
    runner = CliRunner()
    r = runner.invoke(app, ["objects", "sets", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["heldout"] == [x.name for x in HELDOUT_SET]
    r = runner.invoke(app, ["objects", "list", "--set", "heldout", "--json"])
    assert r.exit_code == 0, r.output
    assert [row["name"] for row in json.loads(r.stdout)] == [x.name for x in HELDOUT_SET]
    r = runner.invoke(app, ["objects", "show", "proc blob 0", "--json"])
    assert json.loads(r.stdout)["generator"]["family"] == "blob"


# ------------------------------------------------------------------ registry ↔ grasping


def _imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` statement anywhere in ``path`` names (top level or inside functions)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


@pytest.mark.parametrize("module", ["registry", "spec", "sets", "mesh_import", "raycast", "gripper_fit"])
def test_object_modules_never_import_grasping(module):
    import karl.objects

    path = Path(karl.objects.__file__).parent / f"{module}.py"
    assert not any(m == "karl.grasping" or m.startswith("karl.grasping.") for m in _imported_modules(path))


def test_importing_the_registry_leaves_grasping_unloaded():
    code = (
        "import sys, karl.objects, karl.objects.registry as r, karl.objects.sets; "
        "r.load_object('soda can'); karl.objects.resolve_objects('all'); "
        "print(sorted(m for m in sys.modules if m.startswith('karl.grasping')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_load_object_has_no_grasps_load_target_has_them():
    plain = load_object("soda can")
    assert plain.T_obj_grasp.shape == (0, 4, 4) and plain.grasps_file is not None
    full = load_target("can")
    assert full.name == "soda can" and len(full.T_obj_grasp) >= 50
    assert full.parts == plain.parts and full.mass == plain.mass
    assert len(load_target("soda can", only_held=False).T_obj_grasp) == len(load_grasp_pool(plain.grasps_file))


@pytest.mark.parametrize("name", ["box", "cylinder", "sphere"])
def test_primitives_keep_their_grasps_through_load_target(name):
    obj = load_target(name)
    assert obj.name == name and obj.grasps_file is None
    assert len(obj.T_obj_grasp) > 0 and np.array_equal(obj.T_obj_grasp, load_object(name).T_obj_grasp)


def test_load_target_without_a_pool(tmp_path):
    import trimesh

    src = tmp_path / "block.obj"
    trimesh.creation.box(extents=(0.05, 0.04, 0.1)).export(src)
    register_object(src, "pool-less block", units="m", mass=0.2, registry=tmp_path / "reg")
    with pytest.raises(GraspPoolError, match="karl grasps"):
        load_target("pool-less block", tmp_path / "reg")
    assert len(load_target("pool-less block", tmp_path / "reg", require=False).T_obj_grasp) == 0
