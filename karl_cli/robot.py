"""Robot-facing commands: ``karl run --backend …`` (the live loop), ``karl replay``,
``karl calibrate hand-eye``."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.errors import KarlError
from karl_cli.common import check_output_file, console, handle_errors, print_json

ROBOT_BACKENDS = ("sim", "rtde")
CAMERAS = ("sim", "realsense")


def run_live_command(
    *,
    request: str,
    backend: str,
    camera: str | None,
    host: str | None,
    dry_run: bool,
    record: Path | None,
    controller: str,
    policy: Path | None,
    motion: str,
    scene: str,
    workspace: str,
    seed: int,
    max_time: float,
    limit_profile: str,
    safety_config: Path | None,
    camera_config: Path | None,
    json_out: bool,
    mask: str = "sensor",
) -> None:
    """``karl run`` with ``--backend``: the live control loop through the robot and camera protocols."""
    from karl.robot.session import run_live

    if backend not in ROBOT_BACKENDS:
        from karl.errors import UnknownNameError

        raise UnknownNameError("robot backend", backend, ROBOT_BACKENDS)
    camera = camera or ("sim" if backend == "sim" else "realsense")
    if camera not in CAMERAS:
        from karl.errors import UnknownNameError

        raise UnknownNameError("camera", camera, CAMERAS)
    if backend == "rtde" and not host:
        raise KarlError("--backend rtde needs the UR controller's address: --host IP")
    if not max_time > 0:
        raise KarlError(f"--max-time must be positive (got {max_time})")
    if record is not None:
        check_output_file(record, "--record")
    if dry_run:  # the commands it would send, one log line per step
        logging.getLogger("karl.robot.session").setLevel(logging.INFO)
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("dry run" if dry_run else "session", total=None)
        summary = run_live(
            request,
            backend=backend,
            camera=camera,
            host=host,
            dry_run=dry_run,
            record=record,
            controller=controller,
            policy_path=policy,
            motion=motion,
            scene=scene,
            workspace=workspace,
            seed=seed,
            max_time=max_time,
            limit_profile=limit_profile,
            safety_config=safety_config,
            camera_config=camera_config,
            mask=mask,
            on_step=lambda k, n: prog.update(task, completed=k, total=n),
        )
    if json_out:
        print_json(summary)
        return
    stops = ", ".join(f"{r} {n}" for r, n in summary["safety_stops"].items()) or "none"
    what = (
        f"dry run, {summary['steps']} commands decided, none sent"
        if dry_run
        else f"{summary['commands_sent']} commands sent"
    )
    console.print(
        f"{summary['object']}: [bold]{summary['outcome']}[/] after {summary['session_time_s']:.1f} s "
        f"({summary['backend']}, {summary['controller']}, {what}; safety stops: {stops})"
        + (f", session in {summary['record']}" if summary.get("record") else "")
    )


@handle_errors
def replay_command(
    file: Annotated[Path, typer.Argument(help="Session file written by `karl run … --record FILE`.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the comparison as JSON.")] = False,
) -> None:
    """Replay a recorded session offline (same perception, EKF, policy, safety); compare every command."""
    from karl.robot.replay import replay_session

    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("replay", total=None)
        res = replay_session(file, on_step=lambda k, n: prog.update(task, completed=k, total=n))
    if json_out:
        print_json(res)
    elif res["identical"]:
        console.print(
            f"{file}: {res['steps']} steps replayed, every command identical to the log "
            f"({res['object']}, {res['controller']})"
        )
    else:
        console.print(
            f"[bold red]{file}: commands differ from the log[/] from step {res['first_mismatch_step']} "
            f"({res['mismatches']}; largest joint-speed difference {res['max_abs_qd_diff']:.3g} rad/s)"
        )
    if not res["identical"]:
        raise typer.Exit(code=1)


calibrate_app = typer.Typer(help="Calibrate the cell (hand-eye).", no_args_is_help=True)


@calibrate_app.command("hand-eye")
@handle_errors
def hand_eye_command(
    backend: Annotated[str, typer.Option(help="Robot backend: sim or rtde.")] = "sim",
    host: Annotated[str | None, typer.Option(help="UR controller's IP address (rtde).")] = None,
    camera: Annotated[
        str | None,
        typer.Option(help="Camera: sim or realsense (default: sim with the sim backend, else realsense)."),
    ] = None,
    camera_config: Annotated[
        Path | None,
        typer.Option(
            help="Camera config the result is written to (its "
            "[hand_eye] table); default: karl/config/camera.toml."
        ),
    ] = None,
    calibration_config: Annotated[
        Path | None, typer.Option(help="Board and views (default: karl/config/hand_eye.toml).")
    ] = None,
    safety_config: Annotated[
        Path | None, typer.Option(help="Safety config (default: karl/config/safety.toml).")
    ] = None,
    write: Annotated[bool, typer.Option(help="Write the result to the camera config.")] = True,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Move the arm through board views, solve AX = XB (cv2.calibrateHandEye), write T_flange_cam."""
    from karl.robot.handeye import calibrate_cell

    res = calibrate_cell(
        backend=backend,
        host=host,
        camera=camera,
        camera_config=camera_config,
        calibration_config=calibration_config,
        safety_config=safety_config,
        write=write,
    )
    if json_out:
        print_json(res)
        return
    console.print(
        f"T_flange_cam: t = {[round(x * 1e3, 2) for x in res['t_flange_cam']]} mm, q = "
        f"{[round(x, 5) for x in res['q_flange_cam']]} from {res['poses']} views "
        f"(board spread {res['residual_mm']:.2f} mm, {res['residual_deg']:.3f}°)"
        + (
            f"; error against the model {res['sim_error_mm']:.2f} mm, {res['sim_error_deg']:.3f}°"
            if "sim_error_mm" in res
            else ""
        )
        + (f"; written to {res['written']}" if res.get("written") else "")
    )
