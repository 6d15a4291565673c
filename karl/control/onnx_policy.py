"""Run an exported policy (:mod:`karl.control.onnx_export`) with onnxruntime: no torch, no SB3.

This module imports numpy and onnxruntime only, so a robot computer can run::

    from karl.control.onnx_policy import OnnxPolicy
    pol = OnnxPolicy.load("karl.onnx")
    action = pol.act(obs)          # (N, 7) in [-1, 1] for raw observations (N, obs_dim) float32
    pol.metadata["karl.control_hz"], pol.metadata["karl.obs_terms"]

(or the same with ``onnxruntime.InferenceSession`` directly: input ``obs``, output ``action``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import KarlError


class OnnxPolicyError(KarlError):
    """An ONNX policy file is missing, unreadable or not a karl export."""


@dataclass
class OnnxPolicy:
    """An exported policy in an onnxruntime session (CPU)."""

    session: Any
    metadata: dict[str, str]

    @property
    def obs_dim(self) -> int:
        return int(self.metadata["karl.obs_dim"])

    @classmethod
    def load(cls, path: str | Path) -> "OnnxPolicy":
        """Open ``path``; a file that is not a karl export (no ``karl.format`` metadata) is an error."""
        try:
            import onnxruntime as ort
        except ImportError:
            raise OnnxPolicyError("running an ONNX policy needs onnxruntime: pip install 'karl[onnx]'") from None
        from karl.control.onnx_export import METADATA_FORMAT

        path = Path(path)
        if not path.is_file():
            raise OnnxPolicyError(f"ONNX policy not found: {path}")
        try:
            sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise OnnxPolicyError(f"{path} is not a readable ONNX model ({type(e).__name__}: {e})") from None
        meta = dict(sess.get_modelmeta().custom_metadata_map)
        if meta.get("karl.format") != METADATA_FORMAT:
            raise OnnxPolicyError(f"{path} is not a karl policy export (karl.format {METADATA_FORMAT!r} expected)")
        return cls(sess, meta)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions (N, 7) in [−1, 1] for raw observations (N, obs_dim) or (obs_dim,)."""
        x = np.ascontiguousarray(np.atleast_2d(obs), np.float32)
        if x.shape[1] != self.obs_dim:
            raise OnnxPolicyError(f"observations have {x.shape[1]} values; this policy reads {self.obs_dim}")
        return self.session.run(["action"], {"obs": x})[0]
