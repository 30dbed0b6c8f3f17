"""Baton Pass: the rules one by one on hand-built states, and invariants under play."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapoca_jax import envs
from mapoca_jax.envs.baton_pass import BatonPassState

NOOP, UP, DOWN, LEFT, RIGHT = range(5)

ENV = envs.make("baton_pass")  # random layouts, 6 slots, 7 x 7, 200 steps, 20 foods
SMALL = envs.make("baton_pass", max_agents=3, size=5, max_steps=40, max_food=4)
FOOD, BUTTON, EXIT = [1, 5], [5, 5], [0, 0]

_JIT: dict = {}


def jitted(env, name):
    """One compiled function per (env, name), shared by all tests."""
    if (id(env), name) not in _JIT:
        if name == "rollout":
            fn = _make_rollout(env)
        elif name in ("vreset", "vstep"):
            fn = jax.jit(jax.vmap(getattr(env, name[1:])))
        else:
            fn = jax.jit(getattr(env, name))
        _JIT[id(env), name] = fn
    return _JIT[id(env), name]


def make_state(env, pos, can_eat=None, can_press=None, active=None, food_present=True, foods_eaten=0, time=0):
    """A state with the fixed layout (food (1, 5), button (5, 5), exit (0, 0)) and
    agents at ``pos`` (a list, one per slot from 0); flags default to True for every
    given agent."""
    A = env.num_agents
    n = len(pos)
    pad = lambda xs, fill: jnp.asarray(list(xs) + [fill] * (A - n))
    return BatonPassState(
        agent_pos=jnp.asarray(list(pos) + [[0, 0]] * (A - n), jnp.int32),
        active=pad(active if active is not None else [True] * n, False),
        can_eat=pad(can_eat if can_eat is not None else [True] * n, False),
        can_press=pad(can_press if can_press is not None else [True] * n, False),
        food_pos=jnp.asarray(FOOD, jnp.int32),
        button_pos=jnp.asarray(BUTTON, jnp.int32),
        exit_pos=jnp.asarray(EXIT, jnp.int32),
        food_present=jnp.asarray(food_present),
        foods_eaten=jnp.asarray(foods_eaten, jnp.int32),
        time=jnp.asarray(time, jnp.int32),
    )


def step(env, state, actions, seed=0):
    A = env.num_agents
    actions = jnp.asarray(list(actions) + [NOOP] * (A - len(actions)), jnp.int32)
    return jitted(env, "step")(jax.random.PRNGKey(seed), state, actions)


def _make_rollout(env):
    """``(key, greedy, B, T)`` -> per-step outputs ``[T, B, ...]``: random or scripted
    actions, ``B`` envs vmapped, ``T`` steps scanned."""

    def run(key, greedy, num_envs, steps):
        k0, k = jax.random.split(key)
        state, ts0 = jax.vmap(env.reset)(jax.random.split(k0, num_envs))

        def body(state, k):
            ka, ks = jax.random.split(k)
            rand = jax.random.randint(ka, (num_envs, env.num_agents), 0, env.num_actions)
            actions = jnp.where(greedy, jax.vmap(env.greedy_actions)(state), rand)
            state, ts = jax.vmap(env.step)(jax.random.split(ks, num_envs), state, actions)
            return state, (ts, state)

        _, (ts, states) = jax.lax.scan(body, state, jax.random.split(k, steps))
        return ts0, state, ts, states

    return jax.jit(run, static_argnums=(2, 3))


def rollout(env, seed, greedy=False, num_envs=16, steps=None):
    steps = steps or 2 * env.max_steps
    out = jitted(env, "rollout")(jax.random.PRNGKey(seed), greedy, num_envs, steps)
    return jax.tree.map(np.asarray, out)


def episode_lengths(done):
    """Lengths ``[n]`` of the episodes that ended in ``done [T, B]`` (and the running one)."""
    lengths = []
    for b in range(done.shape[1]):
        ends = np.flatnonzero(done[:, b])
        starts = np.concatenate([[-1], ends])
        lengths += list(np.diff(np.concatenate([starts, [done.shape[0] - 1]]))[: len(ends) + 1])
    return np.asarray(lengths)


# -- API, parameters ------------------------------------------------------------------
def test_registered_and_sizes():
    assert "baton_pass" in envs.names()
    assert ENV.num_agents == 6 and ENV.num_actions == 5 and ENV.obs_dim == 16 + 3 * 5
    assert SMALL.obs_dim == 16 + 3 * 2


@pytest.mark.parametrize(
    "overrides",
    [{"max_agents": 1}, {"size": 4}, {"spawn_distance": 0}, {"spawn_distance": 4}, {"max_food": 0}],
)
def test_invalid_params(overrides):
    with pytest.raises(ValueError):
        envs.make("baton_pass", **overrides)


def test_spawn_ring_always_has_room():
    """With spawn_distance <= size // 2, every button cell keeps >= 3 ring cells in the
    grid, so one is free of the food and the exit."""
    for size in range(5, 10):
        for d in range(1, size // 2 + 1):
            r = np.arange(-d, d + 1)
            dx, dy = np.meshgrid(r, r, indexing="ij")
            ring = np.stack([dx, dy], -1)[np.maximum(np.abs(dx), np.abs(dy)) == d]
            cells = np.stack(np.meshgrid(np.arange(size), np.arange(size), indexing="ij"), -1).reshape(-1, 2)
            cand = cells[:, None, :] + ring[None]
            inside = np.all((cand >= 0) & (cand < size), -1).sum(-1)
            assert inside.min() >= 3, (size, d)
    envs.make("baton_pass", size=8, spawn_distance=4)


def test_reset_layout():
    keys = jax.random.split(jax.random.PRNGKey(3), 4096)
    s, ts = jitted(ENV, "vreset")(keys)
    assert np.all(np.asarray(s.active) == (np.arange(6) == 0))
    assert np.all(np.asarray(s.can_eat)[:, 0]) and np.all(np.asarray(s.can_press)[:, 0])
    assert np.all(np.asarray(s.food_present)) and np.all(np.asarray(s.time) == 0)
    cells = np.stack([s.food_pos, s.button_pos, s.exit_pos, s.agent_pos[:, 0]], 1)  # [B, 4, 2]
    flat = cells[..., 0] * 7 + cells[..., 1]
    assert np.all(np.sort(flat, 1)[:, 1:] != np.sort(flat, 1)[:, :-1]), "four distinct cells"
    assert np.all((cells >= 0) & (cells < 7))
    assert len(np.unique(flat[:, 1])) == 49, "the button can be anywhere"
    # Each of the four cells uniform over the 49 (48 dof: 0.999 quantile 84.0).
    for role in range(4):
        counts = np.bincount(flat[:, role], minlength=49)
        assert np.sum((counts - 4096 / 49) ** 2 / (4096 / 49)) < 84.0, (role, counts)


def test_spawn_cell_is_uniform_over_the_free_ring_cells():
    """A new agent lands on a ring cell around the button, inside the grid, never on
    the food or the exit, each such cell equally often."""
    base = jitted(ENV, "reset")(jax.random.PRNGKey(0))[0]
    # Button next to the left wall, the food and the exit on its ring of radius 2.
    s = base.replace(button_pos=jnp.array([1, 3]), food_pos=jnp.array([3, 3]), exit_pos=jnp.array([0, 5]))
    keys = jax.random.split(jax.random.key(4, impl="unsafe_rbg"), 6000)
    cells = np.asarray(jax.jit(jax.vmap(lambda k: ENV._spawn_cell(k, s)))(keys))
    d = ENV.params.spawn_distance
    allowed = {
        (1 + dx, 3 + dy)
        for dx in range(-d, d + 1)
        for dy in range(-d, d + 1)
        if max(abs(dx), abs(dy)) == d and 0 <= 1 + dx < 7 and 0 <= 3 + dy < 7
    } - {(3, 3), (0, 5)}
    seen = [tuple(c) for c in cells]
    assert len(allowed) == 9 and set(seen) == allowed
    counts = np.array([seen.count(c) for c in sorted(allowed)])
    expected = len(seen) / len(allowed)
    assert np.sum((counts - expected) ** 2 / expected) < 26.1, counts  # 8 dof: 0.999 quantile


def test_jit_and_vmap_reset_step():
    A, D = ENV.num_agents, ENV.obs_dim
    s, ts = jitted(ENV, "reset")(jax.random.PRNGKey(0))
    s2, ts2 = jitted(ENV, "step")(jax.random.PRNGKey(1), s, jnp.zeros((A,), jnp.int32))
    shape = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype), t)
    assert shape(ts) == shape(ts2) and shape(s) == shape(s2)
    assert ts.obs.shape == (A, D) and ts.obs.dtype == jnp.float32
    B = 4096  # the shape test_reset_layout compiled for
    sb, tsb = jitted(ENV, "vreset")(jax.random.split(jax.random.PRNGKey(0), B))
    sb2, tsb2 = jitted(ENV, "vstep")(
        jax.random.split(jax.random.PRNGKey(1), B), sb, jnp.ones((B, A), jnp.int32)
    )
    assert tsb2.obs.shape == (B, A, D) and tsb2.action_mask.shape == (B, A, 5)
    assert shape(tsb) == shape(tsb2)
    # vmap agrees with the unbatched step
    s0 = jax.tree.map(lambda x: x[2], sb)
    _, t0 = jitted(ENV, "step")(jax.random.split(jax.random.PRNGKey(1), B)[2], s0, jnp.ones((A,), jnp.int32))
    np.testing.assert_array_equal(np.asarray(t0.obs), np.asarray(tsb2.obs[2]))


def test_render():
    img = ENV.render(make_state(ENV, [[3, 3], [2, 2]], can_eat=[True, False]), cell=8)
    assert img.shape == (56, 56, 3) and img.dtype == np.uint8


# -- observation layout ---------------------------------------------------------------
def test_observation_layout():
    s = make_state(ENV, [[3, 3], [4, 2], [0, 6]], can_eat=[True, False, False], can_press=[True, True, False])
    obs, active, mask = jitted(ENV, "observe")(s)
    o = np.asarray(obs[0])
    np.testing.assert_allclose(o[:4], [0.5, 0.5, 0.5, 0.5])  # walls
    np.testing.assert_allclose(o[4:6], [1, 1])  # can eat, can press
    np.testing.assert_allclose(o[6:9], [-2 / 3, 2 / 3, 1])  # food at (1, 5)
    np.testing.assert_allclose(o[9:13], [2 / 3, 2 / 3, 1, 0])  # button at (5, 5), on
    np.testing.assert_allclose(o[13:16], [-1, -1, 1])  # exit at (0, 0)
    np.testing.assert_allclose(o[16:19], [1 / 3, -1 / 3, 1])  # slot 1
    np.testing.assert_allclose(o[19:22], [-1, 1, 1])  # slot 2 at Chebyshev distance 3
    assert np.all(o[22:] == 0), "free slots are invisible"
    np.testing.assert_allclose(np.asarray(obs[1, 4:6]), [0, 1])
    o2 = np.asarray(obs[2])  # at (0, 6): food at distance 1, button at 5 (invisible), exit at 6
    np.testing.assert_allclose(o2[6:16], [1 / 3, -1 / 3, 1] + [0] * 7)
    np.testing.assert_allclose(o2[25:28], [1, -1, 1])  # slot 2 sees slots 3, 4, 5, 0, 1: slot 0 4th
    assert np.all(o2[16:25] == 0) and np.all(o2[28:] == 0)
    assert np.all(np.asarray(obs[3:]) == 0) and not np.any(np.asarray(mask[3:]))
    assert np.all(np.asarray(mask[:3]))
    # the button reads "off" once the food is gone, and the food vanishes
    obs_off, _, _ = jitted(ENV, "observe")(s.replace(food_present=jnp.asarray(False)))
    np.testing.assert_allclose(np.asarray(obs_off[0, 6:13]), [0, 0, 0, 2 / 3, 2 / 3, 1, 1])


# -- the rules --------------------------------------------------------------------------
def test_eating_gives_one_and_turns_the_button_off():
    s = make_state(ENV, [[1, 4], [3, 3]], can_eat=[True, False], can_press=[True, False])
    s2, ts = step(ENV, s, [UP, NOOP])
    assert float(ts.group_reward) == pytest.approx(1.0 - 2.5 * 2 / 200)
    assert not bool(s2.food_present), "the food disappears, the button turns off"
    assert list(np.asarray(s2.can_eat[:2])) == [False, False] and bool(s2.can_press[0])
    assert int(s2.foods_eaten) == 1 and float(ts.info["food_eaten"]) == 1
    assert not bool(ts.done)
    assert np.all(np.asarray(ts.reward) == 0)


def test_only_one_eater_and_only_agents_that_can_eat():
    # two agents step onto the food: the lowest slot that can eat eats
    s = make_state(ENV, [[1, 4], [2, 5], [0, 5]], can_eat=[False, True, True])
    s2, ts = step(ENV, s, [UP, LEFT, RIGHT])
    assert list(np.asarray(s2.can_eat[:3])) == [False, False, True]
    assert float(ts.info["food_eaten"]) == 1
    # an agent that already ate does not eat again
    s = make_state(ENV, [[1, 4]], can_eat=[False], can_press=[True])
    s2, ts = step(ENV, s, [UP])
    assert bool(s2.food_present) and float(ts.group_reward) < 0 and int(s2.foods_eaten) == 0


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1), cells=st.lists(st.integers(0, 48), min_size=4, max_size=4, unique=True)
)
def test_pressing_spawns_an_agent_and_respawns_the_food(seed, cells):
    # any layout; the presser stands on the (off) button, slot 1 holds a spent agent
    button, food, exit_, other = ([c % 7, c // 7] for c in cells)
    s = make_state(ENV, [button, other], can_eat=[False, False], can_press=[True, False], food_present=False)
    s = s.replace(
        button_pos=jnp.asarray(button, jnp.int32),
        food_pos=jnp.asarray(food, jnp.int32),
        exit_pos=jnp.asarray(exit_, jnp.int32),
    )
    s2, ts = step(ENV, s, [NOOP, NOOP], seed=seed)
    assert float(ts.info["spawned"]) == 1 and not bool(ts.done)
    assert list(np.asarray(s2.active)) == [True, True, True, False, False, False], "lowest free slot"
    assert list(np.asarray(s2.can_eat[:3])) == [False, False, True]
    assert list(np.asarray(s2.can_press[:3])) == [False, False, True]
    assert bool(s2.food_present), "the food respawns and the button turns on"
    new = np.asarray(s2.agent_pos[2])
    assert np.all((new >= 0) & (new < 7))
    assert np.max(np.abs(new - np.asarray(button))) == ENV.params.spawn_distance
    assert not np.array_equal(new, np.asarray(food)) and not np.array_equal(new, np.asarray(exit_))
    assert float(ts.group_reward) == pytest.approx(-2.5 * 3 / 200), "penalty counts the newcomer"
    obs = np.asarray(ts.obs)
    assert np.all(obs[2, 4:6] == 1) and np.all(obs[3:] == 0)


def test_each_agent_presses_at_most_once():
    # slot 1 can still eat, which keeps the episode going
    s = make_state(ENV, [[5, 4], [3, 3]], can_eat=[False, True], can_press=[False, False], food_present=False)
    s2, ts = step(ENV, s, [UP])
    assert float(ts.info["spawned"]) == 0 and not bool(s2.food_present) and int(jnp.sum(s2.active)) == 2


def test_pressing_with_every_slot_taken_spawns_nothing():
    A = ENV.num_agents
    pos = [[5, 4]] + [[3, 3]] * (A - 1)
    s = make_state(ENV, pos, can_eat=[False] * A, can_press=[True] + [False] * (A - 1), food_present=False)
    s2, ts = step(ENV, s, [UP])
    assert float(ts.info["spawned"]) == 0 and not bool(s2.food_present)
    assert bool(s2.can_press[0]), "the presser keeps its press"
    # a slot freed by an exit in the same step is refilled at once
    pos = [[5, 4]] + [[3, 3]] * (A - 2) + [[1, 0]]
    s = make_state(ENV, pos, can_eat=[False] * A, can_press=[True] + [False] * (A - 1), food_present=False)
    s2, ts = step(ENV, s, [UP] + [NOOP] * (A - 2) + [LEFT])
    assert float(ts.info["exited"]) == 1 and float(ts.info["spawned"]) == 1
    assert bool(s2.active[A - 1]) and bool(s2.can_eat[A - 1]) and bool(s2.food_present)
    assert not bool(s2.can_press[0])


def test_entering_the_exit_leaves_the_slot():
    s = make_state(
        ENV, [[1, 1], [0, 1], [3, 3]], can_eat=[False, False, True], can_press=[False, False, True]
    )
    s2, ts = step(ENV, s, [LEFT, DOWN, NOOP])
    assert list(np.asarray(ts.active[:3])) == [True, False, True]
    assert float(ts.info["exited"]) == 1 and float(ts.info["num_live"]) == 2
    assert np.all(np.asarray(ts.obs[1]) == 0) and not np.any(np.asarray(ts.action_mask[1]))
    assert not bool(s2.can_eat[1]) and not bool(s2.can_press[1])
    assert float(ts.group_reward) == pytest.approx(-2.5 * 2 / 200)
    assert not bool(ts.done)


def test_terminates_when_no_live_agent_can_eat_or_press():
    # the last agent that could still act walks out while a spent one stays
    s = make_state(ENV, [[3, 3], [0, 1]], can_eat=[False, True], can_press=[False, True])
    _, ts = step(ENV, s, [NOOP, DOWN])
    assert bool(ts.terminated) and not bool(ts.truncated)
    assert list(np.asarray(ts.final_active[:2])) == [True, False]
    # the last agent walks out
    s = make_state(ENV, [[1, 0]])
    _, ts = step(ENV, s, [LEFT])
    assert bool(ts.terminated) and not np.any(np.asarray(ts.final_active))
    assert np.all(np.asarray(ts.final_obs) == 0)
    assert float(ts.group_reward) == 0.0, "no one left, no penalty"
    # the new episode starts as a reset does
    assert list(np.asarray(ts.active)) == [True] + [False] * 5


def test_food_cap_truncates_and_auto_reset_keeps_final_obs():
    cap = ENV.params.max_food
    s = make_state(ENV, [[1, 4], [3, 3]], can_eat=[True, False], can_press=[True, False], foods_eaten=cap - 1)
    key = jax.random.PRNGKey(7)
    s2, ts = step(ENV, s, [UP, NOOP], seed=7)
    assert bool(ts.truncated) and not bool(ts.terminated)
    assert float(ts.info["success"]) == 1 and float(ts.info["food_eaten"]) == 1
    # final_obs: the ended episode after the eating, built by hand
    ended = make_state(
        ENV, [[1, 5], [3, 3]], can_eat=[False, False], can_press=[True, False], food_present=False
    )
    final_obs, final_active, _ = jitted(ENV, "observe")(ended)
    np.testing.assert_array_equal(np.asarray(ts.final_obs), np.asarray(final_obs))
    np.testing.assert_array_equal(np.asarray(ts.final_active), np.asarray(final_active))
    assert float(ts.final_obs[0, 4]) == 0.0 and float(ts.final_obs[0, 5]) == 1.0
    # obs: the fresh episode, drawn with the reset half of the step's key
    _, k_reset = jax.random.split(key)
    _, fresh = jitted(ENV, "reset")(k_reset)
    np.testing.assert_array_equal(np.asarray(ts.obs), np.asarray(fresh.obs))
    np.testing.assert_array_equal(np.asarray(ts.active), np.asarray(fresh.active))
    assert int(s2.time) == 0 and int(s2.foods_eaten) == 0 and bool(s2.food_present)


def test_time_limit_truncates():
    T = ENV.max_steps
    s = make_state(ENV, [[3, 3]], time=T - 3)
    for t in range(3):
        s, ts = step(ENV, s, [NOOP])
        assert bool(ts.truncated) == (t == 2) and not bool(ts.terminated)
    assert int(s.time) == 0


def test_fixed_layout():
    s = envs.make("baton_pass", random_layout=False)._reset(jax.random.PRNGKey(5))
    assert np.asarray(s.food_pos).tolist() == FOOD and np.asarray(s.button_pos).tolist() == BUTTON
    assert np.asarray(s.exit_pos).tolist() == EXIT and np.asarray(s.agent_pos[0]).tolist() == [3, 3]


# -- play ------------------------------------------------------------------------------
@pytest.mark.parametrize("env", [ENV, SMALL], ids=["default", "small"])
@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), greedy=st.booleans())
def test_play_invariants(env, seed, greedy):
    p = env.params
    A, D = env.num_agents, env.obs_dim
    ts0, last, ts, states = rollout(env, seed, greedy=greedy)
    T, B = ts.group_reward.shape
    assert ts.obs.shape == (T, B, A, D) and ts.obs.dtype == np.float32
    assert ts.action_mask.shape == (T, B, A, 5) and ts.action_mask.dtype == np.bool_
    assert ts.reward.shape == (T, B, A) and ts.final_obs.shape == (T, B, A, D)
    for obs, active, mask in (
        (ts.obs, ts.active, ts.action_mask),
        (ts.final_obs, ts.final_active, None),
        (ts0.obs, ts0.active, ts0.action_mask),
    ):
        assert np.all(np.isfinite(obs))
        assert np.all(obs[~active] == 0.0), "inactive slots observe zeros"
        if mask is not None:
            assert not np.any(mask[~active]) and np.all(mask[active])
        assert np.all(active.sum(-1) >= 0) and np.all(active.sum(-1) <= A)
    lo = -p.live_penalty * A / p.max_steps
    assert np.all(ts.group_reward >= lo - 1e-6) and np.all(ts.group_reward <= 1.0 + 1e-6)
    assert np.all(ts.reward == 0.0)
    assert not np.any(ts.terminated & ts.truncated)
    done = ts.terminated | ts.truncated
    assert np.all(states.time <= p.max_steps)
    assert np.all(episode_lengths(done) <= p.max_steps)
    # the time limit cuts exactly at max_steps
    last_step = states.time[:-1] == p.max_steps - 1
    assert np.all(done[1:][last_step])
    by_time = ts.truncated[1:] & (ts.info["success"][1:] == 0)
    assert np.all(last_step[by_time])
    # flags live only in live slots; eat / press flips match the events
    assert not np.any(states.can_eat & ~states.active) and not np.any(states.can_press & ~states.active)
    prev_eat, prev_press = states.can_eat[:-1], states.can_press[:-1]
    eat, press, act = states.can_eat[1:], states.can_press[1:], states.active[1:]
    keep = ~done[1:]
    info = {k: v[1:] for k, v in ts.info.items()}
    lost_eat = (prev_eat & ~eat & act).sum(-1)
    lost_press = (prev_press & ~press & act).sum(-1)
    np.testing.assert_array_equal(lost_eat[keep], info["food_eaten"][keep])
    np.testing.assert_array_equal(lost_press[keep], info["spawned"][keep])
    assert np.all((~prev_eat & eat).sum(-1)[keep] <= info["spawned"][keep])
    assert np.all((~prev_press & press).sum(-1)[keep] <= info["spawned"][keep])
    assert np.all(ts.info["food_eaten"] + ts.info["spawned"] <= 1.0)
    np.testing.assert_array_equal(ts.info["num_live"], ts.final_active.sum(-1))
    if greedy:
        assert ts.info["food_eaten"].sum() > 0.5 * B * T / (3 * env.params.size)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_live_agents_rise_and_fall_within_one_episode(seed):
    _, _, ts, _ = rollout(ENV, seed, greedy=True)
    done = ts.terminated | ts.truncated
    live = ts.final_active.sum(-1)  # [T, B]
    for b in range(live.shape[1]):
        end = np.flatnonzero(done[:, b])
        first = live[: (end[0] + 1 if len(end) else None), b]
        steps = np.diff(np.concatenate([[1], first]))
        assert np.any(steps > 0) and np.any(steps < 0), f"env {b}: live counts {first}"


def test_scripted_policy_far_above_random():
    def mean_first_episode_return(greedy):
        _, _, ts, _ = rollout(ENV, 11, greedy=greedy)
        done = ts.terminated | ts.truncated
        before = np.cumsum(done, 0) - done == 0  # up to and including the first end
        return float((ts.group_reward * before).sum(0).mean())

    random_return, greedy_return = mean_first_episode_return(False), mean_first_episode_return(True)
    assert random_return < 1.0 and greedy_return > 10.0, (random_return, greedy_return)
