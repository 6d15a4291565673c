"""``karl register MESH --name NAME``: import a mesh file into the object registry."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from karl.objects.registry import REGISTRY_ENV, register_object
from karl_cli.common import handle_errors, print_json

out = Console(stderr=True)


@handle_errors
def register_command(
    mesh: Annotated[Path, typer.Argument(help="Mesh file: OBJ, STL, PLY, GLB/GLTF or OFF.")],
    name: Annotated[str, typer.Option("--name", help="Object name, e.g. 'coffee cup'.")],
    alias: Annotated[list[str] | None, typer.Option("--alias", help="Another name (repeatable).")] = None,
    scale: Annotated[float | None, typer.Option("--scale", help="Metres per file unit.")] = None,
    units: Annotated[str | None, typer.Option("--units", help="File units: mm, cm or m.")] = None,
    mass: Annotated[float | None, typer.Option("--mass", help="Mass (kg); default density × volume.")] = None,
    density: Annotated[float | None, typer.Option("--density", help="Density (kg/m³) when no --mass.")] = None,
    up: Annotated[str, typer.Option("--up", help="File axis that points up: x, y, z, -x, -y, -z.")] = "z",
    symmetric: Annotated[str, typer.Option("--symmetric", help="Symmetry: none, z or full.")] = "none",
    registry: Annotated[
        Path | None, typer.Option("--registry", envvar=REGISTRY_ENV, help="User registry folder.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an object with the same name.")] = False,
    json: Annotated[bool, typer.Option("--json", help="Print a JSON summary.")] = False,
) -> None:
    """Import a mesh: repair, units, convex decomposition (CoACD), mass, keypoints; write it atomically."""
    e = register_object(
        mesh, name, tuple(alias or ()), units=units, scale=scale, up=up, mass=mass, density=density,
        registry=registry, force=force, symmetric=symmetric,
    )
    m = e.meta
    summary = {
        "name": m.name, "aliases": list(m.aliases), "folder": str(e.folder),
        "size": [round(2 * x, 4) for x in m.extent], "mass": round(m.mass, 4),
        "collision_parts": len(m.collision_parts), "decomposition": m.decomposition,
        "watertight": m.watertight, "source_sha256": m.source_sha256,
    }
    if json:
        print_json(summary)
        return
    size = " × ".join(f"{1000 * s:.0f}" for s in summary["size"])
    out.print(
        f"[green]registered[/] {m.name!r} ({size} mm, {m.mass:.3f} kg, {len(m.collision_parts)} convex parts "
        f"via {m.decomposition}) in {e.folder}"
    )
    out.print(f"next: [bold]karl grasps {m.name!r}[/] builds its grasp pool", highlight=False)
