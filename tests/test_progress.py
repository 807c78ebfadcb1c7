"""bundlewarp.progress: bars only on a terminal, one switch silences bars, stage lines and Warp's
start-up lines, and Warp's lines can be sent to stderr."""

import os
import subprocess
import sys

import pytest

from bundlewarp.progress import is_quiet, progress, say, set_quiet


@pytest.fixture
def terminal(monkeypatch):
    monkeypatch.setattr(type(sys.stderr), "isatty", lambda self: True, raising=False)


def test_a_bar_counts_and_shows_figures_on_a_terminal_only(capsys, terminal, monkeypatch):
    with progress(5, "collect point", unit="step") as bar:
        for _ in range(5):
            bar.update()
        bar.set_postfix(loss="1.5e-03")
    err = capsys.readouterr().err
    assert bar.drawn and "collect point" in err and "5/5" in err and "loss=1.5e-03" in err
    with progress(3, "off", enabled=False) as bar:
        bar.update(3)
    assert not bar.drawn and capsys.readouterr().err == ""
    monkeypatch.setattr(type(sys.stderr), "isatty", lambda self: False, raising=False)
    with progress(3, "to a log") as bar:
        bar.update(3)
    assert not bar.drawn and capsys.readouterr().err == ""


def test_set_quiet_silences_bars_and_stage_lines_until_restored(capsys, terminal):
    try:
        set_quiet()
        assert is_quiet()
        say("[data] collecting")
        with progress(2, "quiet") as bar:
            bar.update(2)
        assert not bar.drawn and capsys.readouterr().err == ""
    finally:
        set_quiet(False)
    say("[data] collecting")
    assert capsys.readouterr().err == "[data] collecting\n"
    with pytest.raises(ValueError, match="quiet"):
        set_quiet("yes")
    with pytest.raises(ValueError, match="total"):
        with progress(-1, "bad"):
            pass


def _python(folder, code):
    """Run ``code`` as a script file (Warp kernels need a source file) in a fresh interpreter."""
    script = folder / f"script{len(list(folder.iterdir()))}.py"
    script.write_text(code)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)


def test_warp_start_up_lines_go_to_stderr_or_nowhere(tmp_path):
    launch = ("import warp as wp\n"
              "@wp.kernel\n"
              "def twice(a: wp.array(dtype=float)):\n"
              "    a[wp.tid()] = 2.0 * a[wp.tid()]\n"
              "wp.init(); wp.launch(twice, 3, inputs=[wp.ones(3, dtype=float, device='cpu')], device='cpu')\n")
    default = _python(tmp_path, launch)
    assert "Warp" in default.stdout  # Warp's own default: its banner on stdout
    routed = _python(tmp_path, "from bundlewarp.progress import warp_to_stderr; warp_to_stderr()\n" + launch)
    assert routed.returncode == 0 and routed.stdout == ""
    assert "initialized" in routed.stderr and "load on device" in routed.stderr
    quiet = _python(tmp_path, "from bundlewarp.progress import set_quiet; set_quiet()\n" + launch)
    assert quiet.returncode == 0 and quiet.stdout == ""
    assert "initialized" not in quiet.stderr and "load on device" not in quiet.stderr
