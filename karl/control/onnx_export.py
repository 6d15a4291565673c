"""``karl export POLICY --onnx OUT.onnx``: a karl policy as one ONNX graph, normalisation included.

The graph maps raw observations to the deterministic actions :meth:`KarlPolicy.act` gives:

1. ``obs`` (batch, obs_dim) float32 → float64; ``z = clip((obs − mean) / sqrt(var + ε), ±clip_obs)``
   with the VecNormalize statistics of the policy file, in float64 as in :meth:`KarlPolicy.normalize`;
2. ``z`` → float32 → the actor MLP (``Gemm`` + activation per hidden layer, as in SB3's
   ``mlp_extractor.policy_net``) → ``action_net`` (the Gaussian's mean: the deterministic action);
3. ``action`` (batch, 7) = the mean clipped to [−1, 1]: six joint-speed commands (× the limit
   profile's joint speed, rad/s) and the gripper command (closes above the env's ``close_threshold``).

The graph is written node by node with ``onnx.helper`` from the weights (no tracing, so no
exporter version matters); opset :data:`OPSET`, IR version :data:`IR_VERSION`.  Metadata
(``metadata_props``, strings, JSON where structured) carries :data:`METADATA_FORMAT`, karl's
version, the source file and its weights checksum, the observation layout and its terms, the
action's meaning, the control rate and motion-limit profile of the policy's training stage, and
the policy's own metadata.  :class:`karl.control.onnx_policy.OnnxPolicy` runs the file with
onnxruntime alone.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import KarlError

#: ``karl.format`` of the metadata.
METADATA_FORMAT = "karl-policy-onnx-v1"
OPSET = 17
IR_VERSION = 8
#: Observations drawn to check a fresh export against torch (``mean + std · N(0, 1)``).
CHECK_SAMPLES = 256


class OnnxExportError(KarlError):
    """The policy cannot be exported (missing ``onnx`` package, unsupported layer, bad output path)."""


def export_onnx(policy: str | Path, out: str | Path, *, check: bool = True) -> dict[str, Any]:
    """Write policy file ``policy`` as ONNX to ``out`` (module docstring); returns a summary.

    With ``check`` (and onnxruntime installed) the written file is run on :data:`CHECK_SAMPLES`
    observations around the policy's normalisation statistics and compared with torch: the summary
    holds ``max_abs_diff`` (of actions in [−1, 1]).
    """
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise OnnxExportError("ONNX export needs the onnx package: pip install 'karl[onnx]'") from None
    from karl.control.policy import CHECKSUM_KEY, KarlPolicy, read_policy_file
    from karl.control.provenance import file_sha256

    policy, out = Path(policy), Path(out)
    if out.is_dir():
        raise OnnxExportError(f"--onnx {out} is a directory: give a file name")
    pol = KarlPolicy.load(policy)
    data = read_policy_file(policy)
    dim = int(pol.obs_mean.shape[0])
    nodes, inits = [], []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    std = np.sqrt(pol.obs_var + pol.epsilon)
    nodes += [
        helper.make_node("Cast", ["obs"], ["obs64"], to=TensorProto.DOUBLE),
        helper.make_node("Sub", ["obs64", const("obs_mean", pol.obs_mean.astype(np.float64))], ["centred"]),
        helper.make_node("Div", ["centred", const("obs_std", std.astype(np.float64))], ["scaled"]),
        helper.make_node("Clip", ["scaled", const("clip_lo", np.array(-pol.clip_obs)), const("clip_hi", np.array(pol.clip_obs))],
                         ["z64"]),
        helper.make_node("Cast", ["z64"], ["x0"], to=TensorProto.FLOAT),
    ]
    x = "x0"
    layers = [*pol.net.mlp_extractor.policy_net, pol.net.action_net]
    for i, layer in enumerate(layers):
        x = _layer_nodes(layer, i, x, nodes, const)
    nodes.append(helper.make_node("Clip", [x, const("act_lo", np.array(-1.0, np.float32)),
                                           const("act_hi", np.array(1.0, np.float32))], ["action"]))
    act_dim = int(pol.net.action_net.out_features)
    graph = helper.make_graph(
        nodes, "karl_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", dim])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", act_dim])],
        initializer=inits,
    )
    meta = _metadata(pol, policy, data.get(CHECKSUM_KEY), file_sha256(policy), act_dim)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="karl",
                              producer_version=meta["karl.version"], doc_string=__doc__.split("\n\n")[0])
    model.ir_version = IR_VERSION
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        onnx.save(model, tmp)
        tmp.replace(out)
    except OSError as e:
        raise OnnxExportError(f"cannot write {out}: {e.strerror or e}") from None
    summary: dict[str, Any] = {"policy": str(policy), "onnx": str(out), "bytes": out.stat().st_size,
                               "obs_dim": dim, "act_dim": act_dim, "metadata": meta}
    if check:
        summary.update(_self_check(pol, out))
    return summary


def _layer_nodes(layer, i: int, x: str, nodes: list, const) -> str:
    """ONNX nodes of one torch layer (Linear, or an activation SB3 builds MLPs with); returns the output name."""
    from onnx import helper
    from torch import nn

    y = f"h{i}"
    if isinstance(layer, nn.Linear):
        w = layer.weight.detach().cpu().numpy().astype(np.float32)
        b = layer.bias.detach().cpu().numpy().astype(np.float32)
        nodes.append(helper.make_node("Gemm", [x, const(f"W{i}", w), const(f"b{i}", b)], [y], transB=1))
    elif isinstance(layer, nn.ELU):
        nodes.append(helper.make_node("Elu", [x], [y], alpha=float(layer.alpha)))
    elif isinstance(layer, nn.Tanh):
        nodes.append(helper.make_node("Tanh", [x], [y]))
    elif isinstance(layer, nn.ReLU):
        nodes.append(helper.make_node("Relu", [x], [y]))
    else:
        raise OnnxExportError(f"cannot export a {type(layer).__name__} layer to ONNX (Linear, ELU, Tanh, ReLU only)")
    return y


def _metadata(pol, path: Path, weights_sha256: str | None, file_sha: str, act_dim: int) -> dict[str, str]:
    """The ``metadata_props`` of an exported policy (all strings)."""
    import karl
    from karl.task.observation import OBS_TERMS, OBS_TERMS_V2

    layout = pol.obs_layout
    terms = list(OBS_TERMS) + (list(OBS_TERMS_V2) if layout >= 2 else [])
    trained: dict[str, Any] = {}
    name, stage = pol.meta.get("curriculum"), pol.meta.get("stage")
    if name is not None and stage is not None:
        try:
            from karl.control.curriculum import load_curriculum
            from karl.sim.config import load_robot_config

            cfg = load_curriculum(str(name)).stage(int(stage)).env_config()
            prof = load_robot_config().limits(cfg.limit_profile)
            trained = {"control_hz": cfg.control_hz, "limit_profile": prof.name, "joint_speed_rad_s": list(prof.joint_speed),
                       "tcp_speed_m_s": prof.tcp_speed, "close_threshold": cfg.close_threshold}
        except KarlError:  # a policy of a curriculum this karl no longer has: export without those keys
            trained = {}
    meta = {
        "karl.format": METADATA_FORMAT,
        "karl.version": karl.__version__,
        "karl.source_policy": path.name,
        "karl.source_sha256": file_sha,
        "karl.weights_sha256": weights_sha256 or "",
        "karl.obs_dim": str(int(pol.obs_mean.shape[0])),
        "karl.obs_layout": str(layout),
        "karl.obs_terms": json.dumps([[n, int(w)] for n, w in terms]),
        "karl.act_dim": str(act_dim),
        "karl.action": ("deterministic action in [-1, 1]: 6 joint-speed commands (x joint_speed_rad_s, UR5e joint "
                        "order) and the gripper command (closes above close_threshold)"),
        "karl.normalization": "included: clip((obs - mean) / sqrt(var + eps), -clip_obs, clip_obs), float64",
        "karl.clip_obs": repr(pol.clip_obs),
        "karl.policy_meta": json.dumps(pol.meta, default=str),
    }
    for key, value in trained.items():
        meta[f"karl.{key}"] = json.dumps(value)
    return meta


def _self_check(pol, out: Path) -> dict[str, Any]:
    """Max |onnxruntime − torch| of actions on observations around the normalisation statistics."""
    try:
        from karl.control.onnx_policy import OnnxPolicy
    except ImportError:
        return {"checked": False}
    try:
        onnx_pol = OnnxPolicy.load(out)
    except KarlError:
        return {"checked": False}
    rng = np.random.default_rng(0)
    obs = (pol.obs_mean + np.sqrt(pol.obs_var) * rng.standard_normal((CHECK_SAMPLES, pol.obs_mean.shape[0])))
    obs = obs.astype(np.float32)
    diff = float(np.abs(onnx_pol.act(obs) - pol.act(obs)).max())
    return {"checked": True, "check_samples": CHECK_SAMPLES, "max_abs_diff": diff}
