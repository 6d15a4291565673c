"""``karl grasps NAME``: sample antipodal grasps and verify them in MuJoCo physics."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from karl.objects.registry import REGISTRY_ENV, find_object
from karl_cli.common import check_counts, check_seed, handle_errors, print_json

out = Console(stderr=True)


@handle_errors
def grasps_command(
    name: Annotated[str, typer.Argument(help="Object name or alias.")],
    n: Annotated[int, typer.Option("--n", help="Grasp candidates to sample and verify.")] = 200,
    seed: Annotated[int, typer.Option("--seed", help="RNG seed.")] = 0,
    registry: Annotated[
        Path | None, typer.Option("--registry", envvar=REGISTRY_ENV, help="User registry folder.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace the object's existing pool.")] = False,
    json: Annotated[bool, typer.Option("--json", help="Print a JSON summary.")] = False,
) -> None:
    """Sample N antipodal grasps, verify each (close, lift, shake) and store the pool next to the object
    (for a built-in object: in the user registry, as an override of the shipped pool)."""
    from karl.grasping.pool import check_pool_target, build_grasp_pool

    check_counts(n=n)
    check_seed(seed)
    entry = find_object(name, registry)
    check_pool_target(entry.name, entry.pool_target, force)  # before the progress bar appears
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=out, transient=json, disable=json,
    ) as bar:
        tasks = {
            "sample": bar.add_task("sampling antipodal grasps", total=n),
            "verify": bar.add_task("verifying in physics", total=n, visible=False),
            "refine": bar.add_task("re-testing the best", total=1, visible=False),
        }

        def progress(stage: str, done: int, total: int) -> None:
            bar.update(tasks[stage], completed=done, total=total, visible=True)

        pool = build_grasp_pool(entry, n=n, seed=seed, progress=progress, force=force)
    summary = {"name": entry.name, "file": str(entry.pool_target), "builtin_override": entry.builtin,
               **pool.summary()}
    if json:
        print_json(summary)
        return
    out.print(
        f"[green]{summary['verified']} of {summary['candidates']} grasps held[/] "
        f"({summary['robust']} in every trial, top-10 {100 * summary['top10_trial_hold_rate']:.0f} %) for {entry.name!r} "
        f"in {summary['seconds']:.1f} s → {entry.pool_target}"
        + (" (your override of the built-in pool)" if entry.builtin else "")
    )
