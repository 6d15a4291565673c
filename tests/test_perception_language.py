"""Target from language: names, aliases, fuzzy matching, clear errors."""

import pytest

from karl.errors import KarlError
from karl.perception.language import AmbiguousTargetError, UnknownTargetError, known_objects, resolve_target

CATALOG = {
    "milk carton": ("milk", "carton of milk"),
    "juice carton": ("juice box",),
    "coffee cup": ("mug", "cup"),
    "soda can": (),
    "box": (),
}


@pytest.mark.parametrize(
    "text, name",
    [
        ("robot, grab that milk carton", "milk carton"),
        ("coffee cup", "coffee cup"),
        ("Please pick up the MUG!", "coffee cup"),
        ("grab the coffe cup", "coffee cup"),  # typo
        ("get me the cofee mug", "coffee cup"),
        ("grab the milk", "milk carton"),
        ("grab the soda can", "soda can"),  # "can" is also a command word
        ("fetch the juice box", "juice carton"),  # longest phrase beats "box"
        ("box", "box"),
    ],
)
def test_resolves_names_aliases_and_typos(text, name):
    assert resolve_target(text, CATALOG) == name


def test_ambiguous_request_lists_candidates():
    with pytest.raises(AmbiguousTargetError) as e:
        resolve_target("grab the carton", CATALOG)
    assert e.value.candidates == ["juice carton", "milk carton"]
    assert "juice carton" in str(e.value) and "milk carton" in str(e.value)
    assert isinstance(e.value, KarlError)


def test_unknown_request_lists_known_objects():
    with pytest.raises(UnknownTargetError) as e:
        resolve_target("robot, grab that banana", CATALOG)
    for n in CATALOG:
        assert n in str(e.value)
    with pytest.raises(UnknownTargetError):
        resolve_target("   ", CATALOG)


def test_plain_name_lists_and_the_default_catalog():
    assert resolve_target("grab the cylinder", ["box", "cylinder", "sphere"]) == "cylinder"
    k = known_objects()
    assert {"box", "cylinder", "sphere"} <= set(k)
    with pytest.raises(KarlError):
        resolve_target("box", {})
