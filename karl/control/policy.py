"""Policy files: plain tensors, no pickled objects, a checksum of the weights, provenance.

A karl policy file (``.pt``) is a dict of tensors and plain values written with
``torch.save`` and read with ``torch.load(weights_only=True)``, so a downloaded file cannot
run code.  Keys: ``format`` (``"karl-policy-v1"``), ``net_arch``, ``obs_dim``, ``act_dim``,
``policy_state`` (the SB3 ``ActorCriticPolicy`` state dict), ``obs_mean``/``obs_var``/
``clip_obs``/``epsilon`` (VecNormalize statistics), ``weights_sha256``
(:func:`karl.control.provenance.weights_checksum`, added by :func:`save_policy_file`),
``meta`` (JSON-like: ``curriculum``, ``stage``, seed, steps, timings and ``provenance``, see
:mod:`karl.control.provenance`).  Checkpoints for ``--resume`` add ``optimizer_state``,
``num_timesteps``, ``ret_mean``/``ret_var``/``ret_count``, ``obs_count``.

:func:`read_policy_file` refuses, each in one line naming the reason: a missing field, a
mismatching checksum (the bytes changed since the file was written), non-finite or absurdly
large weights, an unknown observation/action size and a provenance whose observation layout
this karl reads differently.  A file written before checksums existed loads with a one-line
warning; :func:`resave_policy_file` adds the checksum.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from karl.control.provenance import (
    check_provenance,
    collect_provenance,
    drift_report,
    recorded_config_values,
    weights_checksum,
)
from karl.errors import KarlError
from karl.task.observation import OBS_LAYOUT, obs_dim

log = logging.getLogger(__name__)

FORMAT = "karl-policy-v1"
ACT_DIM = 7
#: Fields every policy file has; ``meta`` must name the curriculum and stage it was trained on.
REQUIRED_FIELDS = ("net_arch", "obs_dim", "act_dim", "policy_state", "obs_mean", "obs_var", "clip_obs", "epsilon",
                   "meta")
REQUIRED_META = ("curriculum", "stage")
#: Largest |value| accepted in a policy's weights and observation statistics (trained values stay far below).
MAX_ABS_WEIGHT = 1e6
CHECKSUM_KEY = "weights_sha256"


class PolicyFileError(KarlError):
    """A policy file is missing, corrupt or does not match this observation/action layout."""


def layout_of(dim: int) -> int:
    """Observation layout (:mod:`karl.task.observation`) with ``dim`` values."""
    for layout in (1, 2):
        if obs_dim(layout) == dim:
            return layout
    raise ValueError(f"no observation layout has {dim} values")


def build_policy_net(net_arch: tuple[int, ...], log_std_init: float = 0.0, layout: int = OBS_LAYOUT):
    """The SB3 ``ActorCriticPolicy`` used by karl (ELU MLP, separate pi/vf heads)."""
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    obs_space = spaces.Box(-np.inf, np.inf, (obs_dim(layout),), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
    return ActorCriticPolicy(
        obs_space, act_space, lambda _: 0.0,
        net_arch=dict(pi=list(net_arch), vf=list(net_arch)), activation_fn=nn.ELU, log_std_init=log_std_init,
    )


def save_policy_file(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` with its ``format`` and weights checksum, atomically (temp file + rename):
    a crash never leaves half a file.  The file gets the usual mode (0666 less the umask)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {**data, "format": FORMAT}
    payload[CHECKSUM_KEY] = weights_checksum(payload)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
    try:
        with open(tmp, "xb") as f:  # "x": created with 0666 & ~umask (mkstemp would make it 0600)
            torch.save(payload, f)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _check_fields(path: Path, data: Mapping[str, Any]) -> None:
    missing = [k for k in REQUIRED_FIELDS if k not in data]
    if missing:
        raise PolicyFileError(f"{path}: field {missing[0]!r} is missing (a karl policy file has "
                              f"{', '.join(REQUIRED_FIELDS)})")
    arch = data["net_arch"]
    if not isinstance(arch, (list, tuple)) or not arch or not all(isinstance(w, int) and w > 0 for w in arch):
        raise PolicyFileError(f"{path}: field 'net_arch' must be a list of positive layer widths (got {arch!r})")
    if not isinstance(data["policy_state"], Mapping) or not data["policy_state"]:
        raise PolicyFileError(f"{path}: field 'policy_state' must be a non-empty table of tensors")
    meta = data["meta"]
    if not isinstance(meta, Mapping):
        raise PolicyFileError(f"{path}: field 'meta' must be a table")
    for k in REQUIRED_META:
        if k not in meta:
            raise PolicyFileError(f"{path}: field 'meta.{k}' is missing (the curriculum and stage it was trained on)")


def _check_values(path: Path, data: Mapping[str, Any]) -> None:
    """Every weight finite and below :data:`MAX_ABS_WEIGHT`; the observation variance ≥ 0."""
    arrays = {f"policy_state.{k}": v for k, v in data["policy_state"].items()}
    arrays.update(obs_mean=data["obs_mean"], obs_var=data["obs_var"])
    for name, v in arrays.items():
        try:
            a = np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v, np.float64)
        except (TypeError, ValueError):
            raise PolicyFileError(f"{path}: {name} is not numeric") from None
        if not np.all(np.isfinite(a)):
            raise PolicyFileError(f"{path}: {name} holds non-finite values (NaN or infinity): "
                                  "training diverged or the file is corrupt")
        if a.size and np.abs(a).max() > MAX_ABS_WEIGHT:
            raise PolicyFileError(f"{path}: {name} holds values up to {np.abs(a).max():.3g} (> {MAX_ABS_WEIGHT:g}): "
                                  "the file is corrupt")
    if np.any(np.asarray(data["obs_var"], np.float64) < 0):
        raise PolicyFileError(f"{path}: obs_var holds negative variances: the file is corrupt")
    for k in ("clip_obs", "epsilon"):
        v = data[k]
        if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            raise PolicyFileError(f"{path}: field {k!r} must be a positive number (got {v!r})")


def read_policy_file(path: Path) -> dict[str, Any]:
    """Read and validate a policy file (or checkpoint); see the module docstring for what is refused.

    Raises:
        PolicyFileError: with a one-line reason.
    """
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"policy file not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure here means a bad file
        raise PolicyFileError(f"{path} is not a readable karl policy file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise PolicyFileError(f"{path} is not a karl policy file (format {FORMAT!r} expected)")
    _check_fields(path, data)
    known = {obs_dim(k): k for k in (1, 2)}
    if data.get("obs_dim") not in known or data.get("act_dim") != ACT_DIM:
        raise PolicyFileError(
            f"{path} was trained for obs {data.get('obs_dim')}/act {data.get('act_dim')}; "
            f"this karl knows obs {sorted(known)} (layouts 1, 2)/act {ACT_DIM}"
        )
    _check_values(path, data)
    stored = data.get(CHECKSUM_KEY)
    if stored is None:
        log.warning("%s has no weights checksum (written before karl stored one); it cannot be checked for "
                    "corruption: re-save it with `python -m karl.control.policy --resave %s`", path, path)
    elif stored != weights_checksum(data):
        raise PolicyFileError(f"{path}: the weights do not match their stored checksum: the file is corrupt "
                              "(or was edited); re-train or restore it")
    prov = data["meta"].get("provenance")
    if prov is not None:
        why = check_provenance(prov, known[data["obs_dim"]])
        if why is not None:
            raise PolicyFileError(f"{path}: {why}")
    return data


def resave_policy_file(path: Path, dest: Path | None = None, *, recorded_at: str = "resave",
                       with_configs: bool = False) -> Path:
    """Re-write a policy file through :func:`save_policy_file` (adding the weights checksum), and a
    provenance record when it has none (``recorded_at``; configs hashed only with ``with_configs``,
    since the configs of an old training run are unknown).  A record with the config files' byte hashes
    but no ``config_values`` gets them from the exact files it names
    (:func:`~karl.control.provenance.recorded_config_values`).  Weights are unchanged.  Returns ``dest``."""
    data = read_policy_file(path)
    meta = dict(data["meta"])
    if "provenance" not in meta:
        meta["provenance"] = collect_provenance(str(meta["curriculum"]), layout_of(int(data["obs_dim"])),
                                                recorded_at=recorded_at, with_configs=with_configs)
    elif "config_values" not in meta["provenance"] and meta["provenance"].get("configs"):
        meta["provenance"] = {**meta["provenance"], "config_values": recorded_config_values(meta["provenance"])}
    data["meta"] = meta
    dest = Path(dest) if dest is not None else Path(path)
    save_policy_file(dest, {k: v for k, v in data.items() if k not in ("format", CHECKSUM_KEY)})
    return dest


#: torch intra-op threads for :meth:`KarlPolicy.act`.  One: the matrix products split differently with
#: the thread count, so the same observations gave actions differing in their last bits between 1 and 2
#: threads (5 of 30 random batches of 1–500 rows, this machine), and a deterministic evaluation would
#: change with the machine's core count; one thread also keeps the small MLP from contending with the
#: env's collision worker for the cores (2 threads under load: 8–13 ms per 128-row forward pass, 1: 1.4 ms).
INFERENCE_THREADS = 1


@dataclass
class KarlPolicy:
    """A loaded policy: normalises observations and returns deterministic actions."""

    net: Any
    obs_mean: np.ndarray
    obs_var: np.ndarray
    clip_obs: float
    epsilon: float
    meta: dict[str, Any]

    @property
    def obs_layout(self) -> int:
        """The observation layout this policy reads (1: 49 values, 2: 51)."""
        return layout_of(self.obs_mean.shape[0])

    @classmethod
    def load(cls, path: str | Path) -> "KarlPolicy":
        """Load and validate a policy file; warns (one line) when the config files it was trained
        with have changed since.

        Raises:
            PolicyFileError: see :func:`read_policy_file`.
        """
        data = read_policy_file(Path(path))
        prov = data["meta"].get("provenance")
        changed, judged = drift_report(prov) if isinstance(prov, Mapping) else ([], [])
        if changed:
            log.warning("%s was trained with other versions of %s; its behaviour here may differ from its "
                        "training", path, ", ".join(changed))
        if judged:  # the policy runs as trained; only the physics judge's grasp simulation differs
            log.info("%s: the physics judge differs from its physics-judged training tail (%s)", path,
                     "; ".join(judged))
        layout = layout_of(int(data["obs_dim"]))
        net = build_policy_net(tuple(data["net_arch"]), float(data.get("log_std_init", 0.0)), layout)
        try:
            net.load_state_dict(data["policy_state"])
        except (RuntimeError, KeyError) as e:
            raise PolicyFileError(f"{path}: weights do not fit the network ({e})") from None
        net.eval()
        return cls(
            net, np.asarray(data["obs_mean"], np.float64), np.asarray(data["obs_var"], np.float64),
            float(data["clip_obs"]), float(data["epsilon"]), dict(data["meta"]),
        )

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        z = (obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions (N, 7) in [−1, 1] for raw observations (N, obs_dim).

        Runs on :data:`INFERENCE_THREADS` torch thread(s): the first call sets torch's intra-op thread
        count process-wide (``torch.set_num_threads``; restoring it after every call costs more than
        the forward pass), so the actions, and every evaluation built on them, do not depend on the
        host's core count."""
        if torch.get_num_threads() != INFERENCE_THREADS:
            torch.set_num_threads(INFERENCE_THREADS)
        with torch.no_grad():
            x = torch.as_tensor(self.normalize(np.atleast_2d(obs)))
            a = self.net._predict(x, deterministic=True).numpy()
        return np.clip(a, -1.0, 1.0)


def main(argv: list[str] | None = None) -> int:
    """``python -m karl.control.policy --resave FILE...``: add the weights checksum to older files."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m karl.control.policy", description=main.__doc__)
    parser.add_argument("--resave", nargs="+", type=Path, required=True, metavar="FILE",
                        help="policy files to re-write in place with a checksum (weights unchanged)")
    args = parser.parse_args(argv)
    for p in args.resave:
        resave_policy_file(p)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
