import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYTHONHASHSEED", "0")


import pytest  # noqa: E402  (after MUJOCO_GL: MuJoCo reads it on first import)


@pytest.fixture(scope="module")
def sims():
    """A box in the simple and in the complex scene (``PerceptionSim`` each), for perception tests."""
    from karl.objects import primitive_object
    from karl.perception.evaluate import PerceptionSim

    box = primitive_object("box")
    s, c = PerceptionSim(box), PerceptionSim(box, scene="complex")
    yield s, c
    s.close()
    c.close()
