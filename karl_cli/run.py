"""``karl run``: one simulated episode of the full pipeline, with a video and a summary."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.pipeline.run import run_episode
from karl.objects.registry import REGISTRY_ENV
from karl_cli.common import check_output_dir, check_output_file, check_seed, console, handle_errors, print_json


@handle_errors
def run_command(
    robot: Annotated[str, typer.Option(help="Robot backend (sim UR5e).")] = "ur5e",
    object_name: Annotated[str, typer.Option("--object", help='Target or request, e.g. "coffee cup" or "grab that milk carton".')] = "soda can",
    perception: Annotated[str, typer.Option(help="rendered (wrist-camera depth + ICP) or oracle.")] = "rendered",
    mask: Annotated[str, typer.Option(help="Target mask of the rendered perception: sensor (depth with the table "
                                           "and the robot model removed; the default) or gt (the renderer's "
                                           "segmentation, for comparison).")] = "sensor",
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
    lost_control: Annotated[str, typer.Option(help="Who moves the arm while the object is lost: look_at (the default, "
                                                   "as KARL is evaluated: the wrist camera turned onto the EKF mean "
                                                   "until the pose is back) or policy (the controller alone).")
                            ] = "look_at",
    out: Annotated[Path, typer.Option(help="Output folder for rollout.mp4 and summary.json.")] = Path("out/run"),
    video: Annotated[bool, typer.Option(help="Render and write a video.")] = True,
    rerun: Annotated[Path | None, typer.Option(help="Also log the episode to this Rerun recording (.rrd): scene, "
                                                    "wrist camera, poses, EKF uncertainty, grasp, gripper events; "
                                                    "needs karl[rerun].")] = None,
    registry: Annotated[Path | None, typer.Option("--registry", envvar=REGISTRY_ENV,
                                                  help="User object registry folder.")] = None,
    trajectory: Annotated[Path | None, typer.Option(help="Object trajectory file (CSV with columns t,x,y,z,qw,qx,qy,qz: "
                                                         "s, m, unit wxyz; world frame, robot base at the origin) "
                                                         "instead of --motion.")] = None,
    viewer: Annotated[bool, typer.Option("--viewer", help="Show the episode in MuJoCo's passive viewer (needs a "
                                                          "display).")] = False,
    backend: Annotated[str | None, typer.Option(help="Run the live control loop through the robot and camera "
                                                     "protocols and the safety layer instead of the simulated episode: "
                                                     "sim (MuJoCo) or rtde (a UR5e, needs karl[real] and --host).")] = None,
    host: Annotated[str | None, typer.Option(help="UR controller's IP address (--backend rtde).")] = None,
    camera: Annotated[str | None, typer.Option(help="Live camera: sim or realsense (L515 / D4xx, needs karl[real]); "
                                                    "default: sim with --backend sim, else realsense.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Live loop: read the robot and camera, run perception, "
                                                            "EKF and policy, log the commands it would send; never "
                                                            "moves the arm.")] = False,
    record: Annotated[Path | None, typer.Option(help="Live loop: record the session (frames, joint states, commands, "
                                                     "configs) to this file (.npz; see docs/session-format.md).")] = None,
    max_time: Annotated[float, typer.Option(help="Live loop: session length limit, s.")] = 35.0,
    safety_config: Annotated[Path | None, typer.Option(help="Live loop: safety config (default: "
                                                            "karl/config/safety.toml).")] = None,
    camera_config: Annotated[Path | None, typer.Option(help="Live loop: camera config with the [hand_eye] mount "
                                                            "(default: karl/config/camera.toml).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Track and grasp a moving object in simulation (or, with --backend, through the robot protocols)."""
    check_seed(seed)  # every input is checked before the episode is simulated
    if backend is not None or record is not None or dry_run:  # the live loop (karl.robot)
        from karl_cli.robot import run_live_command

        run_live_command(
            request=object_name, backend=backend or "sim", camera=camera, host=host, dry_run=dry_run, record=record,
            controller=controller, policy=policy, motion=motion, scene=scene, workspace=workspace, seed=seed,
            max_time=max_time, limit_profile=limit_profile, safety_config=safety_config, camera_config=camera_config,
            json_out=json_out, mask=mask,
        )
        return
    check_output_dir(out)
    if rerun is not None:
        check_output_file(rerun, "--rerun")
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("rollout", total=None)
        summary = run_episode(
            object_name, robot=robot, perception=perception, mask=mask, controller=controller, policy_path=policy, motion=motion, scene=scene,
            workspace=workspace, seed=seed, out=out, video=video, limit_profile=limit_profile, judge=judge,
            recovery_view=recovery_view, lost_control=lost_control, rerun=rerun, registry=registry, trajectory=trajectory, viewer=viewer,
            on_step=lambda k, n: prog.update(task, completed=k, total=n),
        )
    if json_out:
        print_json(summary)
    else:
        console.print(
            f"{summary['object']}: [bold]{summary['outcome']}[/] after {summary['episode_time_s']:.1f} s "
            f"({summary['controller']}, peak TCP {summary['peak_tcp_speed_m_s']:.2f} m/s, "
            f"{summary['closures']} closure(s)), summary in {out / 'summary.json'}"
            + (f", recording in {summary['rerun']}" if summary.get("rerun") else "")
        )
