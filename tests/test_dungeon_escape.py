"""Dungeon Escape: the draw of a fresh episode."""

import jax
import numpy as np
import pytest

from mapoca_jax import envs


def _chi2(counts: np.ndarray) -> float:
    """Pearson's statistic of ``counts`` against equal cells."""
    expected = counts.sum() / counts.size
    return float(np.sum((counts - expected) ** 2 / expected))


@pytest.mark.parametrize("impl", ["unsafe_rbg", "threefry2x32"])
def test_reset_draws_every_spawn_cell_and_speed_uniformly(impl):
    """Agents spawn uniformly over the two left-most columns, dragons over the two
    middle ones, every coordinate independently; the speed is uniform on its range."""
    env = envs.make("dungeon_escape", num_chasers=1)  # two dragons
    S, A, D, n = env.params.size, env.num_agents, env.num_dragons, 6000
    keys = jax.random.split(jax.random.key(11, impl=impl), n)
    states = jax.jit(jax.vmap(lambda k: env.reset(k)[0]))(keys)
    agents, dragons = np.asarray(states.agent_pos), np.asarray(states.dragon_pos)
    speed = np.asarray(states.dragon_speed)
    mid = S // 2
    assert np.all(np.isin(agents[..., 0], [0, 1])) and np.all(np.isin(dragons[..., 0], [mid - 1, mid]))
    assert agents[..., 1].min() == 0 and agents[..., 1].max() == S - 1
    # Each agent's and dragon's cell over its 2 x S cells (13 dof: 0.999 quantile 34.5).
    for pos, x0 in [(agents[:, i], 0) for i in range(A)] + [(dragons[:, j], mid - 1) for j in range(D)]:
        counts = np.bincount((pos[:, 0] - x0) * S + pos[:, 1], minlength=2 * S)
        assert _chi2(counts) < 34.5, counts
    # Two agents' rows jointly uniform over S x S (48 dof: 0.999 quantile 84.0).
    assert _chi2(np.bincount(agents[:, 0, 1] * S + agents[:, 1, 1], minlength=S * S)) < 84.0
    lo, hi = env.params.dragon_speed_min, env.params.dragon_speed_max
    assert np.all((speed >= lo) & (speed <= hi))
    # The speed's deciles (9 dof: 0.999 quantile 27.9).
    assert _chi2(np.bincount(((speed - lo) / (hi - lo) * 10).astype(int), minlength=10)) < 27.9
