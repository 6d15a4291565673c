"""Locations of the shipped assets (``assets/`` at the repository root)."""

from __future__ import annotations

import os
from pathlib import Path

from karl.errors import KarlError

#: Repository-level assets folder (override with ``KARL_ASSETS``).
ASSETS_DIR = Path(os.environ.get("KARL_ASSETS", Path(__file__).resolve().parent.parent / "assets"))


def policy_path(curriculum: str) -> Path:
    """The shipped policy of a curriculum (``assets/policies/<curriculum>.pt``)."""
    p = ASSETS_DIR / "policies" / f"{curriculum}.pt"
    if not p.is_file():
        raise KarlError(
            f"no shipped {curriculum} policy at {p}; train one with `karl train --stage 0..N --curriculum {curriculum}` "
            f"and pass it with --policy"
        )
    return p
