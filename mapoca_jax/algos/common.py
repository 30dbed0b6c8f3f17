"""Temporary re-exports of :mod:`mapoca_jax.algos.base` and
:mod:`mapoca_jax.algos.losses` (the former ``common``), for the modules that
still import from here; import from ``base`` / ``losses`` instead."""

from mapoca_jax.algos.base import Algorithm, HParams, Trajectory
from mapoca_jax.algos.losses import (
    group_return,
    lambda_returns,
    log_prob_and_entropy,
    masked_mean,
    normalize,
    ppo_policy_loss,
    sample_categorical,
)

__all__ = [
    "Algorithm",
    "HParams",
    "Trajectory",
    "group_return",
    "lambda_returns",
    "log_prob_and_entropy",
    "masked_mean",
    "normalize",
    "ppo_policy_loss",
    "sample_categorical",
]
