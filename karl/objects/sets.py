"""Named object sets: what to train on and what to hold out.

============  =====================================================================
set           members
============  =====================================================================
builtin       the six everyday built-ins (:data:`karl.objects.builtin.BUILTIN_OBJECTS`)
procedural    the procedural training set (:data:`karl.objects.procedural.TRAIN_SET`, 12)
train         builtin + procedural: the training distribution
heldout       the held-out procedural shapes (:data:`karl.objects.procedural.HELDOUT_SET`, 6)
all           train + heldout
============  =====================================================================

:func:`resolve_objects` turns a set name, an object name/alias, or a comma-separated mix of
them into registry names.  Held-out objects are never members of ``train`` (checked when this
module is imported, and by the tests).
"""

from __future__ import annotations

from pathlib import Path

from karl.errors import UnknownNameError
from karl.objects.registry import PRIMITIVES, find_object, known_names, normalize_name

SET_NAMES = ("builtin", "procedural", "train", "heldout", "all")


def object_sets() -> dict[str, tuple[str, ...]]:
    """Every named set → its member names, in a fixed order (the recipes' tables, not the disk)."""
    from karl.objects.builtin import BUILTIN_OBJECTS
    from karl.objects.procedural import HELDOUT_SET, TRAIN_SET

    builtin = tuple(r.name for r in BUILTIN_OBJECTS)
    procedural, heldout = tuple(r.name for r in TRAIN_SET), tuple(r.name for r in HELDOUT_SET)
    train = builtin + procedural
    return {
        "builtin": builtin,
        "procedural": procedural,
        "train": train,
        "heldout": heldout,
        "all": train + heldout,
    }


def resolve_objects(spec: str, registry: Path | str | None = None) -> list[str]:
    """Registry names for ``spec``: a set name, an object name/alias, or a comma-separated mix.

    Names are resolved case-insensitively (``_``/``-`` as spaces) and returned once each, in
    order; a primitive (``box``, ``cylinder``, ``sphere``) resolves to itself.

    Args:
        spec: e.g. ``"train"``, ``"heldout"``, ``"mug"``, ``"builtin, proc box 0"``.
        registry: user registry folder (see :func:`karl.objects.user_registry_dir`).
    Raises:
        UnknownNameError: an item is neither a set nor a known object (lists both), or a set
            member is missing from the registry (its assets were not generated).
    """
    sets = object_sets()
    items = [normalize_name(s) for s in spec.split(",")]
    if not any(items):
        raise UnknownNameError("object or object set", spec, [*SET_NAMES, *known_names(registry)])
    out: list[str] = []
    for item in items:
        if not item:
            continue
        if item in sets:
            names = [_canonical(n, registry) for n in sets[item]]
        else:
            try:
                names = [_canonical(item, registry)]
            except UnknownNameError:
                known = [*SET_NAMES, *known_names(registry)]
                raise UnknownNameError("object or object set", item, known) from None
        out += [n for n in names if n not in out]
    return out


def _canonical(name: str, registry: Path | str | None) -> str:
    key = normalize_name(name)
    return key if key in PRIMITIVES else find_object(key, registry).name


def _check_disjoint() -> None:
    sets = object_sets()
    leaked = set(sets["heldout"]) & set(sets["train"])
    if leaked:  # pragma: no cover - a programming error in the set tables
        raise RuntimeError(f"held-out objects in the training set: {sorted(leaked)}")


_check_disjoint()
