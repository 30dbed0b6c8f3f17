"""Pieces every on-policy algorithm here shares: the trajectory, lambda-returns,
masked statistics and the PPO clipped policy loss.

Shapes: ``T`` steps, ``B`` environments, ``A`` agent slots, ``D`` observation
size, ``U`` actions.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class HParams:
    """Hyperparameters that may differ between members of one vmapped sweep.

    Each field is a float array (a scalar for one run, ``[S]`` under ``vmap``)."""

    learning_rate: jax.Array
    ent_coef: jax.Array
    clip_eps: jax.Array
    gamma: jax.Array
    gae_lambda: jax.Array
    vf_coef: jax.Array


@struct.dataclass
class Trajectory:
    """One rollout segment, ``[T, B, ...]``.

    ``obs``, ``active``, ``action_mask``: what the agents saw when acting at t;
    ``spawned [T, B, A]``: which of them are new in that observation (created by
    the step that produced it, or by the episode's reset; implies ``active``).
    ``action``, ``log_prob``: what they did (zero for inactive slots).
    ``reward [T, B, A]`` individual rewards, ``group_reward [T, B]``.
    ``terminated``, ``truncated [T, B]``: how the episode ended at t, if it did.
    ``next_active [T, B, A]``: who was live in the true next observation (the final
    one of an episode that ended at t); ``next_spawned [T, B, A]``: which of them
    step t created (a slot live at t and t + 1 holds another agent at t + 1 where
    this is set: the agent of t left and a new one took its place).
    ``critic``: what the algorithm's critic computed during the rollout, with the
    parameters that collected the data (e.g. baselines, bootstrap values)."""

    obs: jax.Array
    active: jax.Array
    spawned: jax.Array
    action_mask: jax.Array
    action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    group_reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    next_active: jax.Array
    next_spawned: jax.Array
    critic: dict[str, jax.Array]

    @property
    def team_reward(self) -> jax.Array:
        """``r_t = group_reward_t + sum_i reward_t^i`` ``[T, B]`` (inactive slots hold 0)."""
        return self.group_reward + jnp.sum(self.reward, axis=-1)

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


def lambda_returns(
    reward: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: jax.Array,
    lam: jax.Array,
) -> jax.Array:
    """TD(lambda) returns computed backwards over a segment of ``T`` steps.

    ``G_t = r_t + gamma * [(1 - lam) V'_t + lam G_{t+1}]`` where ``V'_t`` is the
    value of the true next state (``next_value``). Where the episode ended at t the
    bracket becomes ``V'_t`` (truncated: bootstrap from the final observation) or 0
    (terminated). At the end of the segment ``G_T`` is taken as ``V'_{T-1}``.

    All arrays are ``[T, ...]`` with the same trailing shape (``[T, B]`` for a group
    return, ``[T, B, A]`` for per-agent returns); returns have that shape too."""
    terminated = terminated.astype(bool)
    done = done.astype(bool)

    def backwards(g_next, x):
        r, v, term, end = x
        bracket = jnp.where(end, jnp.where(term, 0.0, v), (1.0 - lam) * v + lam * g_next)
        g = r + gamma * bracket
        return g, g

    _, returns = jax.lax.scan(backwards, next_value[-1], (reward, next_value, terminated, done), reverse=True)
    return returns


def group_return(traj: Trajectory, hp: HParams) -> jax.Array:
    """The group lambda-return ``G_t [T, B]`` of the team reward, bootstrapped from
    the group value of the true next state, ``traj.critic["next_value"] [T, B]``."""
    return lambda_returns(
        traj.team_reward, traj.critic["next_value"], traj.terminated, traj.done, hp.gamma, hp.gae_lambda
    )


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over the entries where ``mask``; 0 when the mask is empty."""
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def normalize(x: jax.Array, mask: jax.Array, eps: float = 1e-8) -> jax.Array:
    """``(x - mean) / (std + eps)`` over the masked entries; masked-out entries become 0."""
    mean = masked_mean(x, mask)
    var = masked_mean(jnp.square(x - mean), mask)
    return jnp.where(mask, (x - mean) / (jnp.sqrt(var) + eps), 0.0)


def log_prob_and_entropy(logits: jax.Array, actions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Categorical ``log pi(a)`` and entropy from masked logits ``[..., U]``."""
    log_p = jax.nn.log_softmax(logits, axis=-1)
    chosen = jnp.take_along_axis(log_p, actions[..., None], axis=-1)[..., 0]
    entropy = -jnp.sum(jnp.exp(log_p) * log_p, axis=-1)
    return chosen, entropy


def sample_categorical(key: jax.Array, probs: jax.Array) -> jax.Array:
    """Actions ``[...]`` drawn from the distributions ``probs [..., U]`` (a policy,
    ``softmax`` of the actor's logits) by inverting the CDF.

    With ``c_j = p_0 + ... + p_j`` summed in order (so ``c`` never decreases and an
    action of probability 0 adds exactly 0) and ``t = u c_{U-1}``, ``u ~ U[0, 1)``,
    the action is the first ``j`` with ``c_j > t``: ``#{j < U-1 : c_j <= t}``. An
    action with ``p_j = 0`` (a masked logit) is never drawn, and ``t < c_{U-1}``
    also for ``u`` at its largest value. Same distribution as
    ``jax.random.categorical`` (a Gumbel argmax), whose variadic argmax is the
    slowest kernel of a small rollout step on XLA's CPU backend."""
    cdf = [probs[..., 0]]
    for j in range(1, probs.shape[-1]):
        cdf.append(cdf[-1] + probs[..., j])
    t = jax.random.uniform(key, probs.shape[:-1]) * cdf[-1]
    action = jnp.zeros(t.shape, jnp.int32)
    for c in cdf[:-1]:
        action += (c <= t).astype(jnp.int32)
    return action


def ppo_policy_loss(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantage: jax.Array,
    mask: jax.Array,
    clip_eps: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """PPO's clipped surrogate, averaged over the masked (step, agent) entries.

    ``L = -mean min(rho A, clip(rho, 1 - eps, 1 + eps) A)`` with
    ``rho = exp(log_prob - old_log_prob)``. Returns ``(loss, clip_fraction)``."""
    ratio = jnp.exp(log_prob - old_log_prob)
    unclipped = ratio * advantage
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantage
    loss = -masked_mean(jnp.minimum(unclipped, clipped), mask)
    clip_fraction = masked_mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32), mask)
    return loss, clip_fraction


class Algorithm(NamedTuple):
    """What an algorithm supplies to the shared trainer (all pure functions).

    ``init(key, obs [A, D], actions [A], active [A]) -> critic_params``
    ``rollout(critic_params, obs, actions, active, spawned, next_obs, next_active, next_spawned, policy)
    -> dict``
        evaluated on ``[..., B, ...]`` batches (the trainer passes a whole segment,
        ``[T, B, ...]``) with the parameters that act; ``spawned`` and
        ``next_spawned`` are the trajectory's (the new agents of the current and of
        the true next observation); ``policy [..., B, A, U]`` holds the acting
        policy's action probabilities (COMA's baseline needs them). Becomes
        ``Trajectory.critic``.
    ``targets(traj, hparams, critic_params) -> (targets dict, advantage [T, B, A], critic_params)``
        returns/targets for the critic loss and the per-agent advantage before
        normalisation; the critic parameters come back with any statistics that
        are set rather than learned refreshed (MAPPO's value normaliser; losses see
        those only through ``stop_gradient``).
    ``critic_loss(critic_params, batch, targets, hparams) -> (loss, metrics)``
        on a minibatch of flattened env-steps ``[M, ...]``.
    """

    name: str
    init: Any
    rollout: Any
    targets: Any
    critic_loss: Any
