"""`karl run --viewer`: without a display it says so in one line, before any simulation work."""

import pytest
from typer.testing import CliRunner

from karl.pipeline.run import run_episode
from karl.pipeline.viewer import ViewerUnavailableError, check_display
from karl_cli.main import app


@pytest.fixture
def no_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


def test_no_display_is_one_line(no_display):
    with pytest.raises(ViewerUnavailableError, match="needs a display") as e:
        check_display()
    assert "\n" not in str(e.value)


def test_run_stops_before_simulating(no_display, monkeypatch):
    import karl.task.env as env_module

    def boom(*a, **k):
        raise AssertionError("the env was built before the display check")

    monkeypatch.setattr(env_module.BatchedEnv, "__init__", boom)
    with pytest.raises(ViewerUnavailableError):
        run_episode("soda can", viewer=True, video=False)


def test_cli_viewer_without_display(no_display, tmp_path):
    r = CliRunner().invoke(app, ["run", "--viewer", "--no-video", "--perception", "oracle", "--out", str(tmp_path)])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "needs a display" in lines[0]


def test_unreachable_display_is_one_line(monkeypatch):
    """A display that is set but cannot be opened (no X server there): GLFW's failure, in one line."""
    monkeypatch.setenv("DISPLAY", ":987")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ViewerUnavailableError, match="cannot open a window on display ':987'") as e:
        check_display()
    assert "\n" not in str(e.value)
