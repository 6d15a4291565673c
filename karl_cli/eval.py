"""``karl eval``: evaluate policies (``stage N``) and reproduce the paper's tables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.eval.stage_eval import evaluate_stage
from karl_cli.common import check_output_file, console, handle_errors, print_json, write_json_atomic

app = typer.Typer(help="Evaluate a policy on a curriculum stage, or reproduce a paper experiment.", no_args_is_help=True)

JUDGE_HELP = ("Grasp judge: physics (default; each closure closed, lifted 10 cm and held 1 s in MuJoCo physics "
              "inside the episode) or kinematic (the training judge: keypoint tolerance and relative speed "
              "held over the closing time).")


def _check_counts(episodes: int | None, envs: int, seed: int, judge: str) -> None:
    """Numeric options, checked the same way by every eval command before any work."""
    from karl.errors import KarlError
    from karl.task.config import JUDGES

    if episodes is not None and episodes < 1:
        raise KarlError(f"--episodes must be ≥ 1 (got {episodes})")
    if envs < 1:
        raise KarlError(f"--envs must be ≥ 1 (got {envs})")
    if seed < 0:
        raise KarlError(f"--seed must be ≥ 0 (got {seed})")
    if judge not in JUDGES:
        raise KarlError(f"--judge must be one of {', '.join(JUDGES)} (got {judge!r})")


@app.command("stage")
@handle_errors
def stage_command(
    stage: Annotated[int, typer.Argument(help="Curriculum stage whose distribution is used.")],
    policy: Annotated[Path | None, typer.Option(help="Policy file (default: the shipped policy).")] = None,
    curriculum: Annotated[str, typer.Option(help="karl or earl.")] = "karl",
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 1000,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    envs: Annotated[int, typer.Option(help="Parallel envs.")] = 128,
    judge: Annotated[str, typer.Option(help=JUDGE_HELP)] = "physics",
    object_: Annotated[str | None, typer.Option(
        "--object", help="Object name, or a set: builtin, procedural, train, heldout, all (episodes split evenly, "
                         "reported per object and overall; default: the stage's object).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Success, timeout, collision, tracking-failure rates (95 % intervals), time to grasp and peak TCP
    speed on stage N."""
    _check_counts(episodes, envs, seed, judge)
    if object_ is not None:
        from karl.objects.sets import resolve_objects

        resolve_objects(object_)  # an unknown name fails now, in one line
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("episodes", total=episodes)
        res = evaluate_stage(
            stage, policy=policy, curriculum=curriculum, episodes=episodes, seed=seed, n_envs=envs,
            judge=judge, objects=object_, on_progress=lambda done, total: prog.update(task, completed=done),
        )
    if json_out:
        print_json(res)
    else:
        for k, v in res.items():
            if k == "per_object":
                for name, o in v.items():
                    console.print(f"{name:>26}: success {o['success_pct']:.1f} %, collision {o['collision_pct']:.1f} %, "
                                  f"timeout {o['timeout_pct']:.1f} %, tracking {o['tracking_failure_pct']:.1f} %")
            else:
                console.print(f"{k:>26}: {v:.2f}" if isinstance(v, float) else f"{k:>26}: {v}")


def _pct(c: dict, key: str) -> str:
    v, ci = c.get(f"{key}_pct"), c.get(f"{key}_ci95") or [None, None]
    if v is None:
        return "–"
    return f"{v:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]" if key == "success" and ci[0] is not None else f"{v:.1f}"


def _show_table(res: dict) -> None:
    from rich.table import Table

    table = Table(title=res["title"], title_justify="left")
    for col in ("row", "method", "success % [95 % CI]", "paper", "timeout", "collision", "tracking", "premature",
                "median s", "peak TCP p95 m/s"):
        table.add_column(col, justify="left" if col in ("row", "method") else "right")
    for c in res["rows"]:
        paper = f"{c['paper_success_pct']:.2f}" if c["paper_success_pct"] is not None else "–"
        med = c["median_time_to_grasp_s"]
        p95 = c["peak_tcp_speed_m_s"]["p95"]
        table.add_row(
            c["row"], c["label"], _pct(c, "success"), paper, _pct(c, "timeout"), _pct(c, "collision"),
            _pct(c, "tracking_failure"), f"{c['premature_grasp_pct']:.1f}",
            "–" if med is None else f"{med:.2f}", "–" if p95 is None else f"{p95:.3f}",
        )
    console.print(table)
    per_row = ", ".join(f"{k}: {v}" for k, v in res["episodes_per_row"].items())
    cond = res.get("conditions", {})
    console.print(f"episodes per row and method — {per_row}; seed {res['seed']}; judge {res['judge']}; "
                  f"objects {', '.join(cond.get('objects', []))}; arm limits {cond.get('limit_profile')}; "
                  f"perception {cond.get('perception')}")


def _experiment_command(name: str, help_text: str):
    def cmd(
        episodes: Annotated[int | None, typer.Option(
            help="Episodes per row and method (default: the paper's count, 1000; rows with their own count scale "
                 "with it).")] = None,
        seed: Annotated[int, typer.Option(help="Random seed (every method meets the same episodes).")] = 0,
        envs: Annotated[int, typer.Option(help="Parallel envs.")] = 128,
        judge: Annotated[str, typer.Option(help=JUDGE_HELP)] = "physics",
        object_: Annotated[str | None, typer.Option(
            "--object", help="Object name, or a set: builtin, procedural, train, heldout, all (episodes split "
                             "evenly, reported per object and overall).")] = None,
        out: Annotated[Path | None, typer.Option(help="Also write the table as JSON to this file.")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print the table as JSON.")] = False,
    ) -> None:
        from karl.eval.experiments import run_experiment

        _check_counts(episodes, envs, seed, judge)
        if object_ is not None:
            from karl.objects.sets import resolve_objects

            resolve_objects(object_)  # an unknown name fails now, in one line
        if out is not None:
            check_output_file(out)
        with Progress(console=console, transient=True) as prog:
            task = prog.add_task(name, total=None)
            res = run_experiment(
                name, episodes=episodes, seed=seed, n_envs=envs, judge=judge, objects=object_,
                on_progress=lambda cell, done, total: prog.update(task, description=cell, completed=done, total=total),
            )
        if out is not None:
            write_json_atomic(out, res)
        if json_out:
            print_json(res)
        else:
            _show_table(res)

    cmd.__doc__ = help_text
    return handle_errors(cmd)


for _name, _help in {
    "speed": "Experiment A: object speeds 3-15 cm/s and random motion (KARL vs EARL).",
    "time-limit": "Experiment B: success within 35 ... 5 s (KARL vs EARL).",
    "workspace": "Experiment C: workspaces W_A, W_B, W_EARL, W_KARL (KARL vs EARL).",
    "tracking-loss": "Experiment D: line / random / forced tracking loss / overall (KARL vs EARL).",
    "ablation": "Experiment E: EARL, old curriculum + EKF, KARL without EKF, KARL (trained ablations, plus test-time variants).",
}.items():
    app.command(_name, help=_help + " Rows and methods: karl/config/experiments.toml.")(
        _experiment_command(_name, _help)
    )
