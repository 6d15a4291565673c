"""`karl objects`, `karl register`, `karl grasps` through typer's CliRunner (real files, real physics)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
import typer
from typer.testing import CliRunner

from karl_cli.grasps import grasps_command
from karl_cli.objects import app as objects_app
from karl_cli.register import register_command


@pytest.fixture()
def cli(tmp_path, monkeypatch):
    monkeypatch.setenv("KARL_OBJECTS_DIR", str(tmp_path / "reg"))
    app = typer.Typer()
    app.add_typer(objects_app, name="objects")
    app.command("register")(register_command)
    app.command("grasps")(grasps_command)
    runner = CliRunner()
    return lambda *args: runner.invoke(app, [str(a) for a in args])


def _block(path, scale=1.0):
    m = trimesh.creation.box(extents=np.array([0.05, 0.04, 0.09]) * scale)
    m.export(path)
    return path


def test_objects_list_and_show(cli):
    r = cli("objects", "list", "--json")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    names = {row["name"] for row in rows}
    assert {"coffee cup", "milk carton", "soda can", "bottle", "cereal box", "toy duck"} <= names
    assert all(row["grasps"]["verified"] >= 50 for row in rows)
    r = cli("objects", "show", "MUG", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["name"] == "coffee cup"
    r = cli("objects", "list")
    assert r.exit_code == 0 and "soda can" in r.output


def test_unknown_object_is_one_red_line(cli):
    r = cli("objects", "show", "cofee cup")
    assert r.exit_code == 1
    text = " ".join(r.output.split())  # rich soft-wraps the one message at the terminal width
    assert text.startswith("error: unknown object 'cofee cup'") and text.count("error:") == 1
    assert "Did you mean 'coffee cup'" in text and "Traceback" not in r.output


def test_register_then_grasps(cli, tmp_path):
    src = _block(tmp_path / "block.stl", scale=1000.0)
    r = cli("register", src, "--name", "Test Block", "--alias", "brick", "--units", "mm", "--mass", "0.2", "--json")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["name"] == "test block" and out["aliases"] == ["brick"] and out["mass"] == 0.2
    r = cli("register", src, "--name", "brick", "--units", "mm")
    text = " ".join(r.output.split())
    assert r.exit_code == 1 and "already taken" in text and "--force" in text
    r = cli("register", src, "--name", "test block", "--units", "mm", "--force", "--json")
    assert r.exit_code == 0
    r = cli("grasps", "Test Block", "--n", "12", "--seed", "3", "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["candidates"] == 12 and s["verified"] >= 10
    r = cli("objects", "show", "test block", "--json")
    assert json.loads(r.stdout)["grasps"]["verified"] == s["verified"]


@pytest.mark.parametrize(
    "args, message",
    [
        (("missing.obj", "--name", "x", "--units", "m"), "not found"),
        (("block_mm.stl", "--name", "x"), "looks like millimetres"),
        (("block_mm.stl", "--name", "x", "--units", "km"), "unknown units"),
        (("block_mm.stl", "--name", "x", "--units", "mm", "--scale", "0.001"), "either units or scale"),
    ],
)
def test_register_bad_input(cli, tmp_path, args, message):
    _block(tmp_path / "block_mm.stl", scale=1000.0)
    args = (tmp_path / args[0], *args[1:])
    r = cli("register", *args)
    assert r.exit_code == 1 and message in " ".join(r.output.split())
    assert not (tmp_path / "reg").exists() or not any((tmp_path / "reg").iterdir())
