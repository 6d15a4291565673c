"""``karl run``: one simulated episode of the full pipeline, with a video and a summary."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.pipeline.run import run_episode
from karl_cli.common import console, handle_errors, print_json


@handle_errors
def run_command(
    robot: Annotated[str, typer.Option(help="Robot backend (sim UR5e).")] = "ur5e",
    object_name: Annotated[str, typer.Option("--object", help='Target or request, e.g. "coffee cup" or "grab that milk carton".')] = "soda can",
    perception: Annotated[str, typer.Option(help="rendered (wrist-camera depth + ICP) or oracle.")] = "rendered",
    controller: Annotated[str, typer.Option(help="auto (policy if shipped), policy or pbvs.")] = "auto",
    policy: Annotated[Path | None, typer.Option(help="Policy file (default: shipped KARL policy).")] = None,
    motion: Annotated[str, typer.Option(help="Object motion pattern.")] = "linear",
    scene: Annotated[str, typer.Option(help="simple or complex (shelf + wall).")] = "simple",
    workspace: Annotated[str, typer.Option(help="W_EARL, W_A, W_B or W_KARL.")] = "W_EARL",
    seed: Annotated[int, typer.Option(help="Random seed (≥ 0).")] = 0,
    limit_profile: Annotated[str, typer.Option(help="Arm motion limits: cell_safe (TCP ≤ 0.25 m/s, the default) or "
                                                    "ur5e_rated.")] = "cell_safe",
    judge: Annotated[str, typer.Option(help="Grasp judge: physics (default) or kinematic.")] = "physics",
    recovery_view: Annotated[bool, typer.Option(help="While the object is lost, steer towards KARL's recovery view "
                                                     "(the grasp backed off by the EKF's uncertainty).")] = False,
    out: Annotated[Path, typer.Option(help="Output folder for rollout.mp4 and summary.json.")] = Path("out/run"),
    video: Annotated[bool, typer.Option(help="Render and write a video.")] = True,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Track and grasp a moving object in simulation."""
    from karl.errors import KarlError

    if seed < 0:
        raise KarlError(f"--seed must be ≥ 0 (got {seed})")
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("rollout", total=None)
        summary = run_episode(
            object_name, robot=robot, perception=perception, controller=controller, policy_path=policy, motion=motion, scene=scene,
            workspace=workspace, seed=seed, out=out, video=video, limit_profile=limit_profile, judge=judge,
            recovery_view=recovery_view,
            on_step=lambda k, n: prog.update(task, completed=k, total=n),
        )
    if json_out:
        print_json(summary)
    else:
        console.print(
            f"{summary['object']}: [bold]{summary['outcome']}[/] after {summary['episode_time_s']:.1f} s "
            f"({summary['controller']}, peak TCP {summary['peak_tcp_speed_m_s']:.2f} m/s, "
            f"{summary['closures']} closure(s)), summary in {out / 'summary.json'}"
        )
