"""Where a policy came from, and a checksum of its weights.

A policy file (:mod:`karl.control.policy`) carries two records written here:

* ``weights_sha256`` (top level): SHA-256 over the network tensors, the observation
  statistics and the numbers that shape the network (:func:`weights_checksum`).  The loader
  recomputes it and refuses a file whose bytes changed since it was written.
* ``meta["provenance"]`` (:func:`collect_provenance`)::

      version             1
      recorded_at         "train" (written by karl train), "ship" (computed when the run was
                          shipped because its files predate provenance) or "resave"
      git_commit          40 hex digits of the checked-out commit, or None outside a checkout
      git_dirty           True when a tracked file differs from the index, None when unknown
      obs_layout          observation layout the policy reads (karl.task.observation)
      obs_terms           [[name, width], ...] of that layout: what "layout N" meant then
      configs             {file name: SHA-256} of the curriculum, env and robot config files
                          (None when unknown)
      config_values       {file name: SHA-256} of each file's *validated values*
                          (:func:`config_values_sha256`: defaults filled in, comments and layout
                          ignored); absent in records written before it existed
      libraries           {karl, torch, stable_baselines3, mujoco, numpy, python: version}

At load, :func:`check_provenance` refuses an observation layout this karl does not read the
same way and :func:`config_drift` names the config files that changed since training: a file
whose bytes differ but whose validated values are those recorded (an edited comment, a key
written out at its default) has not changed what the policy was trained on.  A file that differs
only in keys of :data:`JUDGE_ONLY_KEYS` (how the physics judge simulates a grasp, which the
policy neither observes nor controls) is named by :func:`judge_drift` instead: the policy runs as
trained, only the physics under its grasps differs from its physics-judged training tail.

The git state is read from the ``.git`` folder's files (HEAD, refs, index) without running
git, so recording it never touches the repository.  ``git_dirty`` compares each tracked
file with its index entry (size and blob hash); changes staged but not committed are not
seen.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import subprocess
import tempfile
import struct
import tomllib
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

PROVENANCE_VERSION = 1
#: Provenance ``recorded_at`` values.
RECORDED_AT = ("train", "ship", "resave")
#: Config files (besides the curriculum's) a policy's behaviour depends on.
CONFIG_NAMES = ("env", "robot")
_LIBRARIES = ("karl", "torch", "stable_baselines3", "mujoco", "numpy")
_REPO_ROOT = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------ weights checksum


def _as_array(v: Any) -> np.ndarray:
    """A tensor or array as a contiguous numpy array (CPU)."""
    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(v))


def weights_checksum(data: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of a policy file's weights: every ``policy_state`` tensor (name, dtype,
    shape, bytes, in sorted name order), ``obs_mean``, ``obs_var`` and the scalars
    ``net_arch``, ``obs_dim``, ``act_dim``, ``clip_obs``, ``epsilon``, ``log_std_init``.

    Raises:
        KeyError: a field it covers is absent (the loader checks for them first).
    """
    h = hashlib.sha256()
    state = data["policy_state"]
    for name in sorted(state):
        a = _as_array(state[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    for name in ("obs_mean", "obs_var"):
        a = _as_array(data[name]).astype(np.float64)
        h.update(f"{name}|{a.shape}|".encode())
        h.update(a.tobytes())
    scalars = [list(data["net_arch"]), int(data["obs_dim"]), int(data["act_dim"]), float(data["clip_obs"]),
               float(data["epsilon"]), float(data.get("log_std_init", 0.0))]
    h.update(repr(scalars).encode())
    return h.hexdigest()


# ------------------------------------------------------------------ git state from files


def _git_dir(root: Path) -> Path | None:
    """The ``.git`` folder of the checkout at ``root`` (following a ``gitdir:`` file), or None."""
    dot = root / ".git"
    if dot.is_dir():
        return dot
    if dot.is_file():
        text = dot.read_text().strip()
        if text.startswith("gitdir:"):
            p = Path(text.split(":", 1)[1].strip())
            return p if p.is_absolute() else (root / p).resolve()
    return None


def _common_dir(git: Path) -> Path:
    """Where a checkout's shared refs live: for a linked worktree (``git worktree add``) the main
    repository's ``.git`` named by its ``commondir`` file, else ``git`` itself."""
    common = git / "commondir"
    if common.is_file():
        p = Path(common.read_text().strip())
        return p if p.is_absolute() else (git / p).resolve()
    return git


def _resolve_ref(git: Path, ref: str) -> str | None:
    """Commit id of ``ref`` (``refs/heads/main``) from loose refs, else ``packed-refs`` (in a linked
    worktree, those of the main repository)."""
    for d in dict.fromkeys((git, _common_dir(git))):
        loose = d / ref
        if loose.is_file():
            return loose.read_text().strip() or None
    packed = _common_dir(git) / "packed-refs"
    if packed.is_file():
        for line in packed.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[1] == ref:
                return parts[0]
    return None


def git_commit(root: Path = _REPO_ROOT) -> str | None:
    """The commit checked out at ``root`` (40 hex digits), or None when it is no git checkout."""
    git = _git_dir(root)
    if git is None or not (git / "HEAD").is_file():
        return None
    head = (git / "HEAD").read_text().strip()
    if head.startswith("ref:"):
        return _resolve_ref(git, head.split(":", 1)[1].strip())
    return head or None


def _index_entries(index: bytes) -> list[tuple[str, int, int, bytes]]:
    """(path, mode, size, blob sha1) of each entry of a version 2 or 3 git index file."""
    if index[:4] != b"DIRC" or struct.unpack(">I", index[4:8])[0] not in (2, 3):
        raise ValueError("unsupported git index")
    count = struct.unpack(">I", index[8:12])[0]
    out, pos = [], 12
    for _ in range(count):
        mode, = struct.unpack(">I", index[pos + 24:pos + 28])
        size, = struct.unpack(">I", index[pos + 36:pos + 40])
        sha = index[pos + 40:pos + 60]
        flags, = struct.unpack(">H", index[pos + 60:pos + 62])
        start = pos + 62 + (2 if flags & 0x4000 else 0)
        end = index.index(b"\0", start)
        out.append((index[start:end].decode("utf-8", "surrogateescape"), mode, size, sha))
        pos += (end - pos + 8) // 8 * 8  # entries are NUL-padded to a multiple of 8 bytes
    return out


def git_dirty(root: Path = _REPO_ROOT, ignore: Sequence[Path] = ()) -> bool | None:
    """True when a tracked file of the checkout at ``root`` differs from its index entry
    (missing, other size, other content); None when the index cannot be read.  Tracked files under a
    folder of ``ignore`` are not looked at (e.g. the report folder a run is writing its tables into)."""
    skip = []
    for d in ignore:
        try:
            rel = Path(d).resolve().relative_to(Path(root).resolve()).as_posix()
        except ValueError:
            continue  # outside the checkout: nothing of it is tracked
        skip.append("" if rel == "." else rel + "/")
    git = _git_dir(root)
    if git is None or not (git / "index").is_file():
        return None
    try:
        entries = _index_entries((git / "index").read_bytes())
    except (ValueError, struct.error, IndexError):
        return None
    for path, mode, size, sha in entries:
        kind = mode >> 12
        if kind == 0o16:  # a submodule (gitlink): its own checkout
            continue
        if any(path.startswith(p) for p in skip):
            continue
        f = root / path
        try:
            body = f.readlink().as_posix().encode() if kind == 0o12 else f.read_bytes()
        except OSError:
            return True
        if kind != 0o12 and len(body) & 0xFFFFFFFF != size:
            return True
        if hashlib.sha1(b"blob %d\0" % len(body) + body).digest() != sha:
            return True
    return False


# ------------------------------------------------------------------ provenance


def file_sha256(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


#: Config keys added after policies were recorded, with the value that keeps the behaviour those policies
#: were trained and judged with: at that value a key is left out of :func:`config_values_sha256`, so adding
#: it is no drift (``(file, dotted key)`` → value).
ADDED_KEYS_NEUTRAL: dict[tuple[str, str], Any] = {
    ("robot.toml", "grasp_judge.finger_stall"): "push",
}


#: Keys that only change how the physics judge simulates a closed grasp (``(file, dotted key)`` → the
#: values they take): not the observation, the action, the kinematic env or the rewards of kinematic
#: training.  A record that differs from the current file in these alone is :func:`judge_drift`, not
#: :func:`config_drift`.
JUDGE_ONLY_KEYS: dict[tuple[str, str], tuple[Any, ...]] = {
    ("robot.toml", "grasp_judge.finger_stall"): ("push", "hold"),
}


def _set_key(values: dict, key: str, value: Any) -> dict:
    """``values`` (nested dicts) with dotted ``key`` set to ``value``, copied along the path."""
    *parents, leaf = key.split(".")
    out = dict(values)
    table = out
    for k in parents:
        table[k] = dict(table.get(k) or {})
        table = table[k]
    table[leaf] = value
    return out


def _drop_neutral_added_keys(name: str, values: dict) -> dict:
    for (file, key), neutral in ADDED_KEYS_NEUTRAL.items():
        if file != name:
            continue
        *parents, leaf = key.split(".")
        table = values
        for k in parents:
            table = table.get(k) if isinstance(table, dict) else None
        if isinstance(table, dict) and leaf in table and table[leaf] == neutral:
            del table[leaf]
    return values


def _loaded_values(name: str, path: Path) -> dict | None:
    """The validated values config file ``path`` loads to as nested dicts, defaults filled in (``env.toml``
    → ``EnvConfig``, ``robot.toml`` → ``RobotConfig``, ``curriculum_X.toml`` → ``Curriculum``); None for a
    file that does not load (or a config this module does not know)."""
    from karl.errors import KarlError

    path = Path(path)
    try:
        if name == "env.toml":
            from karl.task.config import load_env_config

            obj: Any = load_env_config.__wrapped__(path)
        elif name == "robot.toml":
            from karl.sim.config import load_robot_config

            obj = load_robot_config.__wrapped__(path)
        elif name.startswith("curriculum_") and name.endswith(".toml"):
            from karl.control.curriculum import load_curriculum

            obj = load_curriculum(name[len("curriculum_"):-len(".toml")], path)
        else:
            return None
    except (KarlError, OSError, ValueError):
        return None
    return dataclasses.asdict(obj)


def config_values_sha256(name: str, path: Path, set_keys: Mapping[str, Any] | None = None) -> str | None:
    """SHA-256 (hex) of the validated values a config file loads to (:func:`_loaded_values`), as
    canonical JSON, without the keys of :data:`ADDED_KEYS_NEUTRAL` at their neutral values; None for a file
    that does not load (or a config this function does not know).  ``set_keys`` (dotted key → value)
    replaces loaded values before hashing (what the file would hash to with those values)."""
    values = _loaded_values(name, path)
    if values is None:
        return None
    for key, value in (set_keys or {}).items():
        values = _set_key(values, key, value)
    values = _drop_neutral_added_keys(name, values)
    from karl.jsonio import _default, _strict

    text = json.dumps(_strict(values), sort_keys=True, separators=(",", ":"), default=_default)
    return hashlib.sha256(text.encode()).hexdigest()


def config_at_commit(name: str, commit: str, root: Path = _REPO_ROOT) -> bytes | None:
    """The bytes of built-in config ``name`` at git ``commit`` of the checkout at ``root`` (``git show``),
    or None when there is no git, no such commit or no such file."""
    from karl.config.schema import CONFIG_DIR

    try:
        rel = (CONFIG_DIR / name).relative_to(root).as_posix()
        out = subprocess.run(["git", "-C", str(root), "show", f"{commit}:{rel}"], capture_output=True, timeout=30)
    except (ValueError, OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def recorded_config_values(prov: Mapping[str, Any], root: Path = _REPO_ROOT) -> dict[str, str | None]:
    """``config_values`` for a provenance record that has only the files' byte hashes: each file's
    values hash from the exact bytes it was trained with, found as the current file or the file at
    the record's git commit when their SHA-256 equals the recorded one (None where neither does)."""
    from karl.config.schema import CONFIG_DIR

    out: dict[str, str | None] = {}
    for name, sha in (prov.get("configs") or {}).items():
        out[name] = None
        if sha is None:
            continue
        current = CONFIG_DIR / name
        if current.is_file() and file_sha256(current) == sha:
            out[name] = config_values_sha256(name, current)
            continue
        body = config_at_commit(name, prov["git_commit"], root) if prov.get("git_commit") else None
        if body is None or hashlib.sha256(body).hexdigest() != sha:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            f = Path(tmp) / name
            f.write_bytes(body)
            out[name] = config_values_sha256(name, f)
    return out


def config_files(curriculum: str) -> dict[str, Path]:
    """The config files a policy of ``curriculum`` is trained with: its curriculum file (and the
    base curriculum of a variant), ``env.toml`` and ``robot.toml``; file name → path."""
    from karl.config.schema import builtin_path

    out: dict[str, Path] = {}
    cur = builtin_path(f"curriculum_{curriculum}")
    if cur.is_file():
        out[cur.name] = cur
        base = tomllib.loads(cur.read_text()).get("base")
        if isinstance(base, str) and builtin_path(f"curriculum_{base}").is_file():
            out[builtin_path(f"curriculum_{base}").name] = builtin_path(f"curriculum_{base}")
    for name in CONFIG_NAMES:
        out[builtin_path(name).name] = builtin_path(name)
    return out


def obs_terms(layout: int) -> list[list[Any]]:
    """[[name, width], ...] of observation layout ``layout`` as this karl defines it."""
    from karl.task.observation import OBS_TERMS, OBS_TERMS_V2

    terms = {1: OBS_TERMS, 2: OBS_TERMS + OBS_TERMS_V2}.get(int(layout))
    if terms is None:
        raise ValueError(f"unknown observation layout {layout}")
    return [[n, int(w)] for n, w in terms]


def library_versions() -> dict[str, str | None]:
    """Versions of karl, torch, stable-baselines3, MuJoCo, numpy and Python."""
    out: dict[str, str | None] = {}
    for name in _LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    return out


def collect_provenance(curriculum: str, obs_layout: int, *, recorded_at: str = "train",
                       root: Path = _REPO_ROOT, with_configs: bool = True) -> dict[str, Any]:
    """The provenance record of a policy trained (or shipped) now from the checkout at ``root``.

    Args:
        curriculum: curriculum name (its config files are hashed).
        obs_layout: observation layout the policy reads.
        recorded_at: ``train``, ``ship`` or ``resave`` (see the module docstring).
        with_configs: hash the config files; False records None for each (the configs the
            policy was trained with are unknown, as for a file re-saved long after training).
    """
    if recorded_at not in RECORDED_AT:
        raise ValueError(f"recorded_at must be one of {RECORDED_AT}")
    files = config_files(curriculum)
    return {
        "version": PROVENANCE_VERSION,
        "recorded_at": recorded_at,
        "git_commit": git_commit(root),
        "git_dirty": git_dirty(root),
        "obs_layout": int(obs_layout),
        "obs_terms": obs_terms(obs_layout),
        "configs": {name: file_sha256(p) if with_configs else None for name, p in files.items()},
        "config_values": {name: config_values_sha256(name, p) if with_configs else None for name, p in files.items()},
        "libraries": library_versions(),
    }


def check_provenance(prov: Any, obs_layout: int) -> str | None:
    """Why ``prov`` (a policy's provenance) is unusable for a file with ``obs_layout``, or None.

    Refused: a record that is not a table, an observation layout other than the file's, or
    a layout whose terms this karl defines differently.
    """
    if not isinstance(prov, Mapping):
        return "meta.provenance is not a table"
    for key in ("obs_layout", "obs_terms"):
        if key not in prov:
            return f"meta.provenance has no field {key!r}"
    if prov["obs_layout"] != obs_layout:
        return (f"meta.provenance says observation layout {prov['obs_layout']!r} but the weights read "
                f"layout {obs_layout}")
    if [list(t) for t in prov["obs_terms"]] != obs_terms(obs_layout):
        return (f"observation layout {obs_layout} was {prov['obs_terms']!r} when trained; this karl reads it "
                f"as {obs_terms(obs_layout)}")
    return None


def drift_report(prov: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """(:func:`config_drift`, :func:`judge_drift`) of ``prov``, each config file loaded once."""
    from itertools import product

    from karl.config.schema import CONFIG_DIR

    values = prov.get("config_values") or {}
    changed: list[str] = []
    judge: list[str] = []
    for name, sha in (prov.get("configs") or {}).items():
        path = CONFIG_DIR / name
        if sha is None or not path.is_file() or file_sha256(path) == sha:
            continue
        recorded = values.get(name)
        if recorded is not None and config_values_sha256(name, path) == recorded:
            continue
        keys = [(k, choices) for (f, k), choices in JUDGE_ONLY_KEYS.items() if f == name]
        hit = None
        if recorded is not None and keys:
            for combo in product(*(choices for _, choices in keys)):  # the recorded judge keys' values
                trial = {k: v for (k, _), v in zip(keys, combo)}
                if config_values_sha256(name, path, trial) == recorded:
                    hit = trial
                    break
        if hit is None:
            changed.append(name)
            continue
        now = _loaded_values(name, path) or {}
        for key, was in hit.items():
            cur: Any = now
            for part in key.split("."):
                cur = cur.get(part) if isinstance(cur, dict) else None
            if cur != was:
                judge.append(f"{name}: {key} = {was!r} when trained, {cur!r} here")
    return changed, judge


def config_drift(prov: Mapping[str, Any]) -> list[str]:
    """Config files whose SHA-256 differs from the one recorded in ``prov`` and whose validated values
    are not the recorded ``config_values`` either, not even with other values of
    :data:`JUDGE_ONLY_KEYS` (unknown hashes and files no longer present are skipped)."""
    return drift_report(prov)[0]


def judge_drift(prov: Mapping[str, Any]) -> list[str]:
    """``"robot.toml: grasp_judge.finger_stall = 'push' when trained, 'hold' here"`` for each :data:`JUDGE_ONLY_KEYS`
    key whose value alone makes a config file differ from the one ``prov`` records: the policy runs as
    trained; a physics-judged grasp is simulated with other physics than its physics-judged tail saw."""
    return drift_report(prov)[1]
