"""Shared CLI plumbing: error handling at the edge, JSON output, the rich console."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console

from karl.errors import KarlError

console = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])


def handle_errors(fn: F) -> F:
    """Turn :class:`KarlError` into a one-line red message and exit code 1 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except KarlError as e:
            console.print(f"[bold red]error:[/] {e}", highlight=False)
            raise typer.Exit(code=1) from None

    return wrapper  # type: ignore[return-value]


def _strict(data: Any) -> Any:
    """``data`` with every non-finite float replaced by None (strict JSON has no NaN)."""
    import math

    import numpy as np

    if isinstance(data, dict):
        return {k: _strict(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_strict(v) for v in data]
    if isinstance(data, np.ndarray):
        return _strict(data.tolist())
    if isinstance(data, np.generic):
        data = data.item()
    if isinstance(data, float) and not math.isfinite(data):
        return None
    return data


def print_json(data: Any) -> None:
    """Machine-readable output on stdout (strict JSON; everything human goes to stderr)."""
    sys.stdout.write(json.dumps(_strict(data), indent=2, default=_default, allow_nan=False) + "\n")


def check_output_file(path: Any) -> None:
    """Fail now, in one line, if a file cannot be written at ``path`` (before any long work)."""
    import os
    from pathlib import Path

    path = Path(path)
    if path.is_dir():
        raise KarlError(f"--out {path} is a directory: give a file name")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise KarlError(f"--out {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        raise KarlError(f"--out {path}: {parent} is not writable")


def write_json_atomic(path: Any, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` via a temporary file and a rename (never half a file)."""
    import os
    import tempfile
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(_strict(data), f, indent=2, default=_default, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def not_done(what: str, issue: str) -> None:
    console.print(f"[yellow]{what} is not implemented yet[/] (tracked in {issue}).")
    raise typer.Exit(code=2)
