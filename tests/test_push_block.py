"""Collaborative Push Block: API contract, pushing rules, scoring, auto-reset."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapoca_jax import envs
from mapoca_jax.envs.push_block import PushBlockState, heuristic_actions

NOOP, UP, DOWN, LEFT, RIGHT = range(5)
FAST = settings(max_examples=10, deadline=None)


@functools.cache
def make(**overrides):
    """One env per parameter set, so that its compiled functions below are reused."""
    return envs.make("push_block", **overrides)


@functools.cache
def jitted(env, name):
    return jax.jit(getattr(env, name))


def state_of(env, agents, blocks, alive=None, time=0):
    """A hand-made state: agent cells ``[A, 2]``, block cells ``[K, 2]``, blocks at rest."""
    K = env.num_blocks
    return PushBlockState(
        agent_pos=jnp.asarray(agents, jnp.int32),
        block_pos=jnp.asarray(blocks, jnp.int32),
        block_alive=jnp.ones((K,), bool) if alive is None else jnp.asarray(alive, bool),
        time=jnp.asarray(time, jnp.int32),
        push_dir=jnp.zeros((K,), jnp.int32),
        momentum=jnp.zeros((K,), jnp.int32),
    )


def one_block(kind, **kw):
    """An env with a single block of the given need (1, 2 or 3)."""
    counts = {"num_small": 0, "num_large": 0, "num_very_large": 0}
    counts[("num_small", "num_large", "num_very_large")[kind - 1]] = 1
    return make(**counts, **kw)


def step(env, state, actions):
    return jitted(env, "_transition")(jax.random.PRNGKey(0), state, jnp.asarray(actions, jnp.int32))


# -- construction --------------------------------------------------------------------


def test_defaults_and_registry():
    env = make()
    assert "push_block" in envs.names()
    assert (env.num_agents, env.num_blocks, env.num_actions, env.obs_dim) == (3, 6, 5, 28)
    assert env.total_value == 12
    assert np.array_equal(np.asarray(env.block_need), [1, 1, 2, 2, 3, 3])


@pytest.mark.parametrize(
    "overrides",
    [
        {"num_agents": 1},  # very large blocks need 2
        {"num_agents": 2, "push": "together"},  # ... 3 pushing at once
        {"num_agents": 1, "num_very_large": 0, "push": "together"},  # large blocks 2 at once
        {"push": "physics"},
        {"far_margin": 0},
        {"far_margin": 5},
        {"size": 5, "far_margin": 2},  # 6 blocks, 3 spawn cells
        {"num_small": 0, "num_large": 0, "num_very_large": 0},
        {"size": 4},
        {"num_small": 20},  # more blocks than spawn cells
        {"view_radius": 0},
        {"max_steps": 0},
        {"time_penalty": -1.0},
        {"num_small": -1},
    ],
)
def test_invalid_params_raise(overrides):
    with pytest.raises(ValueError):
        envs.make("push_block", **overrides)


# -- jit, vmap, contract under random play ------------------------------------------------


def test_jit_and_vmap_match_single_env():
    env = make()
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    states, ts = jax.jit(jax.vmap(env.reset))(keys)
    assert ts.obs.shape == (4, 3, env.obs_dim)
    actions = jax.random.randint(jax.random.PRNGKey(4), (4, 3), 0, 5)
    step_keys = jax.random.split(jax.random.PRNGKey(5), 4)
    states2, ts2 = jax.jit(jax.vmap(env.step))(step_keys, states, actions)
    for i in range(4):
        s1, t1 = jitted(env, "reset")(keys[i])
        s1, t1 = jitted(env, "step")(step_keys[i], s1, actions[i])
        assert np.array_equal(np.asarray(t1.obs), np.asarray(ts2.obs[i]))
        assert np.array_equal(np.asarray(s1.agent_pos), np.asarray(states2.agent_pos[i]))
        assert np.array_equal(np.asarray(s1.block_pos), np.asarray(states2.block_pos[i]))


@functools.cache
def _rollout_fn(env, n_envs, n_steps):
    """Random actions, vmapped envs, scanned steps -> (states, timesteps) stacked [T, B]."""

    def run(key):
        k0, key = jax.random.split(key)
        state, ts0 = env.reset(k0)

        def body(state, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (env.num_agents,), 0, env.num_actions)
            state, ts = env.step(ks, state, a)
            return state, (state, ts)

        _, out = jax.lax.scan(body, state, jax.random.split(key, n_steps))
        return ts0, out

    return jax.jit(lambda key: jax.vmap(run, out_axes=(0, 1))(jax.random.split(key, n_envs)))


def _rollout(env, seed, n_envs, n_steps):
    return _rollout_fn(env, n_envs, n_steps)(jax.random.PRNGKey(seed))


def _check_random_play(env, seed, n_envs=16, n_steps=150):
    ts0, (states, ts) = _rollout(env, seed, n_envs, n_steps)
    A, D, U, K, S = env.num_agents, env.obs_dim, env.num_actions, env.num_blocks, env.params.size
    T, B = n_steps, n_envs
    # shapes and dtypes: the same as at reset, at every step
    assert ts.obs.shape == (T, B, A, D) and ts.obs.dtype == jnp.float32
    assert ts.final_obs.shape == (T, B, A, D) and ts.final_obs.dtype == jnp.float32
    assert ts.action_mask.shape == (T, B, A, U) and ts.action_mask.dtype == jnp.bool_
    assert ts.active.shape == (T, B, A) and ts.reward.shape == (T, B, A)
    assert ts.group_reward.shape == (T, B) and ts.group_reward.dtype == jnp.float32
    assert ts.terminated.dtype == jnp.bool_ and ts.truncated.dtype == jnp.bool_
    assert ts0.obs.shape == (B, A, D) and set(ts0.info) == set(ts.info) == set(env.info_keys)
    for k in env.info_keys:
        assert ts.info[k].shape == (T, B) and ts.info[k].dtype == jnp.float32
    obs = np.asarray(ts.obs)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(np.asarray(ts.final_obs)))
    assert np.all(np.abs(obs) <= 1.0 + 1e-6)
    assert np.all(np.asarray(ts.active)) and np.all(np.asarray(ts.action_mask))
    # rewards: no individual ones; group = (value scored, an integer in [0, total]) - penalty
    assert np.all(np.asarray(ts.reward) == 0.0)
    scored = np.asarray(ts.group_reward) + env.step_penalty
    assert np.all(scored >= -1e-5) and np.all(scored <= env.total_value + 1e-5)
    assert np.allclose(scored, np.round(scored), atol=1e-4)
    assert np.allclose(scored, np.asarray(ts.info["value_scored"]), atol=1e-4)
    term, trunc = np.asarray(ts.terminated), np.asarray(ts.truncated)
    assert not np.any(term & trunc)
    assert np.array_equal(np.asarray(ts.info["success"]) > 0, term)
    # episode lengths never exceed the limit; truncation exactly at the limit
    time = np.asarray(states.time)
    assert np.all((time >= 0) & (time < env.max_steps))
    length = np.zeros(B, int)
    for t in range(T):
        length += 1
        assert np.all(length <= env.max_steps)
        assert np.array_equal(trunc[t], (length == env.max_steps) & ~term[t])
        length[term[t] | trunc[t]] = 0
    # world invariants: in the grid, one thing per cell, no live block in the goal row
    ap, bp, alive = np.asarray(states.agent_pos), np.asarray(states.block_pos), np.asarray(states.block_alive)
    assert np.all((ap >= 0) & (ap < S)) and np.all((bp >= 0) & (bp < S))
    assert not np.any(alive & (bp[..., 1] == S - 1))
    same_aa = np.all(ap[:, :, :, None] == ap[:, :, None, :], -1) & ~np.eye(A, dtype=bool)
    assert not np.any(same_aa)
    same_ab = np.all(ap[:, :, :, None] == bp[:, :, None, :], -1) & alive[:, :, None, :]
    assert not np.any(same_ab)
    same_bb = np.all(bp[:, :, :, None] == bp[:, :, None, :], -1) & ~np.eye(K, dtype=bool)
    assert not np.any(same_bb & alive[:, :, :, None] & alive[:, :, None, :])
    # auto-reset: final_obs equals obs unless the episode ended at that step
    done = term | trunc
    same = np.all(np.asarray(ts.final_obs) == obs, axis=(-1, -2))
    assert np.all(same[~done])


@FAST
@given(seed=st.integers(0, 2**31 - 1))
def test_random_play_default(seed):
    _check_random_play(make(max_steps=40), seed)


@settings(max_examples=2, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    size=st.integers(5, 9),
    extra_agents=st.integers(0, 2),
    counts=st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(0, 2)).filter(lambda c: sum(c) > 0),
    max_steps=st.integers(1, 30),
)
def test_random_play_configs(seed, size, extra_agents, counts, max_steps):
    small, large, very_large = counts
    env = envs.make(
        "push_block",
        num_agents=3 + extra_agents,
        num_small=small,
        num_large=large,
        num_very_large=very_large,
        size=size,
        max_steps=max_steps,
        far_margin=1 if size == 5 else 2,  # 6 blocks fit size 5 only with margin 1
    )
    _check_random_play(env, seed, n_envs=4, n_steps=60)


@functools.cache
def _resets(env):
    return jax.jit(lambda key: jax.vmap(env.reset)(jax.random.split(key, 256)))


@FAST
@given(seed=st.integers(0, 2**31 - 1))
def test_reset_positions(seed):
    env = make()
    S = env.params.size
    states, ts = _resets(env)(jax.random.PRNGKey(seed))
    ap, bp = np.asarray(states.agent_pos), np.asarray(states.block_pos)
    assert np.all(np.asarray(states.block_alive)) and np.all(np.asarray(states.time) == 0)
    assert np.all((bp[..., 0] >= 1) & (bp[..., 0] <= S - 2) & (bp[..., 1] >= 2) & (bp[..., 1] <= S - 3))
    assert np.all((ap >= 0) & (ap < S)) and np.all(ap[..., 1] <= S - 2)
    cells = np.concatenate([ap, bp], axis=1)  # [N, A + K, 2]
    codes = cells[..., 0] * S + cells[..., 1]
    assert all(len(set(row)) == row.size for row in codes)  # nothing overlaps
    assert len({tuple(c) for c in codes}) > 200  # positions are random
    assert not np.any(np.asarray(ts.terminated) | np.asarray(ts.truncated))
    assert np.all(np.asarray(ts.group_reward) == 0.0)


# -- pushing rules -------------------------------------------------------------------------

FAR = [[0, 0], [6, 0]]  # two idle agents out of the way (size 7)


def test_small_block_moves_with_one_pusher():
    env = one_block(1)
    s = state_of(env, [[3, 2]] + FAR, [[3, 3]])
    tr = step(env, s, [UP, NOOP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 4]]
    assert tr.state.agent_pos[0].tolist() == [3, 3]  # the pusher follows
    # sideways and downwards too
    s = state_of(env, [[2, 3]] + FAR, [[3, 3]])
    assert step(env, s, [RIGHT, NOOP, NOOP]).state.block_pos.tolist() == [[4, 3]]
    s = state_of(env, [[3, 4]] + FAR, [[3, 3]])
    assert step(env, s, [DOWN, NOOP, NOOP]).state.block_pos.tolist() == [[3, 2]]
    # pushing from a shoulder cell alone, or moving away, does not move it
    s = state_of(env, [[4, 2]] + FAR, [[3, 3]])
    tr = step(env, s, [UP, NOOP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 3]] and tr.state.agent_pos[0].tolist() == [4, 3]
    env = one_block(1, push="together")
    s = state_of(env, [[4, 2]] + FAR, [[3, 3]])
    tr = step(env, s, [UP, NOOP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 3]] and tr.state.agent_pos[0].tolist() == [4, 3]
    s = state_of(env, [[3, 2]] + FAR, [[3, 3]])
    assert step(env, s, [DOWN, NOOP, NOOP]).state.block_pos.tolist() == [[3, 3]]
    # an agent walking into a block it cannot move stays where it is
    s = state_of(env, [[3, 2]] + FAR, [[3, 3]])
    tr = step(env, s, [LEFT, NOOP, NOOP])
    assert tr.state.agent_pos[0].tolist() == [2, 2]


def test_together_rule_large_block_needs_two_at_once():
    env = one_block(2, push="together")
    alone = state_of(env, [[3, 2]] + FAR, [[3, 3]])
    tr = step(env, alone, [UP, NOOP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 3]] and tr.state.agent_pos[0].tolist() == [3, 2]
    pair = state_of(env, [[3, 2], [4, 2], [6, 0]], [[3, 3]])
    tr = step(env, pair, [UP, UP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 4]]
    assert tr.state.agent_pos[:2].tolist() == [[3, 3], [4, 3]]
    # two agents side by side, but not pushing the same way
    assert step(env, pair, [UP, RIGHT, NOOP]).state.block_pos.tolist() == [[3, 3]]
    # two shoulders without anyone right behind the block
    shoulders = state_of(env, [[2, 2], [4, 2], [6, 0]], [[3, 3]])
    assert step(env, shoulders, [UP, UP, NOOP]).state.block_pos.tolist() == [[3, 3]]
    # pushing from two different sides cancels
    crossed = state_of(env, [[3, 2], [4, 2], [2, 3]], [[3, 3]])
    assert step(env, crossed, [UP, UP, RIGHT]).state.block_pos.tolist() == [[3, 4]]  # 2 beat 1
    crossed = state_of(env, [[3, 2], [2, 3], [2, 4]], [[3, 3]])
    assert step(env, crossed, [UP, RIGHT, RIGHT]).state.block_pos.tolist() == [[4, 3]]  # 2 beat 1
    env4 = one_block(2, num_agents=4, push="together")
    tie = state_of(env4, [[3, 2], [4, 2], [2, 3], [2, 4]], [[3, 3]])
    assert step(env4, tie, [UP, UP, RIGHT, RIGHT]).state.block_pos.tolist() == [[3, 3]]  # 2 vs 2


def test_together_rule_very_large_block_needs_three():
    env = one_block(3, push="together")
    two = state_of(env, [[3, 2], [2, 2], [6, 0]], [[3, 3]])
    assert step(env, two, [UP, UP, NOOP]).state.block_pos.tolist() == [[3, 3]]
    three = state_of(env, [[3, 2], [2, 2], [4, 2]], [[3, 3]])
    tr = step(env, three, [UP, UP, UP])
    assert tr.state.block_pos.tolist() == [[3, 4]]
    assert tr.state.agent_pos.tolist() == [[3, 3], [2, 3], [4, 3]]
    assert step(env, three, [UP, UP, NOOP]).state.block_pos.tolist() == [[3, 3]]
    # sideways: the column behind it
    three = state_of(env, [[2, 3], [2, 2], [2, 4]], [[3, 3]])
    assert step(env, three, [RIGHT, RIGHT, RIGHT]).state.block_pos.tolist() == [[4, 3]]


def pushes(env, state, actions, n):
    """``n`` steps of the same actions -> the block cells after each ``[n][K][2]``."""
    cells = []
    for _ in range(n):
        state = step(env, state, actions).state
        cells.append(state.block_pos.tolist())
    return cells, state


def test_momentum_one_agent_moves_a_large_block_every_second_step():
    env = one_block(2)
    cells, s = pushes(env, state_of(env, [[3, 0]] + FAR, [[3, 1]]), [UP, NOOP, NOOP], 4)
    assert cells == [[[3, 1]], [[3, 2]], [[3, 2]], [[3, 3]]]
    assert s.agent_pos[0].tolist() == [3, 2]  # it followed, a cell behind
    # two agents: a cell every step
    cells, _ = pushes(env, state_of(env, [[3, 0], [4, 0], [6, 6]], [[3, 1]]), [UP, UP, NOOP], 3)
    assert cells == [[[3, 2]], [[3, 3]], [[3, 4]]]


def test_momentum_very_large_block_needs_two_and_moves_faster_with_three():
    env = one_block(3)
    cells, _ = pushes(env, state_of(env, [[3, 0], [0, 6], [6, 6]], [[3, 1]]), [UP, NOOP, NOOP], 6)
    assert cells == [[[3, 1]]] * 6  # one agent alone: friction wins
    two = state_of(env, [[3, 0], [2, 0], [6, 6]], [[3, 1]])
    cells, s = pushes(env, two, [UP, UP, NOOP], 6)  # momentum 2, 4-3=1, 3-3=0, 2, ...
    assert [c[0][1] for c in cells] == [1, 2, 3, 3, 4, 5]
    assert s.agent_pos[:2].tolist() == [[3, 4], [2, 4]]  # the shoulder waited with it
    three = state_of(env, [[3, 0], [2, 0], [4, 0]], [[3, 1]])
    cells, _ = pushes(env, three, [UP, UP, UP], 3)
    assert [c[0][1] for c in cells] == [2, 3, 4]


def test_momentum_is_lost_when_the_push_stops_turns_or_is_blocked():
    env = one_block(2)
    s = state_of(env, [[3, 0]] + FAR, [[3, 1]])
    s = step(env, s, [UP, NOOP, NOOP]).state
    assert s.momentum.tolist() == [1] and s.push_dir.tolist() == [UP]
    paused = step(env, s, [NOOP, NOOP, NOOP]).state
    assert paused.momentum.tolist() == [0] and paused.push_dir.tolist() == [0]
    assert step(env, paused, [UP, NOOP, NOOP]).state.block_pos.tolist() == [[3, 1]]  # starts again
    # a push from another side starts from zero: the block does not move
    s2 = s.replace(agent_pos=jnp.asarray([[2, 1]] + FAR, jnp.int32))
    tr = step(env, s2, [RIGHT, NOOP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 1]] and tr.state.momentum.tolist() == [1]
    assert tr.state.push_dir.tolist() == [RIGHT]
    # pushed into an agent: it stays at rest however long the push goes on
    blocked = state_of(env, [[3, 0], [3, 2], [6, 6]], [[3, 1]])
    cells, s3 = pushes(env, blocked, [UP, NOOP, NOOP], 1)
    assert s3.momentum.tolist() == [1]
    cells, s3 = pushes(env, s3, [UP, NOOP, NOOP], 1)  # reaches 2 against the agent: stopped
    assert cells == [[[3, 1]]] and s3.momentum.tolist() == [0] and s3.push_dir.tolist() == [0]
    cells, s3 = pushes(env, s3, [UP, NOOP, NOOP], 4)
    assert cells == [[[3, 1]]] * 4 and s3.momentum.tolist() == [0]
    # a lone shoulder pusher, with nobody right behind, walks on past
    shoulder = state_of(env, [[4, 0]] + FAR, [[3, 1]])
    tr = step(env, shoulder, [UP, NOOP, NOOP])
    assert tr.state.agent_pos[0].tolist() == [4, 1] and tr.state.momentum.tolist() == [0]


def test_momentum_small_block_keeps_no_surplus():
    env = one_block(1)
    s = state_of(env, [[3, 0], [2, 0], [4, 0]], [[3, 1]])
    cells, s = pushes(env, s, [UP, UP, UP], 2)
    assert cells == [[[3, 2]], [[3, 3]]] and s.momentum.tolist() == [0]


def test_blocked_pushes():
    env = make(num_small=2, num_large=0, num_very_large=0)
    # a block in the way, a wall in the way, an agent in the way
    s = state_of(env, [[3, 1]] + FAR, [[3, 2], [3, 3]])
    tr = step(env, s, [UP, NOOP, NOOP])
    assert tr.state.block_pos.tolist() == [[3, 2], [3, 3]] and tr.state.agent_pos[0].tolist() == [3, 1]
    s = state_of(env, [[1, 3]] + FAR, [[0, 3], [4, 4]])
    assert step(env, s, [LEFT, NOOP, NOOP]).state.block_pos[0].tolist() == [0, 3]
    s = state_of(env, [[3, 2], [3, 4], [6, 0]], [[3, 3], [5, 5]])
    assert step(env, s, [UP, NOOP, NOOP]).state.block_pos[0].tolist() == [3, 3]
    # two blocks pushed into the same cell: neither moves
    s = state_of(env, [[1, 3], [5, 3], [6, 0]], [[2, 3], [4, 3]])
    tr = step(env, s, [RIGHT, LEFT, NOOP])
    assert tr.state.block_pos.tolist() == [[2, 3], [4, 3]]
    assert tr.state.agent_pos[:2].tolist() == [[1, 3], [5, 3]]


def test_agents_do_not_overlap_or_swap():
    env = one_block(1)
    # two agents moving into one cell, two agents swapping, a queue
    s = state_of(env, [[2, 2], [4, 2], [6, 6]], [[0, 5]])
    assert step(env, s, [RIGHT, LEFT, NOOP]).state.agent_pos[:2].tolist() == [[2, 2], [4, 2]]
    s = state_of(env, [[2, 2], [3, 2], [6, 6]], [[0, 5]])
    assert step(env, s, [RIGHT, LEFT, NOOP]).state.agent_pos[:2].tolist() == [[2, 2], [3, 2]]
    s = state_of(env, [[2, 2], [3, 2], [6, 6]], [[0, 5]])
    assert step(env, s, [RIGHT, RIGHT, NOOP]).state.agent_pos[:2].tolist() == [[2, 2], [4, 2]]
    # the walls
    s = state_of(env, [[0, 0], [6, 6], [3, 3]], [[0, 5]])
    assert step(env, s, [LEFT, UP, NOOP]).state.agent_pos[:2].tolist() == [[0, 0], [6, 6]]


# -- scoring, termination, auto-reset ---------------------------------------------------------


@pytest.mark.parametrize("kind", [1, 2, 3])
def test_scoring_gives_value_and_removes_block(kind):
    env = make()  # blocks 0-1 small, 2-3 large, 4-5 very large
    S = env.params.size
    b = 2 * (kind - 1)
    blocks = [[1, 1], [2, 1], [3, 1], [4, 1], [5, 1], [1, 3]]
    blocks[b] = [3, S - 2]
    agents = [[3, S - 3], [2, S - 3], [4, S - 3]]
    s = state_of(env, agents, blocks)
    tr = step(env, s, [UP, UP, UP])
    assert float(tr.group_reward) == pytest.approx(kind - env.step_penalty)
    assert float(tr.info["value_scored"]) == kind and float(tr.info["blocks_scored"]) == 1
    alive = np.ones(6, bool)
    alive[b] = False
    assert np.array_equal(np.asarray(tr.state.block_alive), alive)
    assert not bool(tr.terminated)
    # the scored block is gone: not observed, and the agents walk through its cell
    obs, _, _ = jitted(env, "observe")(tr.state)
    assert np.all(np.asarray(obs)[:, 4 + 3 * b : 7 + 3 * b] == 0.0)
    tr2 = step(env, tr.state, [UP, NOOP, NOOP])
    assert tr2.state.agent_pos[0].tolist() == [3, S - 1]
    assert float(tr2.group_reward) == pytest.approx(-env.step_penalty)


def test_all_scored_terminates_and_auto_resets():
    env = make(num_small=1, num_large=1, num_very_large=0, max_steps=50)
    S = env.params.size
    s = state_of(env, [[2, S - 3], [1, S - 3], [5, S - 3]], [[2, S - 2], [5, S - 2]], time=7)
    # the large block alone: one pusher is not enough
    s1, ts1 = jitted(env, "step")(jax.random.PRNGKey(1), s, jnp.array([NOOP, NOOP, UP]))
    assert not bool(ts1.done) and bool(s1.block_alive[1])
    # both at once: 1 + 2 scored, the arena is clear
    s_pair = s.replace(agent_pos=jnp.array([[2, S - 3], [5, S - 3], [4, S - 3]]))
    tr = step(env, s_pair, [UP, UP, UP])
    assert float(tr.group_reward) == pytest.approx(3 - env.step_penalty)
    assert bool(tr.terminated) and float(tr.info["success"]) == 1.0
    end_obs, _, _ = jitted(env, "observe")(tr.state)

    state, ts = jitted(env, "step")(jax.random.PRNGKey(2), s_pair, jnp.array([UP, UP, UP]))
    assert bool(ts.terminated) and not bool(ts.truncated)
    assert float(ts.group_reward) == pytest.approx(3 - env.step_penalty)
    assert np.array_equal(np.asarray(ts.final_obs), np.asarray(end_obs))  # the ended episode
    fresh_obs, _, _ = jitted(env, "observe")(state)
    assert np.array_equal(np.asarray(ts.obs), np.asarray(fresh_obs))  # the new one
    assert int(state.time) == 0 and bool(jnp.all(state.block_alive))
    assert not np.array_equal(np.asarray(ts.obs), np.asarray(ts.final_obs))


def test_time_limit_truncates_with_final_obs():
    env = make()
    state, ts = jitted(env, "reset")(jax.random.PRNGKey(0))
    state = state.replace(time=jnp.asarray(env.max_steps - 1, jnp.int32))
    tr = step(env, state, [NOOP] * 3)
    end_obs, _, _ = jitted(env, "observe")(tr.state)
    state2, ts2 = jitted(env, "step")(jax.random.PRNGKey(1), state, jnp.zeros(3, jnp.int32))
    assert bool(ts2.truncated) and not bool(ts2.terminated)
    assert np.array_equal(np.asarray(ts2.final_obs), np.asarray(end_obs))
    assert int(state2.time) == 0


# -- observation, rendering, reference policy --------------------------------------------------------


def test_observation_layout():
    env = make()  # size 7, view radius 3
    s = state_of(env, [[1, 1], [2, 3], [6, 6]], [[1, 2], [5, 5], [3, 1], [4, 4], [5, 1], [1, 5]])
    obs = np.asarray(jitted(env, "observe")(s)[0])
    a0 = obs[0]
    assert np.allclose(a0[:4], np.array([1, 5, 1, 5]) / 6)
    blocks = a0[4:22].reshape(6, 3)
    R = 3
    assert np.allclose(blocks[0], [0, 1 / R, 1])  # (1, 2): dx 0, dy 1
    assert np.allclose(blocks[1], 0)  # (5, 5) is 4 away: not visible
    assert np.allclose(blocks[2], [2 / R, 0, 1])
    assert np.allclose(blocks[3], [1, 1, 1])  # (4, 4): at the edge of the view
    assert np.allclose(blocks[4], 0) and np.allclose(blocks[5], 0)  # 4 away
    mates = a0[22:].reshape(2, 3)
    assert np.allclose(mates[0], [1 / R, 2 / R, 1])  # agent 1
    assert np.allclose(mates[1], 0)  # agent 2 at (6, 6): too far
    # agent 1's slots are agents 2 then 0
    assert np.allclose(obs[1, 22:28], [0, 0, 0, -1 / R, -2 / R, 1])
    # invisible scored block
    s2 = s.replace(block_alive=jnp.array([False, True, True, True, True, True]))
    assert np.allclose(np.asarray(jitted(env, "observe")(s2)[0])[0, 4:7], 0)


def test_render():
    env = make()
    state, _ = jitted(env, "reset")(jax.random.PRNGKey(0))
    img = env.render(state, cell=8)
    assert img.shape == (56, 56, 3) and img.dtype == np.uint8


def test_heuristic_scores_big_blocks():
    env = make(max_steps=100)

    def run(key):
        k0, key = jax.random.split(key)
        state = env._reset(k0)

        def body(carry, k):
            state, value = carry
            ka, ks = jax.random.split(k)
            tr = env._transition(ks, state, heuristic_actions(env, ka, state))
            return (tr.state, value + tr.info["value_scored"]), None

        (state, value), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, env.max_steps))
        return value, state.block_alive

    value, alive = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(0), 16))
    assert float(value.mean()) > 5.0  # a random policy scores about 0.2
    assert np.any(~np.asarray(alive)[:, 4:])  # very large blocks do get scored


def _returns(env, scripted: bool, n_envs: int, seed: int = 0) -> np.ndarray:
    """The return of the first episode of each of ``n_envs`` environments ``[n_envs]``,
    under :func:`heuristic_actions` or uniformly random actions."""

    def run(key):
        k0, key = jax.random.split(key)
        state, _ = env.reset(k0)

        def body(carry, k):
            state, ret, ended = carry
            ka, ks = jax.random.split(k)
            if scripted:
                actions = heuristic_actions(env, ka, state)
            else:
                actions = jax.random.randint(ka, (env.num_agents,), 0, env.num_actions)
            new, ts = env.step_no_reset(ks, state, actions)
            state = jax.tree.map(lambda n, o: jnp.where(ended, o, n), new, state)
            return (state, ret + jnp.where(ended, 0.0, ts.group_reward), ended | ts.done), None

        (_, ret, ended), _ = jax.lax.scan(body, (state, 0.0, False), jax.random.split(key, env.max_steps))
        return ret, ended

    ret, ended = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(seed), n_envs))
    assert np.all(np.asarray(ended))
    return np.asarray(ret)


def test_default_length_leaves_room_above_the_reference():
    """At the default episode length (150 decisions) the scripted heuristic clears
    the paper's reference return of 9 (9.36 over 2048 episodes, against 8.41 at 100
    decisions), and a random policy stays below 0 (-0.15); the time penalty still
    totals -0.5 per episode."""
    env = make()
    assert env.max_steps == 150 and env.params.time_penalty == 0.5
    scripted = _returns(env, True, 256)
    assert scripted.mean() > 9.0, scripted.mean()
    assert _returns(env, False, 256).mean() < 0.0
