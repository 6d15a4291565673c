"""The ``karl`` command: a thin typer layer over the karl library."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

import karl
from karl_cli import bench
from karl_cli import eval as eval_cli
from karl_cli import robot as robot_cli
from karl_cli.export import export_command
from karl_cli.grasps import grasps_command
from karl_cli.objects import app as objects_app
from karl_cli.register import register_command
from karl_cli.run import run_command
from karl_cli.sweep import sweep_command
from karl_cli.train import train_command

app = typer.Typer(
    name="karl",
    help="KARL: Kalman-filter assisted RL for eye-on-hand dynamic grasping (UR5e + 2F-85, MuJoCo).",
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    rich_markup_mode="rich",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"karl {karl.__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False,
) -> None:
    """Register objects, build grasp pools, train curriculum stages, run rollouts and evaluations."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


app.command("train", help="Train curriculum stages with PPO (e.g. --stage 0..5).")(train_command)
app.command("run", help="Run one simulated episode of the pipeline, with video and summary (with --backend: "
                        "the live loop through the robot protocols and the safety layer).")(run_command)
app.command("sweep", help="Train a curriculum once per seed as Ray tasks (e.g. --seeds 0..4); needs the sweep extra.")(
    sweep_command)
app.command("export", help="Export a policy for deployment: ONNX with normalisation and metadata (needs the onnx extra).")(
    export_command)
app.add_typer(eval_cli.app, name="eval")
app.add_typer(bench.app, name="bench")
app.command("replay", help="Replay a recorded session offline and check every command against the log.")(
    robot_cli.replay_command)
app.add_typer(robot_cli.calibrate_app, name="calibrate")

app.add_typer(objects_app, name="objects", help="List and inspect registered objects.")
app.command("register", help="Register an object from a mesh file.")(register_command)
app.command("grasps", help="Sample and physics-verify a grasp pool for an object.")(grasps_command)


if __name__ == "__main__":  # pragma: no cover
    app()
