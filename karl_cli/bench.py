"""``karl bench``: throughput and latency figures, each measured against its baseline in one run."""

from __future__ import annotations

from typing import Annotated

import typer

from karl_cli.common import check_counts, check_seed, console, handle_errors, print_json

app = typer.Typer(help="Benchmarks: sim throughput, judge agreement, EKF and perception latency "
                       "(use --json for scripts).",
                  no_args_is_help=True)

JSON = Annotated[bool, typer.Option("--json", help="Print the figures as JSON.")]


def _show(res: dict, json_out: bool) -> None:
    if json_out:
        print_json(res)
        return

    def walk(d: dict, pre: str = "") -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{pre}{k}.")
            else:
                console.print(f"{pre}{k}: {v:,.3f}" if isinstance(v, float) else f"{pre}{k}: {v}")

    walk(res)


@app.command("sim")
@handle_errors
def sim_command(
    envs: Annotated[int, typer.Option(help="Batch size for the raw throughput test.")] = 1024,
    steps: Annotated[int, typer.Option(help="Batch steps timed.")] = 100,
    ppo: Annotated[bool, typer.Option(help="Also measure PPO throughput vs a zero-cost env.")] = True,
    ppo_1024: Annotated[bool, typer.Option("--ppo-1024/--no-ppo-1024",
                                           help="Also the PPO ratio at 1024 envs (a few minutes more).")] = False,
    physics_tail: Annotated[bool, typer.Option(
        "--physics-tail/--no-physics-tail",
        help="Also the PPO ratio at the final stage's physics-judged tail (share of env-steps in physics, "
             "judge disagreement) and over the stage's whole budget as trained (a few minutes more).")] = True,
    repeats: Annotated[int, typer.Option(help="Timed repeats of each figure (median, min, max).")] = 3,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    json_out: JSON = False,
) -> None:
    """Raw env-steps/s (random actions), PPO steps/s ratio vs a zero-cost env (at the final stage, its
    physics-judged tail, and over the stage's budget as trained), memory, with the spread over repeats
    and the machine's load during each timed window."""
    from karl.bench.sim import bench_sim

    check_counts(envs=envs, steps=steps, repeats=repeats)
    check_seed(seed)
    with console.status("timing the batched env" + (" and PPO (about 5 minutes)" if ppo else ""), spinner="dots"):
        res = bench_sim(envs, steps, ppo, seed, repeats=repeats, ppo_1024=ppo_1024, physics_tail=physics_tail)
    _show(res, json_out)


@app.command("judge")
@handle_errors
def judge_command(
    episodes: Annotated[int, typer.Option(help="Episodes per object.")] = 200,
    name: Annotated[str, typer.Option("--object", help="Object name or set (builtin, train, ...).")] = "cylinder",
    controller: Annotated[str, typer.Option(help="Driver: pbvs (baseline) or policy (the shipped KARL policy).")]
    = "pbvs",
    envs: Annotated[int, typer.Option(help="Envs stepped together.")] = 32,
    seed: Annotated[int, typer.Option(help="Random seed (episodes 0..N-1 of it).")] = 0,
    json_out: JSON = False,
) -> None:
    """Kinematic vs physics judge on the same closures: disagreement % (95 % Wilson), confusion,
    physics failure reasons, and what judging in physics costs per env-step."""
    from karl.bench.judge import CONTROLLERS, bench_judge
    from karl.errors import KarlError

    check_counts(episodes=episodes, envs=envs)
    check_seed(seed)
    if controller not in CONTROLLERS:
        raise KarlError(f"--controller must be one of {', '.join(CONTROLLERS)} (got {controller!r})")
    with console.status(f"judging closures ({controller}, {name})", spinner="dots") as status:
        res = bench_judge(episodes, name, controller, n_envs=envs, seed=seed,
                          on_progress=lambda obj: status.update(f"judging closures ({controller}, {obj})"))
    if not json_out:
        for obj in res.get("per_object", {}).values():
            obj.pop("runs", None)
        res.pop("runs", None)
    _show(res, json_out)


@app.command("ekf")
@handle_errors
def ekf_command(seed: Annotated[int, typer.Option(help="Random seed.")] = 0, json_out: JSON = False) -> None:
    """EKF latency (single, batched 1024) and blackout accuracy of each filter variant."""
    from karl.bench.ekf import bench_ekf

    check_seed(seed)
    _show(bench_ekf(seed=seed), json_out)


@app.command("grasps")
@handle_errors
def grasps_command(
    name: Annotated[str, typer.Option("--object", help="Built-in or registered object.")] = "soda can",
    n: Annotated[int, typer.Option(help="Candidates to sample and verify.")] = 200,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    json_out: JSON = False,
) -> None:
    """Seconds to sample and physics-verify a grasp pool (target: 200 candidates in ≤ 60 s)."""
    from karl.bench.grasps import bench_grasps

    check_counts(n=n)
    check_seed(seed)
    _show(bench_grasps(name, n, seed), json_out)


@app.command("perception")
@handle_errors
def perception_command(
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    mask: Annotated[str, typer.Option(help="Mask source the figures and targets describe: sensor (depth with the "
                                           "table and the robot model removed; the default) or gt (the renderer's "
                                           "segmentation).")] = "sensor",
    compare: Annotated[bool, typer.Option(help="Also measure the other mask source in the same run and compare "
                                               "(sensor / gt ratios).")] = True,
    json_out: JSON = False,
) -> None:
    """Per-frame perception latency (with the MuJoCo render share) and pose accuracy per motion, for the
    sensor-data mask and, beside it, the ground-truth segmentation mask."""
    from karl.bench.perception import bench_perception

    check_seed(seed)
    _show(bench_perception(seed=seed, mask=mask, compare=compare), json_out)  # a bad --mask fails before any work


@app.command("losses")
@handle_errors
def losses_command(
    method: Annotated[str, typer.Option(help="Method of the experiment (karl, earl, pbvs, ...).")] = "karl",
    experiment: Annotated[str, typer.Option(help="Experiment (config/experiments.toml).")] = "tracking-loss",
    row: Annotated[str, typer.Option(help="Row of the experiment.")] = "tracking loss",
    name: Annotated[str | None, typer.Option("--object", help="Object name or set, split evenly (default "
                                                             "builtin); for a row that names its own "
                                                             "objects, a subset of them (default: all).")] = None,
    episodes: Annotated[int, typer.Option(help="Episodes per object.")] = 40,
    seed: Annotated[int, typer.Option(help="Evaluation seed (a tuning seed by default: the tables use "
                                           "9000).")] = 5000,
    judge: Annotated[str, typer.Option(help="Grasp judge: physics (as every table) or kinematic.")] = "physics",
    policy: Annotated[str | None, typer.Option(help="Policy file to run instead of the method's shipped "
                                                    "one.")] = None,
    envs: Annotated[int, typer.Option(help="Envs stepped together.")] = 64,
    json_out: JSON = False,
) -> None:
    """Why episodes with a forced tracking loss fail: tracking failures by cause (re-registration under way,
    object out of view with the estimate off or on), collisions before / during / after the blackout,
    success per blackout length, motion and object; with the physics judge, the closures physics held and why
    the others failed (--json adds one record per episode and one per judged closure)."""
    from pathlib import Path

    from karl.bench.losses import bench_losses
    from karl.errors import KarlError

    check_counts(episodes=episodes, envs=envs)
    check_seed(seed)
    if policy is not None and not Path(policy).is_file():
        raise KarlError(f"--policy {policy}: no such file (give a policy .pt, e.g. assets/policies/karl.pt)")
    with console.status(f"running {experiment} / {row} ({method})", spinner="dots") as status:
        res = bench_losses(method=method, experiment=experiment, row=row, objects=name, episodes=episodes,
                           seed=seed, judge=judge, policy=Path(policy) if policy else None, n_envs=envs,
                           on_progress=lambda obj: status.update(f"running {experiment} / {row} ({method}, {obj})"))
    if not json_out:
        res.pop("records")
        res.pop("closure_records")
    _show(res, json_out)
