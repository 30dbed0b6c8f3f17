"""Bad command-line input is refused with one line and exit code 2, before anything
is computed or written: no traceback, no half-written run folder."""

from __future__ import annotations

import os

import pytest

from mapoca_jax import render

HAVE_JAXMARL = True
try:
    import jaxmarl  # noqa: F401
except ImportError:
    HAVE_JAXMARL = False


def refused(capsys, main, argv: list[str]) -> str:
    """``main(argv)`` exits with code 2 and one line on stderr; that line."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("flag", ["--fps", "--max-frames"])
@pytest.mark.parametrize("value", ["0", "-3"])
def test_render_refuses_counts_below_one(tmp_path, capsys, flag, value):
    out = str(tmp_path / "x.gif")
    err = refused(capsys, render.main, ["--env", "baton_pass", flag, value, "--out", out])
    assert flag in err and "at least 1" in err
    assert not os.path.exists(out)


@pytest.mark.skipif(not HAVE_JAXMARL, reason="jaxmarl is not installed")
def test_render_refuses_an_environment_without_renderer(tmp_path, capsys):
    out = str(tmp_path / "x.gif")
    err = refused(capsys, render.main, ["--env", "jaxmarl:MPE_simple_spread_v3", "--out", out])
    assert "no renderer" in err
    assert not os.path.exists(out)
