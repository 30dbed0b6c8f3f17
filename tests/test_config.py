"""TrainConfig's declaration: the hyperparameters, flags and columns derive from it."""

import dataclasses

import jax.numpy as jnp
import pytest

from mapoca_jax import cli, plot, sweep
from mapoca_jax.config import HPARAM_NAMES, HPARAM_SHORT, HParams, TrainConfig
from mapoca_jax.train import build_parser


def test_the_hyperparameters_are_declared_once():
    assert HPARAM_NAMES == ("learning_rate", "ent_coef", "clip_eps", "gamma", "gae_lambda", "vf_coef")
    assert tuple(HParams.__dataclass_fields__) == HPARAM_NAMES
    hp = TrainConfig(learning_rate=3e-4).hparams()
    assert hp.learning_rate.dtype == jnp.float32 and float(hp.learning_rate) == jnp.float32(3e-4)
    assert plot.HPARAM_COLUMNS == HPARAM_NAMES and HPARAM_SHORT == {"learning_rate": "lr"}
    assert sweep.hparam_flags("learning_rate") == ("--lr", "--learning-rate")
    assert sweep.hparam_flags("gamma") == ("--gamma",)


def test_every_field_has_a_flag_with_its_help():
    actions = {a.dest: a for a in build_parser()._actions}
    for field in dataclasses.fields(TrainConfig):
        dest = "env_kw" if field.name == "env_kwargs" else field.name
        assert actions[dest].help and "{" not in actions[dest].help, field.name
    assert cli.flag("num_envs") == "--num-envs"
    assert "dungeon_escape" in actions["env"].help and "mapoca" in actions["algo"].help


def test_seeds_are_what_prng_key_takes():
    for seed in (0, 2**32 - 1):
        TrainConfig(seed=seed).validate()
    for seed in (-1, 2**32, 2**64):  # 2**32 would train bitwise the run of seed 0
        with pytest.raises(ValueError, match=r"seed must be in \[0, 2\*\*32\)"):
            TrainConfig(seed=seed).validate()
