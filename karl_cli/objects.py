"""``karl objects list`` / ``karl objects show NAME`` / ``karl objects sets``: what the registry holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from karl.objects.registry import GRASPS_FILE, REGISTRY_ENV, ObjectEntry, find_object, list_objects, normalize_name
from karl_cli.common import handle_errors, print_json

app = typer.Typer(help="List and inspect registered objects.", no_args_is_help=True)
out = Console()

RegistryOpt = Annotated[
    Path | None,
    typer.Option("--registry", envvar=REGISTRY_ENV, help="User registry folder (default: the user data dir)."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print a JSON document instead of a table.")]
SetOpt = Annotated[
    str | None,
    typer.Option(
        "--set", help="Only these objects: builtin, procedural, train, heldout, all, or names (comma-separated)."
    ),
]


def _pool_status(e: ObjectEntry) -> dict:
    if not e.has_grasps:
        return {"status": "none", "verified": 0, "candidates": 0}
    from karl.grasping.pool import load_grasp_pool

    p = load_grasp_pool(e.grasps_file)
    return {"status": "verified", "file": str(e.grasps_file), "user_override": e.grasps_file != e.folder / GRASPS_FILE,
            **p.summary()}


def entry_dict(e: ObjectEntry, *, details: bool = False) -> dict:
    """JSON-ready description of a registry entry (sizes in m, mass in kg)."""
    m = e.meta
    d = {
        "name": m.name,
        "aliases": list(m.aliases),
        "builtin": e.builtin,
        "size": [round(2 * x, 4) for x in m.extent],
        "mass": round(m.mass, 4),
        "grasps": _pool_status(e),
        "folder": str(e.folder),
    }
    if details:
        d.update(
            source_file=m.source_file, source_sha256=m.source_sha256, scale=m.scale, up=m.up,
            rest_height=m.rest_height, com=list(m.com), inertia=list(m.inertia), symmetric=m.symmetric,
            collision_parts=len(m.collision_parts), decomposition=m.decomposition, watertight=m.watertight,
            keypoints=len(m.keypoints), created=m.created,
        )
        if m.generator:
            d["generator"] = dict(m.generator)
    return d


def _mm(size) -> str:
    return " × ".join(f"{1000 * s:.0f}" for s in size)


@app.command("list")
@handle_errors
def list_command(registry: RegistryOpt = None, json: JsonOpt = False, set_: SetOpt = None) -> None:
    """List names, aliases, size, mass and grasp-pool status of every object (or of one set)."""
    entries = list_objects(registry)
    if set_ is not None:
        from karl.objects.sets import resolve_objects

        order = {normalize_name(n): k for k, n in enumerate(resolve_objects(set_, registry))}
        entries = [e for e in entries if normalize_name(e.name) in order]
        entries.sort(key=lambda e: order[normalize_name(e.name)])
    rows = [entry_dict(e) for e in entries]
    if json:
        print_json(rows)
        return
    t = Table(title="karl objects")
    for col in ("name", "aliases", "size (mm)", "mass (kg)", "grasps", "where"):
        t.add_column(col)
    for r in rows:
        g = r["grasps"]
        status = f"{g['verified']} verified / {g['candidates']}" if g["status"] == "verified" else "[yellow]none[/]"
        where = "user" if not r["builtin"] else "built-in" + (" (user pool)" if g.get("user_override") else "")
        t.add_row(r["name"], ", ".join(r["aliases"]), _mm(r["size"]), f"{r['mass']:.3f}", status, where)
    out.print(t)


@app.command("show")
@handle_errors
def show_command(
    name: Annotated[str, typer.Argument(help="Object name or alias (case-insensitive).")],
    registry: RegistryOpt = None,
    json: JsonOpt = False,
) -> None:
    """Show one object's metadata and grasp pool."""
    e = find_object(name, registry)
    d = entry_dict(e, details=True)
    if json:
        print_json(d)
        return
    t = Table(show_header=False, title=f"{e.name}")
    g = d.pop("grasps")
    for k, v in d.items():
        if k == "size":
            v = f"{_mm(v)} mm"
        elif isinstance(v, list):
            v = ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in v)
        elif isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, dict):
            v = ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items())
        t.add_row(k, str(v))
    if g["status"] == "verified":
        t.add_row("grasps", f"{g['verified']} verified of {g['candidates']} candidates "
                  f"({g['robust']} held in every trial; top-10 held {100 * g['top10_trial_hold_rate']:.0f} % "
                  f"of their trials), built in {g['seconds']} s")
    else:
        t.add_row("grasps", "none yet: run `karl grasps NAME`")
    out.print(t)


@app.command("sets")
@handle_errors
def sets_command(registry: RegistryOpt = None, json: JsonOpt = False) -> None:
    """List the named object sets (builtin, procedural, train, heldout, all) and their members."""
    from karl.objects.sets import SET_NAMES, resolve_objects

    sets = {name: resolve_objects(name, registry) for name in SET_NAMES}
    if json:
        print_json(sets)
        return
    t = Table(title="karl object sets")
    t.add_column("set")
    t.add_column("objects")
    t.add_column("members")
    for name, members in sets.items():
        t.add_row(name, str(len(members)), ", ".join(members))
    out.print(t)
