"""Shared by the tests that train: flags from a dict, a ``python -m
mapoca_jax.train`` child process, and the check of a one-line refusal."""

import os
import subprocess
import sys


def flags(values: dict) -> list[str]:
    """``{"num_envs": 8}`` -> ``["--num-envs=8"]``."""
    return [f"--{k.replace('_', '-')}={v}" for k, v in values.items()]


def train_process(
    args: list[str], cache: str, devices: int | None = None, module: str = "mapoca_jax.train"
) -> subprocess.Popen:
    """A quiet ``python -m MODULE`` training process with compile cache ``cache``
    and, if given, ``devices`` forced CPU devices."""
    env = {**os.environ, "MAPOCA_JAX_COMPILE_CACHE": cache}
    if devices is not None:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return subprocess.Popen(
        [sys.executable, "-m", module, "--quiet", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def train_fails_with(capsys, argv: list[str], message: str, code: int = 2) -> str:
    """``python -m mapoca_jax.train ARGV`` in this process exits with ``code`` and
    one line of stderr holding ``message`` (no traceback); returns that line."""
    import pytest

    from mapoca_jax.train import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == code, err
    assert message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err
