"""The padded-slot contract, checked for every registered environment."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapoca_jax import envs
from mapoca_jax.envs import core


@functools.cache
def _runner(name: str, steps: int, num_envs: int, how: str = "step"):
    env = envs.make(name)

    def step(key, state, actions):
        if how == "step":
            return jax.vmap(env.step)(jax.random.split(key, num_envs), state, actions)
        if how == "step_batch":
            return env.step_batch(key, state, actions)
        # What step_batch must equal: every env steps with keys[0, b] and, where its
        # episode ended, restarts from reset(keys[1, b]), as `step` itself does.
        keys = core.split_keys(key, (2, num_envs))
        state, ts = jax.vmap(env.step_no_reset)(keys[0], state, actions)
        fresh, fresh_ts = jax.vmap(env.reset)(keys[1])
        pick = lambda f, s: jnp.where(ts.done.reshape((-1,) + (1,) * (s.ndim - 1)), f, s)
        state = jax.tree.map(pick, fresh, state)
        return state, ts.replace(
            obs=pick(fresh_ts.obs, ts.obs),
            active=pick(fresh_ts.active, ts.active),
            spawned=pick(fresh_ts.spawned, ts.spawned),
            action_mask=pick(fresh_ts.action_mask, ts.action_mask),
        )

    def run(key):
        state, ts = jax.vmap(env.reset)(jax.random.split(key, num_envs))

        def body(carry, k):
            state, ts = carry
            ka, ks = jax.random.split(k)
            logits = jnp.where(ts.action_mask, 0.0, -1e9)
            actions = jax.random.categorical(ka, logits)
            acted = ts.active
            state, ts = step(ks, state, actions)
            return (state, ts), (ts, state.time, acted)

        _, out = jax.lax.scan(body, (state, ts), jax.random.split(key, steps))
        return ts, out

    return jax.jit(run)


def _rollout(name: str, seed: int, steps: int, num_envs: int = 16, how: str = "step", impl=None):
    """Random (masked) actions: the first TimeStep and the stacked ``[steps, B, ...]``
    TimeSteps, episode clocks and who acted at each step; ``how`` the batch steps:
    ``vmap(env.step)``, ``env.step_batch`` or the reference that step_batch must equal.
    The key is a legacy ``PRNGKey`` unless ``impl`` names a typed key's PRNG."""
    key = jax.random.PRNGKey(seed) if impl is None else jax.random.key(seed, impl=impl)
    return _runner(name, steps, num_envs, how)(key)


@pytest.mark.parametrize("name", envs.names())
def test_reset_and_step_shapes(name):
    env = envs.make(name)
    A, D, U = env.num_agents, env.obs_dim, env.num_actions
    state, ts = jax.jit(env.reset)(jax.random.PRNGKey(0))
    for t in (ts, jax.jit(env.step)(jax.random.PRNGKey(1), state, jnp.zeros((A,), jnp.int32))[1]):
        assert t.obs.shape == (A, D) and t.obs.dtype == jnp.float32
        assert t.final_obs.shape == (A, D)
        assert t.active.shape == (A,) and t.active.dtype == jnp.bool_
        for mask in (t.final_active, t.spawned, t.final_spawned):
            assert mask.shape == (A,) and mask.dtype == jnp.bool_
        assert t.action_mask.shape == (A, U) and t.action_mask.dtype == jnp.bool_
        assert t.reward.shape == (A,) and t.reward.dtype == jnp.float32
        assert t.group_reward.shape == () and t.terminated.shape == () and t.truncated.shape == ()
        assert set(t.info) == set(env.info_keys)
    assert bool(jnp.any(ts.active)), "an episode starts with at least one live agent"


@pytest.mark.parametrize("name", envs.names())
@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_random_play_invariants(name, seed):
    env = envs.make(name)
    first, (ts, time, acted) = _rollout(name, seed, steps=min(3 * env.max_steps, 200))
    for t in (first, ts):
        obs, active = np.asarray(t.obs), np.asarray(t.active)
        assert np.all(np.isfinite(obs))
        assert np.all(obs[~active] == 0.0), "inactive slots observe zeros"
        assert not np.any(np.asarray(t.action_mask)[~active]), "inactive slots may not act"
        assert np.all(np.asarray(t.action_mask).sum(-1)[active] >= 1), "a live agent has an action"
    term, trunc = np.asarray(ts.terminated), np.asarray(ts.truncated)
    assert not np.any(term & trunc)
    assert np.all(np.asarray(ts.reward)[~np.asarray(acted)] == 0.0), "only agents that acted are rewarded"
    assert np.all(np.asarray(time) <= env.max_steps)
    assert np.all(np.asarray(time)[term | trunc] == 0), "a finished episode auto-resets"
    for k, v in ts.info.items():
        assert np.all(np.isfinite(np.asarray(v))), k


@pytest.mark.parametrize("name", envs.names())
def test_spawned_marks_every_new_agent_and_only_live_ones(name):
    """``spawned``: a subset of ``active``, all of it at the first observation of an
    episode (reset and auto-reset), and set wherever a slot becomes active within an
    episode; ``final_spawned`` the same for the final observation."""
    first, (ts, _, acted) = _rollout(name, 11, steps=300)
    first, ts, acted = jax.device_get((first, ts, acted))
    done = ts.terminated | ts.truncated  # [T, B]
    np.testing.assert_array_equal(first.spawned, first.active)
    assert not np.any(ts.spawned & ~ts.active) and not np.any(ts.final_spawned & ~ts.final_active)
    np.testing.assert_array_equal(ts.spawned[done], ts.active[done])  # the fresh episode's first view
    # The transition's own spawns: a slot inactive before the step and live in its
    # true next observation is new (also at the step that ends an episode).
    appeared = ~acted & ts.final_active
    assert np.all(ts.final_spawned[appeared])
    np.testing.assert_array_equal(ts.final_spawned[~done], ts.spawned[~done])
    np.testing.assert_array_equal(ts.final_active[~done], ts.active[~done])
    assert np.any(done), "the rollout spans an auto-reset"


# Every task with the trainer's keys (unsafe_rbg, whose batch keys ``split_keys``
# draws differently), one with legacy keys too: the keys reach the tasks only
# through ``split_keys``, whose own test covers each PRNG.
@pytest.mark.parametrize(
    "name, impl", [(name, "unsafe_rbg") for name in envs.names()] + [("dungeon_escape", None)]
)
def test_step_batch_equals_stepping_and_resetting_each_env(name, impl):
    """Also: the same key gives the same episodes (a second rollout), and another
    key other ones."""
    steps = envs.make(name).max_steps + 10  # past the first time limit: every env resets
    a = _rollout(name, 5, steps=steps, num_envs=4, how="reference", impl=impl)
    b = _rollout(name, 5, steps=steps, num_envs=4, how="step_batch", impl=impl)
    ts = a[1][0]
    assert np.any(np.asarray(ts.done)) and not np.all(np.asarray(ts.done))  # both branches taken
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    again = _rollout(name, 5, steps=steps, num_envs=4, how="step_batch", impl=impl)
    for x, y in zip(jax.tree.leaves(again), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    other = _rollout(name, 6, steps=steps, num_envs=4, how="step_batch", impl=impl)
    assert not np.array_equal(np.asarray(other[1][0].obs), np.asarray(b[1][0].obs))


def test_make_rejects_unknown_names_and_values():
    with pytest.raises(ValueError, match="choose one of"):
        envs.make("no_such_env")
    name = envs.names()[0]
    with pytest.raises(ValueError, match="valid"):
        envs.make(name, not_a_parameter=1)
    with pytest.raises(ValueError, match="max_steps"):
        envs.make(name, max_steps=0)
    with pytest.raises(ValueError, match="must be int"):
        envs.make(name, max_steps="ten")


def test_render_cli_writes_a_gif(tmp_path):
    from mapoca_jax.envs import render

    out = tmp_path / "episode.gif"
    assert render.main(["--env", "dungeon_escape", "--out", str(out), "--max-frames", "5"]) == 0
    from PIL import Image

    with Image.open(out) as im:
        assert im.n_frames >= 2 and im.size[0] > 0


@pytest.mark.parametrize("name", envs.names())
def test_render_returns_an_rgb_frame(name):
    env = envs.make(name)
    state, _ = jax.jit(env.reset)(jax.random.PRNGKey(0))
    frame = env.render(state)
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8


@pytest.mark.parametrize("impl", ["threefry2x32", "rbg", "unsafe_rbg"])
def test_split_keys_gives_distinct_keys_of_the_same_prng(impl):
    key = jax.random.key(7, impl=impl)
    keys = core.split_keys(key, (2, 64))
    assert keys.shape == (2, 64) and str(jax.random.key_impl(keys)) == impl
    data = np.asarray(jax.random.key_data(keys)).reshape(128, -1)
    assert len(np.unique(data, axis=0)) == 128
    assert not np.any(np.all(data == np.asarray(jax.random.key_data(key)), axis=1))
    if impl != "unsafe_rbg":  # the others keep jax.random.split
        np.testing.assert_array_equal(
            data, np.asarray(jax.random.key_data(jax.random.split(key, (2, 64)))).reshape(128, -1)
        )
    # Draws from different keys differ (no two streams alike in their first words).
    draws = np.asarray(jax.vmap(lambda k: jax.random.bits(k, (4,), jnp.uint32))(keys.reshape(-1)))
    assert len(np.unique(draws, axis=0)) == 128
