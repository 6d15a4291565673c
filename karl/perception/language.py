"""Target from language: "robot, grab that milk carton" → a registry object name.

Grounding DINO's role in the paper is to find the requested object in the image from free text.
Here the text is matched against the known object names and aliases (the registry's, or the
primitives'), then the detector takes that object's mask from segmentation.

Matching, in order:

1. the request is lower-cased, punctuation removed, and command words ("robot", "grab", "that",
   "please", ...) dropped;
2. **exact phrase**: a name or alias occurring as a whole-word phrase in the request; the
   longest such phrase wins ("coffee cup" beats "cup");
3. **partial**: every remaining word belongs to one name ("the carton" → "milk carton");
4. **fuzzy**: ``difflib`` similarity of the remaining words (and of each word window) to every
   name/alias, accepted above ``cutoff``.

Two different objects tied on the best match → :class:`AmbiguousTargetError`; nothing close
enough → :class:`UnknownTargetError`.  Both list the candidates.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterable, Mapping, Sequence

from karl.errors import KarlError

#: Words of a request that never name an object.
COMMAND_WORDS = frozenset(
    "robot please grab grasp pick up get take fetch bring hand give me the that this those these a an my "
    "your it one object thing item now can could would you will go and to for over there here catch hold "
    "lift find track follow let us".split()
)

#: Similarity (difflib ratio) below which a fuzzy match is rejected.
FUZZY_CUTOFF = 0.75
#: Best and runner-up (different objects) closer than this are ambiguous.
AMBIGUITY_MARGIN = 0.05


class UnknownTargetError(KarlError):
    """The request names no known object."""

    def __init__(self, text: str, candidates: Sequence[str]) -> None:
        self.text = text
        self.candidates = sorted(candidates)
        super().__init__(f"no known object in {text!r}; known objects: {', '.join(self.candidates)}")


class AmbiguousTargetError(KarlError):
    """The request matches several objects equally well."""

    def __init__(self, text: str, candidates: Sequence[str]) -> None:
        self.text = text
        self.candidates = sorted(candidates)
        super().__init__(
            f"{text!r} is ambiguous: it could be {', '.join(repr(c) for c in self.candidates)}; "
            "name one of them"
        )


def _normalise(s: str) -> str:
    return " ".join(re.sub(r"[^a-z0-9]+", " ", s.lower().replace("_", " ").replace("-", " ")).split())


def _catalog(known: Mapping[str, Iterable[str]] | Iterable[str]) -> dict[str, set[str]]:
    """name → normalised phrases (the name itself plus its aliases)."""
    items = known.items() if isinstance(known, Mapping) else ((n, ()) for n in known)
    out: dict[str, set[str]] = {}
    for name, aliases in items:
        phrases = {_normalise(name)} | {_normalise(a) for a in aliases}
        out[name] = {p for p in phrases if p}
    if not out:
        raise KarlError("resolve_target: the list of known objects is empty")
    return out


def resolve_target(
    text: str, known: Mapping[str, Iterable[str]] | Iterable[str], *, cutoff: float = FUZZY_CUTOFF
) -> str:
    """The object name a request refers to.

    Args:
        text: the request, e.g. ``"robot, grab that milk carton"`` or ``"coffee cup"``.
        known: object names with their aliases (``{"milk carton": ["milk", "carton"], ...}``),
            or just names.
        cutoff: fuzzy similarity needed (0–1).
    Returns:
        The matching key of ``known``.
    Raises:
        UnknownTargetError: no name or alias is close enough (lists all names).
        AmbiguousTargetError: several objects match equally well (lists them).
    """
    cat = _catalog(known)
    norm = _normalise(text)
    words = norm.split()
    if not words:
        raise UnknownTargetError(text, list(cat))
    padded = f" {norm} "
    # 2. exact whole-word phrases (command words included: a name may contain "cup of ..." etc.)
    hits: dict[str, int] = {}
    for name, phrases in cat.items():
        for p in phrases:
            if f" {p} " in padded:
                hits[name] = max(hits.get(name, 0), len(p))
    if hits:
        best = max(hits.values())
        top = [n for n, v in hits.items() if v == best]
        if len(top) > 1:
            raise AmbiguousTargetError(text, top)
        return top[0]
    content = [w for w in words if w not in COMMAND_WORDS] or words
    # 2b. partial names: every content word is a word of some phrase ("the carton" → "milk carton")
    partial = [n for n, phrases in cat.items() if any(set(content) <= set(p.split()) for p in phrases)]
    if len(partial) == 1:
        return partial[0]
    if len(partial) > 1:
        raise AmbiguousTargetError(text, partial)
    # 3. fuzzy: compare the content words and every window of them with every phrase
    windows = {
        " ".join(content[i:j])
        for i in range(len(content))
        for j in range(i + 1, min(len(content), i + 4) + 1)
    }
    scores: dict[str, float] = {}
    for name, phrases in cat.items():
        s = 0.0
        for p in phrases:
            for w in windows:
                s = max(s, difflib.SequenceMatcher(None, w, p).ratio())
        scores[name] = s
    ranked = sorted(scores.items(), key=lambda kv: -kv[1])
    best_name, best = ranked[0]
    if best < cutoff:
        close = [n for n, s in ranked[:3] if s >= 0.5]
        raise _unknown_with_hint(text, list(cat), close)
    tied = [n for n, s in ranked if best - s < AMBIGUITY_MARGIN]
    if len(tied) > 1:
        raise AmbiguousTargetError(text, tied)
    return best_name


def _unknown_with_hint(text: str, names: list[str], close: list[str]) -> UnknownTargetError:
    err = UnknownTargetError(text, names)
    if close:
        err.args = (f"{err.args[0]}. Closest: {', '.join(repr(c) for c in close)}",)
    return err


def known_objects(registry=None) -> dict[str, tuple[str, ...]]:
    """Names → aliases of every object karl can load: the primitives plus the object registry's
    entries (:func:`karl.objects.list_objects`; ``registry`` = its folder, default as there)."""
    from karl.objects import PRIMITIVES, list_objects

    out: dict[str, tuple[str, ...]] = {p: () for p in PRIMITIVES}
    for entry in list_objects(registry):
        out[entry.name] = tuple(entry.meta.aliases)
    return out
