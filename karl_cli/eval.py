"""``karl eval``: evaluate policies (``stage N``) and reproduce the paper's tables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.eval.stage_eval import evaluate_stage
from karl_cli.common import check_counts, check_output_dir, check_output_file, check_seed, console, handle_errors, print_json, write_json_atomic

app = typer.Typer(help="Evaluate a policy on a curriculum stage, or reproduce a paper experiment.", no_args_is_help=True)

JUDGE_HELP = ("Grasp judge: physics (default; each closure closed, lifted 10 cm and held 1 s in MuJoCo physics "
              "inside the episode) or kinematic (the training judge: keypoint tolerance and relative speed "
              "held over the closing time).")


RECORD_HELP = ("Folder: re-simulate failed episodes alone and write an MP4 (scene + wrist camera) and an event "
               "log (losses, re-registrations, closures, judge verdicts, collisions) for each.")


def _check_failures_dir(path: Path | None, max_failures: int) -> None:
    from karl.errors import KarlError

    if max_failures < 0:
        raise KarlError(f"--max-failures must be ≥ 0 (got {max_failures})")
    if path is not None and path.exists() and not path.is_dir():
        raise KarlError(f"--record-failures {path} is a file: give a folder")


def _check_counts(episodes: int | None, envs: int, seed: int, judge: str) -> None:
    """Numeric options, checked the same way by every eval command before any work."""
    from karl.errors import KarlError
    from karl.task.config import JUDGES

    check_counts(episodes=episodes, envs=envs)
    check_seed(seed)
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
    lost_control: Annotated[str | None, typer.Option(
        help="Who moves the arm while the pose is lost: policy, or look_at (the scripted servo the tables run "
             "KARL with); default: as the policy was trained.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Success, timeout, collision, tracking-failure rates (95 % intervals), time to grasp and peak TCP
    speed on stage N."""
    _check_counts(episodes, envs, seed, judge)
    if lost_control is not None:
        from karl.errors import KarlError
        from karl.task.config import LOST_CONTROLS

        if lost_control not in LOST_CONTROLS:
            raise KarlError(f"--lost-control must be one of {', '.join(LOST_CONTROLS)} (got {lost_control!r})")
    if object_ is not None:
        from karl.objects.sets import resolve_objects

        resolve_objects(object_)  # an unknown name fails now, in one line
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("episodes", total=episodes)
        res = evaluate_stage(
            stage, policy=policy, curriculum=curriculum, episodes=episodes, seed=seed, n_envs=envs,
            judge=judge, objects=object_, lost_control=lost_control,
            on_progress=lambda done, total: prog.update(task, completed=done),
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
        record_failures: Annotated[Path | None, typer.Option(help=RECORD_HELP)] = None,
        max_failures: Annotated[int, typer.Option(help="Failed episodes re-simulated per cell and object.")] = 5,
        json_out: Annotated[bool, typer.Option("--json", help="Print the table as JSON.")] = False,
    ) -> None:
        from karl.eval.experiments import run_experiment

        _check_counts(episodes, envs, seed, judge)
        if object_ is not None:
            from karl.objects.sets import resolve_objects

            resolve_objects(object_)  # an unknown name fails now, in one line
        if out is not None:
            check_output_file(out)
        _check_failures_dir(record_failures, max_failures)
        with Progress(console=console, transient=True) as prog:
            task = prog.add_task(name, total=None)
            res = run_experiment(
                name, episodes=episodes, seed=seed, n_envs=envs, judge=judge, objects=object_,
                record_failures=record_failures, max_failures=max_failures,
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


def _parse_seed_policies(items: list[str]) -> dict[str, list[Path]]:
    """``["karl=a.pt", "karl=b.pt", "earl=c.pt"]`` → ``{"karl": [a, b], "earl": [c]}``; files must exist."""
    from karl.errors import KarlError

    out: dict[str, list[Path]] = {}
    for item in items:
        method, sep, path = item.partition("=")
        if not sep or not method or not path:
            raise KarlError(f"--seed-policy must be METHOD=FILE (got {item!r})")
        if not Path(path).is_file():
            raise KarlError(f"--seed-policy {item!r}: {path} does not exist")
        out.setdefault(method.strip(), []).append(Path(path))
    return out


@app.command("all")
@handle_errors
def all_command(
    out: Annotated[Path, typer.Option(help="Report folder: report.md, <table>.json/.csv and PNG plots go here.")],
    episodes: Annotated[int | None, typer.Option(
        help="Episodes per row and method (default: the paper's counts: 1000, D 700/300/500).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed (every method meets the same episodes).")] = 0,
    envs: Annotated[int, typer.Option(help="Parallel envs.")] = 128,
    judge: Annotated[str, typer.Option(help=JUDGE_HELP)] = "physics",
    object_: Annotated[str, typer.Option(
        "--object", help="Objects of the tables A-E (a set or names; the per-object table names its own).")] = "builtin",
    tables: Annotated[str, typer.Option(
        help="Comma-separated tables to run: speed, time-limit, workspace, tracking-loss, ablation, objects.")]
        = "speed,time-limit,workspace,tracking-loss,ablation,objects",
    seed_policy: Annotated[list[str] | None, typer.Option(
        help="METHOD=FILE, once per training seed (e.g. karl=runs/karl_s1/stage5/policy.pt): adds the seed "
             "spread (mean ± std) on the final-stage distribution over the built-in objects.")] = None,
    report_only: Annotated[bool, typer.Option(
        help="Rebuild report.md and the plots from the JSON files already in --out (no simulation).")] = False,
    record_failures: Annotated[Path | None, typer.Option(help=RECORD_HELP)] = None,
    max_failures: Annotated[int, typer.Option(help="Failed episodes re-simulated per cell and object.")] = 5,
) -> None:
    """Run every table (physics-judged, 95 % intervals, the paper's numbers beside ours) and write a report
    with CSV, JSON and PNG plots."""
    from karl.eval.report import run_all, write_report

    check_output_dir(out)
    if report_only:
        console.print(f"wrote {write_report(out)}")
        return
    _check_counts(episodes, envs, seed, judge)
    _check_failures_dir(record_failures, max_failures)
    from karl.objects.sets import resolve_objects

    resolve_objects(object_)
    names = tuple(t.strip() for t in tables.split(",") if t.strip())
    policies = _parse_seed_policies(seed_policy or [])
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("eval all", total=None)
        path = run_all(
            out, tables=names, episodes=episodes, seed=seed, n_envs=envs, judge=judge, objects=object_,
            seed_policies=policies or None, record_failures=record_failures, max_failures=max_failures,
            on_progress=lambda cell, done, total: prog.update(task, description=cell, completed=done, total=total),
        )
    console.print(f"wrote {path}")


@app.command("targets")
@handle_errors
def targets_command(
    folder: Annotated[Path, typer.Argument(help="Report folder written by `karl eval all --out` (its table JSON).")],
    targets: Annotated[Path | None, typer.Option(
        help="Targets file (default: karl/config/targets.toml, the paper's numbers as floors).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print every target's result as JSON.")] = False,
) -> None:
    """Check a report's tables against the targets: met, short inside the 95 % interval, or missed, with each
    miss's cause counted from the run's episodes (no simulation)."""
    from rich.table import Table

    from karl.eval.targets import STATUS_TEXT, check_targets, load_targets, tally

    results = check_targets(folder, load_targets(targets))
    if json_out:
        print_json({"folder": str(folder), "counts": tally(results), "targets": results})
        return
    table = Table(title=f"targets: {folder}", title_justify="left")
    for col in ("target", "measured", "status", "cause"):
        table.add_column(col, overflow="fold")
    for r in results:
        table.add_row(r["id"], r["measured"], STATUS_TEXT[r["status"]].strip("*"), r["cause"] or "–")
    console.print(table)
    n = tally(results)
    console.print(f"{n['met']} met, {n['inside']} short inside the 95 % interval, {n['missed']} missed, "
                  f"{n['absent']} not run, of {len(results)}")


@app.command("trajectories")
@handle_errors
def trajectories_command(
    folder: Annotated[Path, typer.Argument(help="Folder of trajectory files (*.csv with columns t,x,y,z,qw,qx,qy,qz: "
                                                "s, m and a unit wxyz quaternion, world frame, robot base at the origin).")],
    object_: Annotated[str | None, typer.Option(
        "--object", help="Object name, or a set (builtin, heldout, ...): every file runs once per object "
                         "(default: soda can).")] = None,
    policy: Annotated[Path | None, typer.Option(help="Policy file (default: the shipped policy).")] = None,
    curriculum: Annotated[str, typer.Option(help="karl or earl.")] = "karl",
    stage: Annotated[int | None, typer.Option(help="Stage whose distribution (time limit, perception) is used "
                                                   "(default: the last).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed (arm start and perception noise; ≥ 0).")] = 0,
    judge: Annotated[str, typer.Option(help=JUDGE_HELP)] = "physics",
    out: Annotated[Path | None, typer.Option(help="Also write the result as JSON to this file.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """One episode per trajectory file: success, timeout, collision, tracking failure and time to grasp per file
    and overall."""
    from karl.eval.trajectories import evaluate_trajectories, trajectory_files

    _check_counts(None, 1, seed, judge)
    trajectory_files(folder)  # a missing or empty folder fails now, in one line
    if out is not None:
        check_output_file(out)
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("trajectories", total=None)
        res = evaluate_trajectories(folder, objects=object_, policy=policy, curriculum=curriculum, stage=stage,
                                    seed=seed, judge=judge,
                                    on_progress=lambda done, total: prog.update(task, completed=done, total=total))
    if out is not None:
        write_json_atomic(out, res)
    if json_out:
        print_json(res)
        return
    for r in res["episodes"]:
        ttg = "–" if r["time_to_grasp_s"] is None else f"{r['time_to_grasp_s']:.2f} s"
        console.print(f"{r['file']:>28} · {r['object']}: [bold]{r['outcome']}[/] (time to grasp {ttg}, "
                      f"{r['closures']} closure(s))")
    o = res["overall"]
    med = "–" if o["median_time_to_grasp_s"] is None else f"{o['median_time_to_grasp_s']:.2f} s"
    console.print(f"{'overall':>28}: success {o['success_pct']:.1f} %, timeout {o['timeout_pct']:.1f} %, collision "
                  f"{o['collision_pct']:.1f} %, tracking failure {o['tracking_failure_pct']:.1f} % of {o['episodes']} "
                  f"episode(s); median time to grasp {med}")
