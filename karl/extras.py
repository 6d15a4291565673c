"""Optional extras: import a package that only some features need, or fail in one line.

``pip install "karl[rerun]"`` brings ``rerun-sdk`` (``karl run --rerun``), ``pip install "karl[sweep]"``
brings Ray (``karl sweep``).  The core install works without them; a feature that needs one
calls :func:`require_extra` first, which names the extra to install when the package is missing.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from karl.errors import KarlError


class MissingExtraError(KarlError):
    """A feature needs a package from an optional extra that is not installed."""

    def __init__(self, feature: str, module: str, extra: str) -> None:
        self.feature, self.module, self.extra = feature, module, extra
        super().__init__(
            f"{feature} needs the {module!r} package: install the extra with "
            f"`pip install \"karl[{extra}]\"` (or `pip install -e \".[{extra}]\"` in a checkout)"
        )


def require_extra(module: str, extra: str, feature: str) -> ModuleType:
    """Import and return ``module``; raise :class:`MissingExtraError` naming ``extra`` if it is absent.

    Args:
        module: the import name (``"rerun"``, ``"ray"``).
        extra: the optional-dependency group of karl's ``pyproject.toml`` that installs it.
        feature: what needs it, for the message (``"karl run --rerun"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(feature, module, extra) from None
