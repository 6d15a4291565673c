"""Shared CLI plumbing: error handling at the edge, JSON output, the rich console."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from karl.errors import KarlError
from karl.jsonio import _default, _strict, write_json_atomic  # noqa: F401 - re-exported for the commands

console = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])


def handle_errors(fn: F) -> F:
    """Turn :class:`KarlError` into a one-line red message and exit code 1 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except KarlError as e:
            # soft_wrap: the message stays one line whatever the terminal width
            # escape: a message may hold brackets (``karl[rerun]``, list reprs) that are not rich markup
            console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
            raise typer.Exit(code=1) from None

    return wrapper  # type: ignore[return-value]


def print_json(data: Any) -> None:
    """Machine-readable output on stdout (strict JSON; everything human goes to stderr)."""
    sys.stdout.write(json.dumps(_strict(data), indent=2, default=_default, allow_nan=False) + "\n")


def _probe_folder(flag: str, path: Any, folder: Any) -> None:
    """Fail unless a folder can be created (and removed again) inside ``folder``: a real write, since
    permission bits say nothing for root or on a read-only file system."""
    import os
    import tempfile

    try:
        probe = tempfile.mkdtemp(prefix=".karl-probe-", dir=folder)
    except OSError as e:
        raise KarlError(f"{flag} {path}: cannot write into {folder} ({e.strerror})") from None
    os.rmdir(probe)


def _nearest_folder(flag: str, path: Any) -> Any:
    """The closest existing ancestor of ``path``; fails when that is a file."""
    from pathlib import Path

    parent = Path(path).absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise KarlError(f"{flag} {path}: {parent} is a file, not a folder")
    return parent


def check_output_file(path: Any, flag: str = "--out") -> None:
    """Fail now, in one line, if a file cannot be written at ``path`` (before any long work); writes nothing."""
    import os
    from pathlib import Path

    path = Path(path)
    if path.is_dir():
        raise KarlError(f"{flag} {path} is a directory: give a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise KarlError(f"{flag} {path} exists and is not writable")
    _probe_folder(flag, path, _nearest_folder(flag, path))


def check_output_dir(path: Any, flag: str = "--out") -> None:
    """Fail now, in one line, if ``path`` cannot be (or become) a writable folder; writes nothing."""
    from pathlib import Path

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise KarlError(f"{flag} {path} is a file: give a folder")
    _probe_folder(flag, path, path if path.exists() else _nearest_folder(flag, path))


def check_counts(**values: int | None) -> None:
    """The same rule for every count option of every command: ``>= 1`` (None = the default, not checked).

    Keyword names are the options' (``n_envs=0`` → ``--n-envs must be ≥ 1 (got 0)``)."""
    for name, v in values.items():
        if v is not None and v < 1:
            raise KarlError(f"--{name.replace('_', '-')} must be ≥ 1 (got {v})")


def check_seed(seed: int) -> None:
    """Seeds are non-negative integers (numpy refuses negative ones)."""
    if seed < 0:
        raise KarlError(f"--seed must be ≥ 0 (got {seed})")
