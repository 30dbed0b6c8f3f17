"""Frame stacking: each slot sees its own agent's last k observations, from zeros."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_baton_pass import ENV as BATON_PASS
from test_baton_pass import LEFT, NOOP, UP, make_state

from mapoca_jax import envs
from mapoca_jax.envs.frame_stack import FrameStack, FrameStackState

K = 3


def _reference(inner_obs, active, spawned):
    """Each slot's last K observations (oldest first), restarted from zeros where
    a new agent takes the slot or the slot is empty: ``[T, B, A, K * D]`` from the
    task's own ``[T, B, A, D]`` view."""
    T, B, A, D = inner_obs.shape
    frames = np.zeros((B, A, K, D), np.float32)
    out = []
    for t in range(T):
        restart = spawned[t] | ~active[t]
        frames = np.where(restart[..., None, None], 0.0, frames)
        frames = np.concatenate([frames[:, :, 1:], inner_obs[t][:, :, None]], axis=2)
        out.append(frames.reshape(B, A, K * D).copy())
    return np.stack(out)


def test_each_slot_sees_its_own_agents_last_k_observations():
    """Random play on Baton Pass, over auto-resets, agents leaving their slots and
    agents spawned into them: the stacked view equals the frames of each agent's
    own life."""
    inner, env = envs.make("baton_pass"), envs.make("baton_pass", frame_stack=K)
    assert isinstance(env, FrameStack) and env.obs_dim == K * inner.obs_dim
    B, T = 16, 160

    @jax.jit
    def play(key):
        k0, key = jax.random.split(key)
        state, ts = jax.vmap(env.reset)(jax.random.split(k0, B))

        def body(state, k):
            ka, ks = jax.random.split(k)
            actions = jax.random.randint(ka, (B, env.num_agents), 0, env.num_actions)
            new, ts = jax.vmap(env.step)(jax.random.split(ks, B), state, actions)
            view = jax.vmap(inner.observe)(new.inner)[0]
            return new, (ts.obs, view, ts.active, ts.spawned, ts.done)

        first = (ts.obs, jax.vmap(inner.observe)(state.inner)[0], ts.active, ts.spawned, ts.done)
        _, rest = jax.lax.scan(body, state, jax.random.split(key, T))
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)

    stacked, view, active, spawned, done = jax.device_get(play(jax.random.key(5)))
    np.testing.assert_array_equal(stacked, _reference(view, active, spawned))
    assert done.sum() > 0  # episodes restarted within the trajectory
    assert (active[:-1] & ~active[1:]).sum() > 0  # agents left their slots
    assert (spawned[1:] & ~done[1:, :, None]).sum() > 0  # agents spawned mid-episode


def test_a_slot_refilled_in_the_step_its_agent_left_starts_from_zeros():
    """Slot A-1's agent walks into a wall while slot 0 presses the button: the new
    agent in slot A-1 sees zeros before its first frame, slot 0 its own history."""
    env = FrameStack(BATON_PASS, K)
    A, D = env.num_agents, BATON_PASS.obs_dim
    pos = [[8, 4]] + [[5, 5]] * (A - 2) + [[0, 3]]
    inner = make_state(
        BATON_PASS, pos, can_eat=[False] * A, can_press=[True] + [False] * (A - 1), food_present=False
    )
    history = jnp.arange(1.0, 1.0 + A * K * D).reshape(A, K, D)  # nonzero frames of the old agents
    state = FrameStackState(inner, history * inner.active[:, None, None])
    actions = jnp.asarray([UP] + [NOOP] * (A - 2) + [LEFT], jnp.int32)
    new, ts = jax.jit(env.step_no_reset)(jax.random.key(0), state, actions)
    assert bool(ts.active[A - 1]) and bool(ts.spawned[A - 1]) and not bool(ts.done)
    frames = np.asarray(ts.obs).reshape(A, K, D)
    own = np.asarray(BATON_PASS.observe(new.inner)[0])
    np.testing.assert_array_equal(frames[A - 1, :-1], 0.0)
    np.testing.assert_array_equal(frames[A - 1, -1], own[A - 1])
    np.testing.assert_array_equal(frames[0, :-1], np.asarray(history[0, 1:]))
    np.testing.assert_array_equal(frames[0, -1], own[0])


def test_frame_stack_is_checked_and_1_is_the_task_itself():
    assert type(envs.make("dungeon_escape", frame_stack=1)).__name__ == "DungeonEscape"
    for bad in (0, 65, 2.0, True, "3"):
        with pytest.raises(ValueError, match="frame_stack"):
            envs.make("dungeon_escape", frame_stack=bad)
