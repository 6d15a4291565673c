"""Validated loading of TOML config files into frozen dataclasses.

Every config concern (motions, workspaces, camera, robot limits, rewards, curriculum,
EKF, ...) is one TOML file under ``karl/config/`` carrying a ``version`` key, parsed into
frozen dataclasses.  :func:`from_dict` enforces the schema: unknown keys, missing keys and
values of the wrong type are :class:`~karl.errors.ConfigError` naming the file and key.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from karl.errors import ConfigError

T = TypeVar("T")

#: Directory holding the built-in config files.
CONFIG_DIR = Path(__file__).resolve().parent


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a :class:`ConfigError`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"malformed TOML in {path}: {e}") from None


def builtin_path(name: str) -> Path:
    """Path of a built-in config file, e.g. ``builtin_path("motions")``."""
    return CONFIG_DIR / f"{name}.toml"


def load_file(cls: type[T], path: str | Path | None, builtin: str, supported: int) -> T:
    """Read the TOML file ``path`` (the built-in ``builtin`` when None), check its ``version`` and build
    dataclass ``cls`` from it with :func:`from_dict`: the whole load of a one-table-per-field config."""
    path = Path(path) if path is not None else builtin_path(builtin)
    data = read_toml(path)
    check_version(data, supported, str(path))
    return from_dict(cls, data, str(path))


def check_version(data: dict[str, Any], supported: int, where: str) -> None:
    """Require ``version == supported`` at the top of a config file."""
    v = data.get("version")
    if v != supported:
        raise ConfigError(f"{where}: version must be {supported} (got {v!r})")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return {str(k): _coerce(v, args[1], f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if typing.get_origin(tp) is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    raise ConfigError(f"{where}: unsupported schema type {tp!r}")  # pragma: no cover


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from ``data`` exactly: no unknown, no missing keys.

    Fields with defaults may be omitted.  After construction, a ``validate()`` method
    on the dataclass (if present) is called for range checks.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(
            f"{where or cls.__name__}: unknown key(s) {sorted(unknown)}; allowed: {sorted(fields)}"
        )
    kwargs = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where or cls.__name__}: missing key {name!r}")
            continue
        kwargs[name] = _coerce(data[name], hints[name], key)
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError:
            raise
        except (ValueError, AssertionError) as e:
            raise ConfigError(f"{where or cls.__name__}: {e}") from None
    return obj
