"""Rows of metrics: every metric an update returns becomes a column."""

import math

import numpy as np

from mapoca_jax import logger


def _raw(**metrics):
    base = {
        "episodes": [2.0, 0.0],
        "return_sum": [3.0, 0.0],
        "length_sum": [10.0, 0.0],
        "success_sum": [1.0, 0.0],
    }
    return {k: np.asarray(v) for k, v in {**base, "key_sum": [4.0, 0.0], **metrics}.items()}


def test_every_metric_is_a_column_in_a_stable_order():
    raw = _raw(
        loss=[1.0, 1.0], zeta=[5.0, 6.0], entropy=[1.5, 1.4], policy_loss=[0.1, 0.2], value_loss=[2.0, 2.0]
    )
    rows = logger.summarize(raw, ("success", "key"))
    assert list(rows[0]) == [
        "episodes", "episode_return", "episode_length", "success_rate", "key_per_episode",
        "loss", "policy_loss", "value_loss", "entropy", "zeta",
    ]  # fmt: skip
    assert rows[0]["episode_return"] == 1.5 and rows[0]["key_per_episode"] == 2.0 and rows[1]["zeta"] == 6.0
    assert math.isnan(rows[1]["episode_return"])  # no episode ended


def test_chunk_rows_count_updates_and_steps():
    rows = logger.chunk_rows(_raw(entropy=[1.0, 1.0]), ("success", "key"), 4, 128, 1.5, 100.0)
    assert [(r["update"], r["env_steps"]) for r in rows] == [(5, 640), (6, 768)]
    assert logger.tensorboard_keys(rows[0]) == [
        "episode_return", "success_rate", "episode_length", "entropy", "steps_per_second",
    ]  # fmt: skip
