"""Parity of ``simple_spread`` with JaxMARL's ``MPE_simple_spread_v3`` (optional).

Skipped unless ``jaxmarl`` is installed. The same state and actions must give the
same next state (positions, velocities), observations and per-agent rewards
(ours: ``reward[i] + group_reward``) to 1e-5, over thousands of random states and
over whole episodes, with either action type: discrete actions as they are, and
our continuous action ``a`` (drawn partly outside ``[-1, 1]^2``, which our step
clips) as JaxMARL's ``(0, relu(-a_x), relu(a_x), relu(-a_y), relu(a_y))`` of the
clipped ``a``. The one intended difference is the episode length: JaxMARL tests
``step >= 25`` before incrementing, so it ends after 26 steps, ours after 25.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jaxmarl = pytest.importorskip("jaxmarl")

from mapoca_jax import envs  # noqa: E402
from mapoca_jax.envs.simple_spread import SpreadState  # noqa: E402

ATOL = 1e-5
JAXMARL_ACTION_TYPE = {"discrete": "Discrete", "continuous": "Continuous"}


def _envs(n: int, action_type: str = "discrete"):
    ours = envs.make("simple_spread", num_agents=n, action_type=action_type)
    theirs = jaxmarl.make(
        "MPE_simple_spread_v3",
        num_agents=n,
        num_landmarks=n,
        action_type=JAXMARL_ACTION_TYPE[action_type],
    )
    return ours, theirs


def _random_actions(ours, key, shape: tuple[int, ...]) -> jax.Array:
    """Uniform actions ``[*shape]`` (discrete) or ``[*shape, 2]`` in ``[-1.5, 1.5]``
    (continuous: a third of the components outside ``[-1, 1]``, for the clip)."""
    if ours.action_dim:
        return jax.random.uniform(key, (*shape, ours.action_dim), minval=-1.5, maxval=1.5)
    return jax.random.randint(key, shape, 0, ours.num_actions)


def _jaxmarl_actions(actions: jax.Array) -> jax.Array:
    """Our actions ``[N]`` or ``[N, 2]`` as JaxMARL's: a discrete one as it is; a
    continuous ``a``, clipped as our step clips it, as the 5 numbers (no-op, -x,
    +x, -y, +y) ``(0, relu(-a_x), relu(a_x), relu(-a_y), relu(a_y))``."""
    if actions.ndim == 1:
        return actions
    a = jnp.clip(actions, -1.0, 1.0)
    push = jnp.stack([-a[:, 0], a[:, 0], -a[:, 1], a[:, 1]], axis=-1)
    return jnp.concatenate([jnp.zeros_like(a[:, :1]), jax.nn.relu(push)], axis=-1)


def _to_ours(st, n: int) -> SpreadState:
    """JaxMARL state -> ours (landmarks never move, so their velocity is dropped)."""
    return SpreadState(
        agent_pos=st.p_pos[:n],
        agent_vel=st.p_vel[:n],
        landmark_pos=st.p_pos[n:],
        time=jnp.asarray(st.step, jnp.int32),
    )


def _random_jaxmarl_state(theirs, key, n: int):
    """A JaxMARL state with agents spread out or crowded (many contacts), random
    velocities and a step count that does not end the episode at the next step."""
    k_reset, k_crowd, k_pos, k_vel, k_step = jax.random.split(key, 5)
    _, st = theirs.reset(k_reset)
    crowded = jax.random.bernoulli(k_crowd)
    half_width = jnp.where(crowded, 0.3, 1.5)
    agent_pos = jax.random.uniform(k_pos, (n, 2), minval=-1.0, maxval=1.0) * half_width
    agent_vel = jax.random.uniform(k_vel, (n, 2), minval=-2.0, maxval=2.0)
    return st.replace(
        p_pos=st.p_pos.at[:n].set(agent_pos),
        p_vel=st.p_vel.at[:n].set(agent_vel),
        step=jax.random.randint(k_step, (), 0, 24),
    )


def _their_step(theirs, key, st, actions):
    actions = _jaxmarl_actions(actions)
    acts = {a: actions[i] for i, a in enumerate(theirs.agents)}
    obs, st, rew, dones, _ = theirs.step_env(key, st, acts)
    return (
        st,
        jnp.stack([obs[a] for a in theirs.agents]),
        jnp.stack([rew[a] for a in theirs.agents]),
        dones["__all__"],
    )


def _close(a, b, what: str):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=ATOL, err_msg=what)


@pytest.mark.parametrize("n", [3, 2, 5])
def test_reset_matches(n):
    ours, theirs = _envs(n)
    keys = jax.random.split(jax.random.PRNGKey(n), 64)
    their_obs, st = jax.vmap(theirs.reset)(keys)
    state, ts = jax.vmap(ours.reset)(keys)
    _close(state.agent_pos, st.p_pos[:, :n], "agent_pos")
    _close(state.landmark_pos, st.p_pos[:, n:], "landmark_pos")
    _close(ts.obs, jnp.stack([their_obs[a] for a in theirs.agents], 1), "obs")


@pytest.mark.parametrize("n", [3, 2, 5])
def test_one_step_matches_on_random_states(n):
    ours, theirs = _envs(n)
    batch = 4096

    def one(key):
        k_state, k_act, k_ours, k_theirs = jax.random.split(key, 4)
        st = _random_jaxmarl_state(theirs, k_state, n)
        actions = _random_actions(ours, k_act, (n,))
        st2, obs, rew, done = _their_step(theirs, k_theirs, st, actions)
        state2, ts = ours.step(k_ours, _to_ours(st, n), actions)
        return st2, obs, rew, done, state2, ts

    st2, obs, rew, done, state2, ts = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(7), batch))
    assert not bool(jnp.any(done)) and not bool(jnp.any(ts.done))
    # the random states do exercise the contact forces and the collision penalty
    assert float(jnp.mean(ts.info["collisions"] > 0)) > 0.2
    _close(state2.agent_pos, st2.p_pos[:, :n], "agent_pos")
    _close(state2.agent_vel, st2.p_vel[:, :n], "agent_vel")
    _close(state2.landmark_pos, st2.p_pos[:, n:], "landmark_pos")
    np.testing.assert_array_equal(np.asarray(state2.time), np.asarray(st2.step))
    _close(ts.obs, obs, "obs")
    _close(ts.final_obs, obs, "final_obs")
    _close(ts.reward + ts.group_reward[:, None], rew, "per-agent reward")


@pytest.mark.parametrize(("n", "action_type"), [(3, "discrete"), (4, "discrete"), (3, "continuous")])
def test_episodes_match(n, action_type):
    """25-step episodes from the same key and actions; JaxMARL's 26th step is not
    compared (ours has already truncated and reset by then)."""
    ours, theirs = _envs(n, action_type)
    batch, horizon = 1024, ours.max_steps

    def episode(key):
        k_reset, k_act, k_steps = jax.random.split(key, 3)
        _, st = theirs.reset(k_reset)
        state, _ = ours.reset(k_reset)
        actions = _random_actions(ours, k_act, (horizon, n))

        def body(carry, xs):
            st, state = carry
            key, act = xs
            st2, obs, rew, done = _their_step(theirs, key, st, act)
            state2, ts = ours.step(key, state, act)
            out = (st2.p_pos[:n], st2.p_vel[:n], obs, rew, done, ts.final_obs, ts.reward, ts.group_reward)
            # ours' returned state is already the next episode's at the truncation
            # step; the true last state is compared through final_obs.
            return (st2, state2), out + (state2.agent_pos, state2.agent_vel, ts.truncated, ts.terminated)

        (st, _), outs = jax.lax.scan(body, (st, state), (jax.random.split(k_steps, horizon), actions))
        done26 = _their_step(theirs, k_steps, st, actions[0])[3]
        return outs + (done26,)

    outs = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(11), batch))
    pos, vel, obs, rew, done, final_obs, reward, group, our_pos, our_vel, truncated, terminated, done26 = outs
    # the free-running episodes do exercise the contact forces: about half of them
    # have a collision (what makes an individual reward negative)
    assert float(jnp.mean(jnp.any(reward < 0, axis=(1, 2)))) > 0.3
    _close(final_obs, obs, "obs over the episode")
    _close(reward + group[..., None], rew, "rewards over the episode")
    _close(our_pos[:, :-1], pos[:, :-1], "positions before the last step")
    _close(our_vel[:, :-1], vel[:, :-1], "velocities before the last step")
    _close(final_obs[:, :, :, 2:4], pos, "positions at every step (obs)")
    _close(final_obs[:, :, :, 0:2], vel, "velocities at every step (obs)")
    assert not bool(jnp.any(done)) and bool(jnp.all(done26)), "JaxMARL ends after 26 steps"
    assert not bool(jnp.any(terminated))
    np.testing.assert_array_equal(np.asarray(truncated).any(0), np.arange(horizon) == horizon - 1)
    assert bool(jnp.all(truncated[:, -1]))
