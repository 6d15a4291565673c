"""Strict, atomic JSON output shared by the library and the CLI.

Strict JSON has no ``NaN`` / ``Infinity``: every non-finite float becomes ``null``; numpy scalars and
arrays become plain numbers and lists.  Files are written through a temporary file and a rename, so a
reader never sees half a file.
"""

from __future__ import annotations

import json
from typing import Any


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
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the file gets the user's usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
