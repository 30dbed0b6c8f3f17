"""Properties of the MPE ``simple_spread`` environment (fast; no JaxMARL needed)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapoca_jax import envs
from mapoca_jax.envs import simple_spread as ss


def _rollout(env, key, num_envs: int, steps: int):
    """Random-action rollout of ``num_envs`` envs; returns the first TimeStep, the
    stacked TimeSteps and the state times ``[T, B]`` (after each step)."""
    return _rollout_fn(env.params, num_envs, steps)(key)


@functools.cache
def _rollout_fn(params, num_envs: int, steps: int):
    env = ss.SimpleSpread(params)

    def run(key):
        k_reset, k_steps = jax.random.split(key)
        state, ts0 = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))

        def body(state, key):
            k_act, k_env = jax.random.split(key)
            if env.action_dim:  # partly outside [-1, 1]: step clips
                actions = jax.random.uniform(k_act, (num_envs, env.num_agents, 2), minval=-1.5, maxval=1.5)
            else:
                actions = jax.random.randint(k_act, (num_envs, env.num_agents), 0, env.num_actions)
            state, ts = jax.vmap(env.step)(jax.random.split(k_env, num_envs), state, actions)
            return state, (ts, state.time)

        _, (ts, time) = jax.lax.scan(body, state, jax.random.split(k_steps, steps))
        return ts0, ts, time

    return jax.jit(run)


def test_registered_with_reference_sizes():
    env = envs.make("simple_spread")
    assert "simple_spread" in envs.names()
    assert (env.num_agents, env.num_landmarks, env.num_actions, env.obs_dim) == (3, 3, 5, 18)
    assert env.max_steps == 25
    assert env.info_keys == ("success", "occupied", "collisions", "landmark_distance")
    assert envs.make("simple_spread", num_agents=5).obs_dim == 4 + 10 + 16
    assert envs.make("simple_spread", num_agents=2, num_landmarks=4).obs_dim == 4 + 8 + 4


@pytest.mark.parametrize(
    "overrides",
    [{"num_agents": 0}, {"num_landmarks": -1}, {"local_ratio": 1.5}, {"cover_radius": 0.0}, {"max_steps": 0}],
)
def test_invalid_parameters_rejected(overrides):
    with pytest.raises(ValueError):
        envs.make("simple_spread", **overrides)


def test_shapes_and_dtypes_under_jit_and_vmap():
    env = envs.make("simple_spread")
    B, A, D, U = 8, 3, 18, 5
    state, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), B))
    actions = jnp.zeros((B, A), jnp.int32)
    state, ts = jax.jit(jax.vmap(env.step))(jax.random.split(jax.random.PRNGKey(1), B), state, actions)
    expected = {
        "obs": ((B, A, D), jnp.float32),
        "final_obs": ((B, A, D), jnp.float32),
        "active": ((B, A), jnp.bool_),
        "final_active": ((B, A), jnp.bool_),
        "action_mask": ((B, A, U), jnp.bool_),
        "reward": ((B, A), jnp.float32),
        "group_reward": ((B,), jnp.float32),
        "terminated": ((B,), jnp.bool_),
        "truncated": ((B,), jnp.bool_),
    }
    for name, (shape, dtype) in expected.items():
        value = getattr(ts, name)
        assert value.shape == shape and value.dtype == dtype, (name, value.shape, value.dtype)
    assert set(ts.info) == set(env.info_keys)
    for value in ts.info.values():
        assert value.shape == (B,) and value.dtype == jnp.float32
    assert state.agent_pos.shape == (B, A, 2) and state.landmark_pos.shape == (B, 3, 2)
    assert state.time.dtype == jnp.int32
    assert bool(jnp.all(ts.active)) and bool(jnp.all(ts.action_mask))


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    num_agents=st.sampled_from([1, 3, 5]),
    local_ratio=st.sampled_from([0.0, 0.5, 1.0]),
    action_type=st.sampled_from(ss.ACTION_TYPES),
    seed=st.integers(0, 2**31 - 1),
)
def test_rollout_properties(num_agents, local_ratio, action_type, seed):
    env = envs.make("simple_spread", num_agents=num_agents, local_ratio=local_ratio, action_type=action_type)
    T, B = 60, 16
    ts0, ts, time = _rollout(env, jax.random.PRNGKey(seed), B, T)
    obs, final_obs = np.asarray(ts.obs), np.asarray(ts.final_obs)
    assert np.isfinite(np.asarray(ts0.obs)).all() and np.isfinite(obs).all() and np.isfinite(final_obs).all()
    terminated, truncated = np.asarray(ts.terminated), np.asarray(ts.truncated)
    assert not (terminated & truncated).any()
    assert not terminated.any()  # simple_spread only ever truncates
    # episodes last exactly max_steps (25): truncation at steps 25 and 50 of the rollout
    expected = (np.arange(1, T + 1) % env.max_steps == 0)[:, None]
    np.testing.assert_array_equal(truncated, np.broadcast_to(expected, truncated.shape))
    time = np.asarray(time)
    assert time.max() < env.max_steps and time.min() >= 0  # a truncated episode restarts at 0
    # rewards within the documented bounds
    group_min, reward_min = ss.reward_bounds(env.params)
    reward, group = np.asarray(ts.reward), np.asarray(ts.group_reward)
    assert (reward <= 0).all() and (reward >= reward_min - 1e-6).all()
    if local_ratio > 0:  # a multiple of -local_ratio: -local_ratio per overlapping agent
        np.testing.assert_allclose(reward / local_ratio, np.round(reward / local_ratio), atol=1e-5)
    else:
        assert (reward == 0).all()
    assert (group <= 0).all() and (group >= group_min).all()
    # info
    success, occupied = np.asarray(ts.info["success"]), np.asarray(ts.info["occupied"])
    assert ((success == 0) | (success == 1)).all() and ((occupied >= 0) & (occupied <= 1)).all()
    np.testing.assert_array_equal(success, (occupied == 1).astype(np.float32))
    collisions = np.asarray(ts.info["collisions"])
    if local_ratio > 0:
        np.testing.assert_allclose(reward.sum(-1), -2 * local_ratio * collisions, atol=1e-4)
    # without an episode end, final_obs is obs
    live = ~truncated
    np.testing.assert_array_equal(final_obs[live], obs[live])


def test_observation_layout():
    env = envs.make("simple_spread", num_agents=4, num_landmarks=2)
    key = jax.random.PRNGKey(3)
    state, _ = env.reset(key)
    state = state.replace(agent_vel=jax.random.normal(key, (4, 2)))
    obs = np.asarray(env.observe(state)[0])
    pos, vel, lm = (np.asarray(x) for x in (state.agent_pos, state.agent_vel, state.landmark_pos))
    for i in range(4):
        others = [j for j in range(4) if j != i]
        expected = np.concatenate(
            [vel[i], pos[i], (lm - pos[i]).ravel(), (pos[others] - pos[i]).ravel(), np.zeros(6)]
        )
        np.testing.assert_allclose(obs[i], expected, atol=1e-6)


def test_free_agent_physics():
    """A lone agent pushing +x: position moves with the old velocity, then
    v <- 0.75 v + 0.5 (accel 5, dt 0.1, damping 0.25, mass 1)."""
    env = envs.make("simple_spread", num_agents=1)
    state, _ = env.reset(jax.random.PRNGKey(0))
    x, v = float(state.agent_pos[0, 0]), 0.0
    step = jax.jit(env.step)
    for _ in range(10):
        state, ts = step(jax.random.PRNGKey(1), state, jnp.array([2]))
        x, v = x + 0.1 * v, 0.75 * v + 0.5
        np.testing.assert_allclose(float(state.agent_pos[0, 0]), x, atol=1e-5)
        np.testing.assert_allclose(float(state.agent_vel[0, 0]), v, atol=1e-5)
        assert float(state.agent_vel[0, 1]) == 0.0
    # the other actions: -x, -y, +y, no-op
    for action, direction in [(1, (-1, 0)), (3, (0, -1)), (4, (0, 1)), (0, (0, 0))]:
        s0 = state.replace(agent_vel=jnp.zeros((1, 2)))
        s1, _ = step(jax.random.PRNGKey(1), s0, jnp.array([action]))
        np.testing.assert_allclose(np.asarray(s1.agent_vel[0]), 0.5 * np.array(direction), atol=1e-6)


def test_contact_pushes_overlapping_agents_apart_and_costs_reward():
    env = envs.make("simple_spread", num_agents=2, num_landmarks=1)
    state = ss.SpreadState(
        agent_pos=jnp.array([[-0.05, 0.0], [0.05, 0.0]]),
        agent_vel=jnp.zeros((2, 2)),
        landmark_pos=jnp.array([[0.0, 0.0]]),
        time=jnp.zeros((), jnp.int32),
    )
    state2, ts = jax.jit(env.step)(jax.random.PRNGKey(0), state, jnp.array([0, 0]))
    vel = np.asarray(state2.agent_vel)
    # penetration 0.2: force 100 * 0.2 = 20 each, opposite, along x
    np.testing.assert_allclose(vel, [[-2.0, 0.0], [2.0, 0.0]], atol=1e-4)
    # still overlapping after the step (positions moved with the old velocity 0)
    np.testing.assert_allclose(np.asarray(ts.reward), [-0.5, -0.5])
    np.testing.assert_allclose(float(ts.group_reward), 0.5 * -0.05, atol=1e-6)
    assert float(ts.info["collisions"]) == 1.0
    assert float(ts.info["success"]) == 1.0  # the landmark is within 0.1 of an agent


def test_auto_reset_after_25_steps():
    env = envs.make("simple_spread")
    state, _ = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for t in range(1, 26):
        state, ts = step(jax.random.PRNGKey(t), state, jnp.array([1, 2, 3]))
        assert bool(ts.truncated) == (t == 25)
    assert int(state.time) == 0 and float(jnp.abs(state.agent_vel).max()) == 0.0
    np.testing.assert_array_equal(np.asarray(ts.obs), np.asarray(env.observe(state)[0]))
    assert not np.allclose(np.asarray(ts.obs), np.asarray(ts.final_obs))


def test_deterministic_for_a_key():
    env = envs.make("simple_spread")
    a = _rollout(env, jax.random.PRNGKey(5), 16, 60)
    b = _rollout(env, jax.random.PRNGKey(5), 16, 60)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_render():
    env = envs.make("simple_spread")
    state, _ = env.reset(jax.random.PRNGKey(0))
    img = env.render(state)
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    # an agent's centre is painted in the agent colour
    x, y = np.asarray(state.agent_pos[0])
    extent = 1.2  # every entity starts inside [-1, 1], so the view is [-1.2, 1.2]
    col = int((x + extent) / (2 * extent) * 400)
    row = int((extent - y) / (2 * extent) * 400)
    assert tuple(img[row, col]) in {(115, 243, 115), (243, 115, 115)}


def test_landmark_distance_converts_the_team_reward_to_the_sum_over_agents():
    """``sum_i r_i`` (JaxMARL's per-agent rewards summed) equals the team reward minus
    ``(N - 1)(1 - local_ratio)`` times the step's ``landmark_distance``."""
    env = envs.make("simple_spread")
    N, ratio = env.num_agents, env.params.local_ratio
    state, _ = env.reset(jax.random.PRNGKey(3))
    step = jax.jit(env.step)
    for t in range(10):
        actions = jax.random.randint(jax.random.PRNGKey(t), (N,), 0, env.num_actions)
        state, ts = step(jax.random.PRNGKey(100 + t), state, actions)
        per_agent = np.asarray(ts.reward) + float(ts.group_reward)  # JaxMARL's r_i
        team = float(ts.group_reward) + float(np.sum(ts.reward))
        distance = float(ts.info["landmark_distance"])
        assert distance > 0
        np.testing.assert_allclose(per_agent.sum(), team - (N - 1) * (1 - ratio) * distance, rtol=1e-5)


def test_continuous_actions_are_clipped_force_directions():
    env = envs.make("simple_spread", num_agents=3, action_type="continuous")
    space = env.action_space
    assert (space.kind, space.dim, env.action_dim) == ("continuous", 2, 2)
    assert not hasattr(env, "num_actions")
    state = ss.SpreadState(  # agents far apart: no contact force
        agent_pos=jnp.array([[-2.0, 0.0], [0.0, 2.0], [2.0, 0.0]]),
        agent_vel=jnp.zeros((3, 2)),
        landmark_pos=jnp.zeros((3, 2)),
        time=jnp.zeros((), jnp.int32),
    )
    actions = jnp.array([[3.0, -0.4], [-1.5, 7.0], [0.25, -1.0]])
    step = jax.jit(env.step)
    s_out, ts = step(jax.random.PRNGKey(0), state, actions)
    s_clip, _ = step(jax.random.PRNGKey(0), state, jnp.clip(actions, -1.0, 1.0))
    # the force is 5 * clip(a): from rest, v <- 5 * clip(a) * dt
    clipped = np.array([[1.0, -0.4], [-1.0, 1.0], [0.25, -1.0]])
    np.testing.assert_allclose(np.asarray(s_out.agent_vel), 0.5 * clipped, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(s_out.agent_vel), np.asarray(s_clip.agent_vel))
    assert ts.action_mask.shape == (3, 1) and bool(jnp.all(ts.action_mask))
    assert ts.obs.shape == (3, env.obs_dim)
    with pytest.raises(ValueError, match="action_type must be one of 'discrete', 'continuous'"):
        envs.make("simple_spread", action_type="box")
