"""Policy files: plain tensors, no pickled objects.

A karl policy file (``.pt``) is a dict of tensors and plain values written with
``torch.save`` and read with ``torch.load(weights_only=True)``, so a downloaded file cannot
run code.  Keys: ``format`` (``"karl-policy-v1"``), ``net_arch``, ``obs_dim``, ``act_dim``,
``policy_state`` (the SB3 ``ActorCriticPolicy`` state dict), ``obs_mean``/``obs_var``/
``clip_obs``/``epsilon`` (VecNormalize statistics), ``meta`` (JSON-like: curriculum, stage,
seed, steps, timings).  Checkpoints for ``--resume`` add ``optimizer_state``,
``num_timesteps``, ``ret_mean``/``ret_var``/``ret_count``, ``obs_count``.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from karl.errors import KarlError
from karl.task.observation import OBS_LAYOUT, obs_dim

FORMAT = "karl-policy-v1"
ACT_DIM = 7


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
    """Write atomically (temp file + rename): a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"format": FORMAT, **data}, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_policy_file(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"policy file not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure here means a bad file
        raise PolicyFileError(f"{path} is not a readable karl policy file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise PolicyFileError(f"{path} is not a karl policy file (format {FORMAT!r} expected)")
    known = {obs_dim(k): k for k in (1, 2)}
    if data.get("obs_dim") not in known or data.get("act_dim") != ACT_DIM:
        raise PolicyFileError(
            f"{path} was trained for obs {data.get('obs_dim')}/act {data.get('act_dim')}; "
            f"this karl knows obs {sorted(known)} (layouts 1, 2)/act {ACT_DIM}"
        )
    return data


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
        data = read_policy_file(Path(path))
        layout = layout_of(int(data["obs_dim"]))
        net = build_policy_net(tuple(data["net_arch"]), float(data.get("log_std_init", 0.0)), layout)
        try:
            net.load_state_dict(data["policy_state"])
        except (RuntimeError, KeyError) as e:
            raise PolicyFileError(f"{path}: weights do not fit the network ({e})") from None
        net.eval()
        return cls(
            net, np.asarray(data["obs_mean"], np.float64), np.asarray(data["obs_var"], np.float64),
            float(data["clip_obs"]), float(data["epsilon"]), dict(data.get("meta", {})),
        )

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        z = (obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions (N, 7) in [−1, 1] for raw observations (N, obs_dim)."""
        with torch.no_grad():
            x = torch.as_tensor(self.normalize(np.atleast_2d(obs)))
            a = self.net._predict(x, deterministic=True).numpy()
        return np.clip(a, -1.0, 1.0)
