"""``karl export``: a policy for deployment without the training stack (ONNX)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from karl_cli.common import check_output_file, console, handle_errors, print_json


@handle_errors
def export_command(
    policy: Annotated[str, typer.Argument(help="Policy file (.pt), or a shipped policy's name (karl, earl, ...).")],
    onnx: Annotated[Path, typer.Option("--onnx", help="Write the policy as ONNX here (observation normalisation "
                                                      "and metadata included); needs the onnx extra.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the export summary as JSON.")] = False,
) -> None:
    """Export a policy as one ONNX graph: raw observation in, action in [-1, 1] out; onnxruntime alone runs it."""
    from karl.control.onnx_export import export_onnx

    check_output_file(onnx, "--onnx")
    path = Path(policy)
    if not path.is_file() and path.suffix == "":
        from karl.assets import policy_path

        path = policy_path(policy)  # a shipped name; unknown names fail in one line
    res = export_onnx(path, onnx)
    if json_out:
        print_json(res)
        return
    check = (f"; onnxruntime matches torch to {res['max_abs_diff']:.1e} on {res['check_samples']} observations"
             if res.get("checked") else "")
    console.print(f"{res['onnx']}: {res['bytes'] / 1024:.0f} KiB, obs {res['obs_dim']} → action {res['act_dim']}, "
                  f"from {res['policy']}{check}")
