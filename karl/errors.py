"""Error types raised by the karl library.

Library code raises subclasses of :class:`KarlError` for anything a user can fix
(a bad name, a malformed config, a missing file).  Only the CLI turns them into
styled one-line messages and exit code 1; library code never prints.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class KarlError(Exception):
    """Base class of every user-facing karl error."""


class ConfigError(KarlError):
    """A configuration file or value is missing, malformed or out of range."""


class UnknownNameError(KarlError):
    """A name (motion, workspace, scene, object, ...) is not among the allowed ones."""

    def __init__(self, kind: str, name: str, allowed: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.allowed = sorted(allowed)
        close = difflib.get_close_matches(name, self.allowed, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        super().__init__(
            f"unknown {kind} {name!r}; allowed: {', '.join(self.allowed)}.{hint}"
        )


class NotImplementedYetError(KarlError):
    """A command whose issue has not landed yet."""


class MissingExtraError(KarlError):
    """An optional dependency (a pip extra such as ``karl[real]``) is not installed."""


class HardwareError(KarlError):
    """A robot, gripper or camera cannot be reached or reports a fault."""
