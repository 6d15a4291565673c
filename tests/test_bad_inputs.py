"""Every bad input of issue 12 through the real `karl` command: exit code != 0, one line, no traceback,
nothing written.  Registries and outputs live in temporary folders; nothing here writes into assets/."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from karl.assets import policy_path
from karl.control.policy import save_policy_file
from karl.objects.registry import BUILTIN_DIR, POOL_OVERRIDES_DIR, register_object
from karl_cli.main import app

runner = CliRunner()


def karl(*args: object):
    return runner.invoke(app, [str(a) for a in args])


def refused(r, *needles: str, after_work: bool = False) -> str:
    """The command failed with one ``error:`` line containing every needle, and no traceback; nothing else
    was printed unless the error could only show ``after_work`` (then a progress bar may precede it)."""
    out = r.output
    assert r.exit_code != 0, out
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in out, out
    lines = [line for line in out.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and (after_work or len(lines) == 1), out
    for n in needles:
        assert n in errors[0], (n, errors[0])
    return errors[0]


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(autouse=True)
def user_registry(tmp_path, monkeypatch) -> Path:
    """Each test gets an empty user registry of its own (never the real one, never assets/)."""
    reg = tmp_path / "user-registry"
    monkeypatch.setenv("KARL_OBJECTS_DIR", str(reg))
    return reg


def _box_mesh(path: Path, extents) -> Path:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation([0, 0, extents[2] / 2])
    m.export(path)
    return path


@pytest.fixture(scope="module")
def boxes(tmp_path_factory) -> Path:
    """A registry with 'gizmo' (no grasp pool) and 'widget' (a pool without one held grasp)."""
    from karl.grasping.pool import GraspPool, save_grasp_pool

    root = tmp_path_factory.mktemp("boxes")
    reg = root / "reg"
    src = _box_mesh(root / "box.obj", (0.05, 0.04, 0.09))
    register_object(src, "gizmo", units="m", mass=0.2, registry=reg)
    e = register_object(src, "widget", units="m", mass=0.2, registry=reg)
    z = np.zeros(2)
    save_grasp_pool(e.grasps_file, GraspPool(np.tile(np.eye(4), (2, 1, 1)), z, z, z, z.astype(bool), z, z + 1, z))
    return reg


@pytest.fixture()
def boxes_copy(boxes, tmp_path) -> Path:
    dst = tmp_path / "boxes"
    shutil.copytree(boxes, dst)
    return dst


# ------------------------------------------------------------------ grasp pools


def test_a_pool_for_a_builtin_goes_to_the_user_registry_and_is_never_replaced_without_force(user_registry):
    shipped = BUILTIN_DIR / "soda_can" / "grasps.npz"
    before = sha(shipped)
    r = karl("grasps", "soda can", "--n", 3, "--json")
    assert r.exit_code == 0, r.output
    override = user_registry / POOL_OVERRIDES_DIR / "soda_can.npz"
    assert json.loads(r.stdout)["file"] == str(override) and override.is_file()
    assert sha(shipped) == before  # the built-in asset is read-only
    shown = json.loads(karl("objects", "show", "soda can", "--json").stdout)
    assert shown["grasps"]["file"] == str(override) and shown["grasps"]["candidates"] == 3
    first = sha(override)
    line = refused(karl("grasps", "soda can", "--n", 2), "already has a grasp pool", "--force")
    assert str(override) in line and sha(override) == first
    r = karl("grasps", "soda can", "--n", 2, "--force", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["candidates"] == 2 and sha(shipped) == before


def test_a_pool_without_one_held_grasp_is_refused_and_not_written(boxes_copy, monkeypatch):
    import karl.grasping.verify as verify

    def nothing_holds(rig, T, width, cfg=None, rng=None, progress=None):
        g = len(width)
        return verify.VerifyResult(np.zeros(g, bool), np.zeros(g, int), np.ones(g, int), np.zeros(g), np.zeros(g))

    monkeypatch.setattr(verify, "verify_grasps", nothing_holds)
    pool = boxes_copy / "gizmo" / "grasps.npz"
    refused(karl("grasps", "gizmo", "--n", 3, "--registry", boxes_copy), "none of the", "held",
            after_work=True)
    assert not pool.exists()


@pytest.mark.parametrize("name", ["gizmo", "widget"])
def test_run_on_an_object_without_a_usable_pool_is_one_line(boxes, tmp_path, name):
    out = tmp_path / "out"
    refused(karl("run", "--object", name, "--registry", boxes, "--perception", "oracle", "--no-video",
                 "--out", out), "has no grasp pool", "karl grasps")
    assert not out.exists()


def test_run_reads_the_registry_option_like_the_other_commands(boxes, tmp_path):
    # the object only exists in --registry: found there (then refused for its missing pool), unknown without it
    refused(karl("run", "--object", "gizmo", "--registry", boxes, "--no-video", "--out", tmp_path / "o"),
            "gizmo", "grasp pool")
    refused(karl("run", "--object", "gizmo", "--no-video", "--out", tmp_path / "o"), "gizmo")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ object bounds


@pytest.mark.parametrize("extents,mass,needle", [
    ((10.0, 0.05, 0.05), None, "longest side must be 20-350 mm"),  # a 10 m bar
    ((0.001, 0.001, 0.001), None, "longest side must be 20-350 mm"),  # a 1 mm cube
    ((0.05, 0.04, 0.09), 12.5, "outside 5 g - 2.0 kg"),
    ((0.05, 0.04, 0.09), 5e-7, "outside 5 g - 2.0 kg"),
    ((0.30, 0.05, 0.30), None, "outside 5 g - 2.0 kg"),  # 500 kg/m³ × 4.5 l = 2.25 kg
])
def test_objects_outside_the_task_envelope_are_refused_with_the_bounds(tmp_path, user_registry, extents, mass,
                                                                        needle):
    src = _box_mesh(tmp_path / "thing.obj", extents)
    args = ["register", src, "--name", "thing", "--units", "m"] + (["--mass", mass] if mass is not None else [])
    refused(karl(*args), needle)
    assert not user_registry.exists() or not any(user_registry.iterdir())


# ------------------------------------------------------------------ numeric options and seeds


@pytest.mark.parametrize("args", [
    ["run", "--perception", "oracle", "--no-video"],
    ["grasps", "soda can", "--n", "3"],
    ["train", "--steps", "64"],
    ["eval", "stage", "5", "--episodes", "1"],
    ["eval", "speed", "--episodes", "1"],
    ["bench", "ekf"],
    ["bench", "judge", "--episodes", "1"],
])
def test_negative_seeds_are_refused_before_any_work(args, tmp_path):
    refused(karl(*args, "--seed", "-1", *(["--out", tmp_path / "o"] if args[0] in ("run", "train") else [])),
            "--seed must be ≥ 0 (got -1)")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args", [
    ["eval", "stage", "5"], ["eval", "tracking-loss"], ["eval", "speed"], ["bench", "sim"], ["bench", "judge"],
    ["train"],
])
def test_count_options_are_checked_the_same_way_everywhere(args, tmp_path):
    refused(karl(*args, "--envs", "0"), "--envs must be ≥ 1 (got 0)")
    if args[0] == "eval" or args[:2] == ["bench", "judge"]:
        refused(karl(*args, "--episodes", "0"), "--episodes must be ≥ 1 (got 0)")


def test_other_counts(tmp_path):
    refused(karl("grasps", "soda can", "--n", "0"), "--n must be ≥ 1 (got 0)")
    refused(karl("bench", "grasps", "--n", "0"), "--n must be ≥ 1 (got 0)")
    refused(karl("train", "--steps", "0"), "--steps must be ≥ 1 (got 0)")
    refused(karl("train", "--checkpoint-every", "0"), "--checkpoint-every must be ≥ 1 (got 0)")
    refused(karl("bench", "sim", "--repeats", "0"), "--repeats must be ≥ 1 (got 0)")


def test_an_unknown_lost_control_is_refused_before_any_work():
    refused(karl("eval", "stage", "5", "--lost-control", "wander"), "--lost-control must be one of policy, look_at",
            "'wander'")


def test_a_reversed_stage_range_says_so():
    refused(karl("train", "--stage", "3..1"), "reversed", "1..3")
    refused(karl("train", "--stage", "4..9"), "outside this curriculum's stages 0..5")


# ------------------------------------------------------------------ outputs, checked before any work


def _bad_outputs(tmp_path: Path) -> dict[str, Path]:
    a_file = tmp_path / "a-file"
    a_file.write_text("keep me")
    return {"a file": a_file, "under a file": a_file / "sub", "unwritable": Path("/proc/karl-test-out")}


@pytest.mark.parametrize("kind", ["a file", "under a file", "unwritable"])
def test_run_and_train_refuse_a_bad_out_folder_before_simulating(tmp_path, kind):
    out = _bad_outputs(tmp_path)[kind]
    for args in (["run", "--perception", "oracle", "--no-video"], ["train", "--steps", "64"],
                 ["eval", "all", "--episodes", "1"]):
        refused(karl(*args, "--out", out), "--out")
    assert (tmp_path / "a-file").read_text() == "keep me"
    assert {p.name for p in tmp_path.iterdir()} - {"user-registry"} == {"a-file"}


@pytest.mark.parametrize("kind", ["a folder", "under a file", "unwritable"])
def test_eval_tables_refuse_a_bad_out_file_before_simulating(tmp_path, kind):
    out = tmp_path if kind == "a folder" else _bad_outputs(tmp_path)[kind]
    refused(karl("eval", "ablation", "--episodes", "2", "--envs", "2", "--out", out), "--out")
    refused(karl("run", "--perception", "oracle", "--no-video", "--out", tmp_path / "o", "--rerun", out
                 if kind != "a folder" else tmp_path), "--rerun")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ policy files


def _policy(tmp_path: Path, change=None, name: str = "policy.pt", checksum: bool = False) -> Path:
    """A copy of the shipped KARL policy, changed by ``change(data)``; written raw (the stored checksum
    is kept as it was) unless ``checksum``, which re-saves it through save_policy_file."""
    data = torch.load(policy_path("karl"), weights_only=True)
    if change is not None:
        change(data)
    path = tmp_path / name
    if checksum:
        save_policy_file(path, {k: v for k, v in data.items() if k not in ("format", "weights_sha256")})
    else:
        torch.save(data, path)
    return path


def _flip_tensor_bytes(path: Path, n: int = 2000) -> None:
    """Invert ``n`` bytes in the middle of the largest tensor stored in a torch zip file."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    h = info.header_offset
    start = h + 30 + int.from_bytes(raw[h + 26:h + 28], "little") + int.from_bytes(raw[h + 28:h + 30], "little")
    mid = start + info.file_size // 2 - n // 2
    raw[mid:mid + n] = bytes(b ^ 0xFF for b in raw[mid:mid + n])
    path.write_bytes(bytes(raw))


def _eval_with(path: Path):
    return karl("eval", "stage", "5", "--policy", path, "--episodes", "1", "--envs", "1", "--json")


def test_flipped_bytes_in_the_weights_are_refused(tmp_path):
    p = _policy(tmp_path)
    _flip_tensor_bytes(p)
    refused(_eval_with(p), "do not match their stored checksum")
    refused(karl("run", "--policy", p, "--perception", "oracle", "--no-video", "--out", tmp_path / "o"),
            "checksum")  # the default controller (auto) must not fall back to PBVS on a file the user named
    assert not (tmp_path / "o").exists()


def _drop(key):
    return lambda d: d.pop(key)


def _nan_weight(d):
    w = d["policy_state"]["action_net.weight"]
    w[0, 0] = math.nan


def _no_curriculum(d):
    d["meta"] = {k: v for k, v in d["meta"].items() if k != "curriculum"}


def _other_layout(d):
    from karl.control.provenance import obs_terms

    d["meta"] = {**d["meta"], "provenance": {**d["meta"]["provenance"], "obs_layout": 1, "obs_terms": obs_terms(1)}}


def _redefined_layout(d):
    d["meta"] = {**d["meta"], "provenance": {**d["meta"]["provenance"], "obs_terms": [["P_g", 12], ["b", 37]]}}


@pytest.mark.parametrize("change,checksum,needle", [
    (_drop("net_arch"), False, "field 'net_arch' is missing"),
    (_drop("meta"), False, "field 'meta' is missing"),
    (_no_curriculum, False, "field 'meta.curriculum' is missing"),
    (_nan_weight, True, "policy_state.action_net.weight holds non-finite values"),
    (_nan_weight, False, "policy_state.action_net.weight holds non-finite values"),
    (_other_layout, True, "observation layout 1 but the weights read layout 2"),
    (_redefined_layout, True, "observation layout 2 was"),
], ids=["no-net_arch", "no-meta", "no-curriculum", "nan-resaved", "nan-raw", "layout", "redefined-layout"])
def test_broken_policy_files_name_what_is_wrong(tmp_path, change, checksum, needle):
    refused(_eval_with(_policy(tmp_path, change, checksum=checksum)), needle)


def test_a_good_copy_still_passes_the_checks(tmp_path):
    from karl.control.policy import KarlPolicy

    assert KarlPolicy.load(_policy(tmp_path)).meta["curriculum"] == "karl"


# ------------------------------------------------------------------ JSON and the command set


def test_eval_json_is_strict_when_nothing_succeeds(monkeypatch):
    import karl_cli.eval as eval_cli

    monkeypatch.setattr(eval_cli, "evaluate_stage", lambda *a, **k: {
        "success_pct": 0.0, "median_time_to_grasp_s": math.nan, "peak_tcp_speed_m_s": {"max": math.inf}})
    r = karl("eval", "stage", "5", "--episodes", "1", "--envs", "1", "--json")
    assert r.exit_code == 0, r.output

    def no_constants(name):
        raise AssertionError(f"{name} in the JSON output")

    res = json.loads(r.stdout, parse_constant=no_constants)
    assert res["median_time_to_grasp_s"] is None and res["peak_tcp_speed_m_s"]["max"] is None


@pytest.mark.parametrize("cmd", [["register"], ["grasps"], ["objects", "list"], ["bench", "perception"],
                                 ["run"], ["train"], ["eval", "stage"]])
def test_every_command_is_the_real_one(cmd):
    """No "not implemented yet" placeholder stands in for a command (a broken install must fail loudly)."""
    r = karl(*cmd, "--help")
    assert r.exit_code == 0 and "not implemented" not in r.output.lower(), r.output
    assert "Usage" in r.output
