"""Acting in environments: the policy acts on the live slots, the environments step.

``act_and_step`` is that one step (``live_actions``, then the environment's
step), shared by the trainer's rollout scan (``mapoca_jax.trainer``, which takes
the log-probabilities of the actions between the two: ``env.step_batch`` over
``[B]`` environments), by
evaluation (``first_episodes``: a scan of ``env.step`` vmapped over
``[num_envs]``) and by GIF recording (``record``: ``env.step_no_reset`` on one
environment, stepped from the host because every state is rendered there).

A ``Policy`` maps ``(key, obs [..., A, D], action_mask [..., A, U])`` to actions
``[..., A]``: ``uniform_policy`` (uniform among the available actions) or
``actor_policy`` (a trained actor, greedy or sampled).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mapoca_jax import envs
from mapoca_jax.algos.losses import sample_categorical
from mapoca_jax.networks import masked_logits

# policy(key, obs [..., A, D], action_mask [..., A, U]) -> actions [..., A]
Policy = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
# step(key, state, actions) -> (state, TimeStep): env.step, env.step_batch, ...
Step = Callable[[jax.Array, Any, jax.Array], tuple[Any, envs.TimeStep]]


def uniform_policy(key: jax.Array, obs: jax.Array, action_mask: jax.Array) -> jax.Array:
    """Uniformly random among each agent's available actions ``[..., A]`` (action 0
    for an agent with none: ``networks.masked_logits``)."""
    return jax.random.categorical(key, masked_logits(jnp.zeros(action_mask.shape), action_mask))


def actor_policy(actor: Any, actor_params: Any, greedy: bool) -> Policy:
    """The policy of ``actor`` (a ``networks.Actor``) with ``actor_params``: the most
    likely available action of every agent (``greedy``) or one sampled from the
    actor's probabilities."""

    def policy(key: jax.Array, obs: jax.Array, action_mask: jax.Array) -> jax.Array:
        logits = actor.apply(actor_params, obs, action_mask)
        return jnp.argmax(logits, -1) if greedy else sample_categorical(key, jax.nn.softmax(logits, -1))

    return policy


def live_actions(
    policy: Policy, key: jax.Array, obs: jax.Array, action_mask: jax.Array, active: jax.Array
) -> jax.Array:
    """``policy``'s actions ``[..., A]`` on the live slots (``active [..., A]``), 0 on
    the empty ones (which the environment ignores)."""
    return jnp.where(active, policy(key, obs, action_mask), 0)


def act_and_step(
    policy: Policy,
    step: Step,
    key_act: jax.Array,
    key_env: jax.Array,
    env_state: Any,
    obs: jax.Array,
    action_mask: jax.Array,
    active: jax.Array,
) -> tuple[Any, envs.TimeStep, jax.Array]:
    """One step: ``policy`` acts (with ``key_act``) on the live slots
    (``live_actions``), then ``step`` advances the environments with ``key_env``.
    ``obs [..., A, D]``, ``action_mask [..., A, U]``, ``active [..., A]``; returns
    ``(env_state, ts, actions [..., A])``."""
    action = live_actions(policy, key_act, obs, action_mask, active)
    env_state, ts = step(key_env, env_state, action)
    return env_state, ts, action


def first_episodes(
    env: envs.Env, key: jax.Array, num_envs: int, policy: Policy = uniform_policy
) -> dict[str, np.ndarray]:
    """Team return, success and length of each environment's first episode ``[num_envs]``
    (and whether it ``finished`` within ``env.max_steps`` steps) under ``policy``
    (a batched policy: obs ``[num_envs, A, D]``)."""
    batched_step = jax.vmap(env.step)

    def step(k: jax.Array, state: Any, actions: jax.Array) -> tuple[Any, envs.TimeStep]:
        return batched_step(jax.random.split(k, num_envs), state, actions)

    def run(key):
        k_reset, k_steps = jax.random.split(key)
        state, ts = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        zeros = jnp.zeros((num_envs,), jnp.float32)
        carry = (state, ts, zeros, zeros, zeros, jnp.zeros((num_envs,), bool))

        def body(carry, k):
            state, ts, ret, success, length, finished = carry
            ka, ks = jax.random.split(k)
            state, ts, _ = act_and_step(policy, step, ka, ks, state, ts.obs, ts.action_mask, ts.active)
            live = ~finished
            ret = ret + live * (ts.group_reward + ts.reward.sum(-1))
            success = success + live * ts.info.get("success", jnp.zeros_like(ret))
            length = length + live
            return (state, ts, ret, success, length, finished | ts.done), None

        (_, _, ret, success, length, finished), _ = jax.lax.scan(
            body, carry, jax.random.split(k_steps, env.max_steps)
        )
        return {"return": ret, "success": success, "length": length, "finished": finished}

    return jax.device_get(jax.jit(run)(key))


def record(
    env: envs.Env, key: jax.Array, policy: Policy | None = None, max_frames: int | None = None
) -> list[np.ndarray]:
    """Frames ``[H, W, 3] uint8`` of one episode, first observation to the final one
    (at most ``max_frames`` steps, ``env.max_steps`` by default).

    ``policy(key, obs [A, D], action_mask [A, U]) -> actions [A]``; uniform over
    available actions when None. Stepped from the host (one jitted policy call and
    one jitted ``env.step_no_reset`` per step) so that every state is rendered."""
    act = jax.jit(policy or uniform_policy)
    step = jax.jit(env.step_no_reset)
    key, k_reset = jax.random.split(key)
    state, ts = jax.jit(env.reset)(k_reset)
    frames = [env.render(state)]
    for _ in range(max_frames or env.max_steps):
        key, k_act, k_step = jax.random.split(key, 3)
        state, ts, _ = act_and_step(act, step, k_act, k_step, state, ts.obs, ts.action_mask, ts.active)
        frames.append(env.render(state))
        if bool(ts.terminated | ts.truncated):
            break
    return frames
