"""Dungeon Escape: the draw of a fresh episode, the easy variant frozen, the hard
variant's rules and its random and scripted reference policies."""

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mapoca_jax import envs
from mapoca_jax.envs.dungeon_escape import DungeonState, episode_outcomes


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


# -- the easy variant is frozen ------------------------------------------------------


def _fingerprint(env, n_envs: int = 32, n_steps: int = 150) -> tuple[str, float, float]:
    """A checksum of ``n_steps`` uniformly random steps in each of ``n_envs``
    environments, played with the task's own ``_reset`` / ``_transition`` /
    ``_observe`` (restarting an episode where it ends) from a fixed threefry key:
    every observation, active mask, reward, termination, sacrifice, key pickup,
    agent and dragon cell and dragon speed goes into it. Also returns the summed
    group reward and sacrifices, to show what the steps covered."""
    k_first, k_steps, k_act = jax.random.split(jax.random.key(2024, impl="threefry2x32"), 3)
    keys = jax.random.split(k_steps, (n_steps, 2, n_envs))  # [T, (step, reset), B]
    actions = jax.random.randint(k_act, (n_steps, n_envs, env.num_agents), 0, env.num_actions)

    def body(state, keys_and_actions):
        k, a = keys_and_actions
        tr = jax.vmap(env._transition)(k[0], state, a)
        obs, active, _ = jax.vmap(env._observe)(tr.state)
        done = tr.terminated | (tr.state.time >= env.max_steps)  # [B]
        fresh = jax.vmap(env._reset)(k[1])
        pick = lambda f, s: jnp.where(done.reshape(done.shape + (1,) * (s.ndim - 1)), f, s)
        state = jax.tree.map(pick, fresh, tr.state)
        info = tr.info
        seen = (obs, active, tr.group_reward, tr.terminated, info["sacrifices"], info["key_picked"])
        return state, seen + (state.agent_pos, state.dragon_pos, state.dragon_speed)

    play = jax.jit(lambda s0, ks, acts: jax.lax.scan(body, s0, (ks, acts))[1])
    outs = play(jax.vmap(env._reset)(jax.random.split(k_first, n_envs)), keys, actions)
    digest = hashlib.sha256()
    for leaf in outs:
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()[:16], float(np.sum(outs[2])), float(np.sum(outs[4]))


def fingerprints(variants: list[dict]) -> list:
    """``_fingerprint`` of each variant of the easy task (JSON in and out)."""
    return [list(_fingerprint(envs.make("dungeon_escape", **overrides))) for overrides in variants]


def test_easy_variant_unchanged():
    """The easy variant's episodes and observations are bitwise those of the version
    before the hard variant was rescaled: the expected checksums (and the 4 wins
    and 45 sacrifices they cover in the default) were computed by ``_fingerprint`` from that
    version's module, compiled at XLA's default optimisation level (as here). A
    change to its rules, its random draws or its observation changes them."""
    from training_processes import at_default_optimisation

    variants = [{}, {"num_chasers": 1}]
    expected = [["199aed2d4430dcd2", 4.0, 45.0], ["b5e6a9743c248c76", 0.0, 40.0]]
    assert at_default_optimisation("test_dungeon_escape", "fingerprints", variants) == expected


# -- the hard variant ----------------------------------------------------------------


def _hard_state(env, agents, dragons, *, has_key=None, key_pos=None, dragon_alive=None):
    """A hand-made state of the hard variant: agent cells ``[A, 2]``, dragon cells
    ``[D, 2]``; the key lies on ``key_pos`` when given."""
    A, D = env.num_agents, env.num_dragons
    return DungeonState(
        agent_pos=jnp.asarray(agents, jnp.int32),
        alive=jnp.ones((A,), bool),
        has_key=jnp.zeros((A,), bool) if has_key is None else jnp.asarray(has_key, bool),
        dragon_pos=jnp.asarray(dragons, jnp.int32),
        dragon_alive=jnp.ones((D,), bool) if dragon_alive is None else jnp.asarray(dragon_alive, bool),
        dragon_speed=jnp.asarray(env.params.dragon_speed_min, jnp.float32),
        key_pos=jnp.zeros((2,), jnp.int32) if key_pos is None else jnp.asarray(key_pos, jnp.int32),
        key_on_ground=jnp.asarray(key_pos is not None),
        time=jnp.zeros((), jnp.int32),
    )


def test_hard_defaults():
    env = envs.make("dungeon_escape_hard")
    p = env.params
    assert (env.num_agents, env.num_dragons, p.size, env.obs_dim) == (5, 3, 9, 39)
    assert (p.dragon_speed_min, p.dragon_speed_max, p.max_steps, p.one_sacrifice) == (0.1, 0.1, 300, True)
    assert p.chasers_far and not envs.make("dungeon_escape").params.chasers_far


def test_hard_chasers_start_near_the_far_corners_and_the_rest_is_drawn_as_before():
    """With ``chasers_far`` the chasers start at (size - 3, 1) and (size - 3, size - 2),
    as the original's start at the far side of the room; the agents, the key dragon
    and the speed come from the same draws as without it."""
    far, near = envs.make("dungeon_escape_hard"), envs.make("dungeon_escape_hard", chasers_far=False)
    keys = jax.random.split(jax.random.key(3), 500)
    a = jax.jit(jax.vmap(lambda k: far.reset(k)[0]))(keys)
    b = jax.jit(jax.vmap(lambda k: near.reset(k)[0]))(keys)
    np.testing.assert_array_equal(
        np.asarray(a.dragon_pos[:, 1:]), np.broadcast_to([[6, 1], [6, 7]], (500, 2, 2))
    )
    np.testing.assert_array_equal(np.asarray(a.dragon_pos[:, 0]), np.asarray(b.dragon_pos[:, 0]))
    np.testing.assert_array_equal(np.asarray(a.agent_pos), np.asarray(b.agent_pos))
    assert len({tuple(x) for x in np.asarray(b.dragon_pos[:, 1])}) > 10  # without it: anywhere in the middle


def test_hard_dragons_move_a_tenth_of_the_steps():
    """Every dragon moves one cell with probability 0.1 per step, along one axis."""
    env = envs.make("dungeon_escape_hard")
    # Agents parked in the bottom-left corner, no-ops; the dragons far from them.
    state = _hard_state(env, [[0, 0]] * 5, [[4, 4], [4, 8], [7, 7]])
    n = 20_000
    step = jax.jit(jax.vmap(lambda k: env._transition(k, state, jnp.zeros((5,), jnp.int32)).state.dragon_pos))
    moved = np.abs(np.asarray(step(jax.random.split(jax.random.key(5), n))) - np.asarray(state.dragon_pos))
    assert np.all(moved.sum(-1) <= 1)
    share = moved.sum(-1).mean(0)  # [D]
    assert np.all(np.abs(share - 0.1) < 4 * np.sqrt(0.1 * 0.9 / n)), share  # 4 standard errors


def test_hard_contact_rules():
    """Killing the key dragon drops the key where it stood; a chaser kills and
    survives; the key holder's death ends the episode with 0."""
    env = envs.make("dungeon_escape_hard")
    transition = jax.jit(env._transition)
    key = jax.random.key(0)
    RIGHT, NOOP = 4, 0
    far = [[0, 0]] * 3
    state = _hard_state(env, [[3, 4], [1, 7]] + far, [[4, 4], [2, 7], [8, 0]])
    tr = transition(key, state, jnp.asarray([RIGHT, RIGHT, NOOP, NOOP, NOOP], jnp.int32))
    s = tr.state
    assert np.array_equal(np.asarray(s.alive), [False, False, True, True, True])
    assert np.array_equal(np.asarray(s.dragon_alive), [False, True, True])
    assert bool(s.key_on_ground) and np.array_equal(np.asarray(s.key_pos), [4, 4])
    assert float(tr.info["sacrifices"]) == 1.0 and not bool(tr.terminated)
    # The holder walks into a chaser: the episode fails although four agents live.
    state = _hard_state(env, [[3, 2]] + [[0, 8]] * 4, [[4, 4], [4, 2], [8, 0]], has_key=[1, 0, 0, 0, 0])
    state = state.replace(dragon_alive=jnp.asarray([False, True, True]))
    tr = transition(key, state, jnp.asarray([RIGHT, NOOP, NOOP, NOOP, NOOP], jnp.int32))
    assert bool(tr.terminated) and float(tr.group_reward) == 0.0 and int(tr.state.alive.sum()) == 4


@pytest.mark.parametrize("one_sacrifice", [True, False])
def test_several_agents_on_the_key_dragon_at_once(one_sacrifice):
    """In the original the first touch removes the key dragon, so one agent dies
    and the next one finds the key: with ``one_sacrifice`` (the hard variant's
    default) only the lowest slot of several agents stepping onto it dies, and the
    other picks up the key in the same step. Without it (the easy variant's rule)
    every agent on its cell dies. A chaser kills every agent on its cell either way."""
    env = envs.make("dungeon_escape_hard", one_sacrifice=one_sacrifice)
    RIGHT, LEFT, NOOP = 4, 3, 0
    # Agents 1 and 3 step onto the key dragon at (4, 4); agents 0 and 2 onto a chaser at (2, 7).
    state = _hard_state(env, [[1, 7], [3, 4], [3, 7], [5, 4], [0, 0]], [[4, 4], [2, 7], [8, 0]])
    actions = jnp.asarray([RIGHT, RIGHT, LEFT, LEFT, NOOP], jnp.int32)
    tr = jax.jit(env._transition)(jax.random.key(0), state, actions)
    alive, has_key = np.asarray(tr.state.alive), np.asarray(tr.state.has_key)
    assert float(tr.info["sacrifices"]) == 1.0 and not bool(tr.state.dragon_alive[0])
    if one_sacrifice:
        assert alive.tolist() == [False, False, False, True, True]
        assert has_key.tolist() == [False, False, False, True, False] and not bool(tr.state.key_on_ground)
        assert float(tr.info["key_picked"]) == 1.0 and not bool(tr.terminated)
    else:
        assert alive.tolist() == [False, False, False, False, True]
        assert not has_key.any() and bool(tr.state.key_on_ground)
    assert envs.make("dungeon_escape_hard").params.one_sacrifice
    assert not envs.make("dungeon_escape").params.one_sacrifice


def test_hard_scripted_policy_escapes():
    """The full-state scripted policy wins at least 90% of the hard episodes (98.2%
    over 2048); every episode it plays kills the key dragon."""
    env = envs.make("dungeon_escape_hard")
    out = jax.jit(episode_outcomes, static_argnums=(0, 2, 3))(env, jax.random.key(1), 256, True)
    assert float(np.mean(out["success"])) >= 0.9
    assert float(np.mean(out["sacrificed"])) >= 0.98
    assert not np.any(out["truncated"])


def test_hard_random_policy_sacrifices():
    """Uniformly random actions kill the key dragon in a fair share of the hard
    episodes (32.9% over 2048; 10% is the floor), and seldom win (0.8%)."""
    env = envs.make("dungeon_escape_hard")
    out = jax.jit(episode_outcomes, static_argnums=(0, 2, 3))(env, jax.random.key(1), 1024, False)
    assert float(np.mean(out["sacrificed"])) >= 0.2
    assert float(np.mean(out["success"])) < 0.05
    lengths = np.asarray(out["length"])
    assert lengths.mean() > 30 and lengths.max() < env.max_steps
