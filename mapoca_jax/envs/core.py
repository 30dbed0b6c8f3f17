"""The environment API shared by every task: padded agent slots, masks, auto-reset.

Every environment is pure-functional and array-first. An environment has a fixed
number of agent slots ``A`` (``env.num_agents``); which slots hold a live agent at
a given moment is the boolean mask ``active [A]``. Agents may leave a slot (die,
exit) or appear in one (spawn) at any step. An inactive slot has an all-zero
observation, an all-false action mask, zero individual reward, and its action is
ignored by the world.

Agent identity: ``spawned [A]`` marks the slots whose agent was created by the
step (or by the reset) that produced the observation. A slot is one agent's from
the step it is spawned until the first step at which it is inactive or spawned
again; so a slot that an agent leaves and a new one fills within the same step
is active before and after it and spawned after it. Every slot that becomes
active is spawned, and at the first observation of an episode ``spawned ==
active``.

    state, ts = env.reset(key)
    state, ts = env.step(key, state, actions)      # actions: env.action_space's [A, ...]

Actions (``env.action_space``, an :class:`ActionSpace`): a discrete task has
``env.num_actions`` actions, ``actions int32 [A]`` and ``action_mask [A, U]``
saying which of them each slot may take now; a continuous task has
``env.action_dim`` and ``actions float32 [A, action_dim]`` in ``[-1, 1]``
(``step`` clips anything outside), with ``action_mask [A, 1]`` equal to
``active`` (a continuous action is never masked in part).

``step`` auto-resets: when an episode ends (``ts.terminated | ts.truncated``) the
returned state and ``ts.obs`` / ``ts.active`` / ``ts.spawned`` / ``ts.action_mask``
already belong to a fresh episode, while ``ts.final_obs`` / ``ts.final_active`` /
``ts.final_spawned`` hold the true last observation of the episode that ended, so
a learner can bootstrap a truncated episode from it. When no episode ends,
``final_obs`` equals ``obs`` (and the other two likewise).
``env.step_batch(key, states, actions)`` steps a batch of environments the same
way, drawing fresh episodes only at steps where one ended (what the trainer uses).

A task subclasses :class:`Env` and writes three functions of its own state:
``_reset(key) -> state``, ``_transition(key, state, actions) -> Transition`` and
``_observe(state) -> (obs, active, action_mask)``. A task in which agents appear
mid-episode reports them in ``Transition.spawned``; the rest leave it unset (no
agent created). Its parameters are a frozen dataclass validated by
:func:`mapoca_jax.envs.registry.make`, where the task registers itself.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@dataclasses.dataclass(frozen=True)
class ActionSpace:
    """What one agent's action is (``env.action_space``).

    ``kind="discrete"``: one of ``n`` actions, ``int32 []`` per agent, masked by
    ``action_mask [n]``. ``kind="continuous"``: a vector of ``dim`` numbers in
    ``[-1, 1]``, ``float32 [dim]`` per agent; its mask has one entry (the agent may
    act). ``shape``/``dtype`` are one agent's action's, ``mask_size`` the last axis
    of ``action_mask``."""

    kind: str
    n: int = 0
    dim: int = 0

    def __post_init__(self) -> None:
        ok = (self.kind == "discrete" and self.n >= 1 and self.dim == 0) or (
            self.kind == "continuous" and self.dim >= 1 and self.n == 0
        )
        if not ok:
            raise ValueError(f"invalid action space {self}: discrete needs n >= 1, continuous dim >= 1")

    @property
    def discrete(self) -> bool:
        return self.kind == "discrete"

    @property
    def shape(self) -> tuple[int, ...]:
        return () if self.discrete else (self.dim,)

    @property
    def dtype(self) -> Any:
        return jnp.int32 if self.discrete else jnp.float32

    @property
    def mask_size(self) -> int:
        return self.n if self.discrete else 1

    def zeros(self, batch: tuple[int, ...]) -> jax.Array:
        """No-op actions ``[*batch, *shape]`` (what an empty slot holds)."""
        return jnp.zeros((*batch, *self.shape), self.dtype)

    def __str__(self) -> str:
        return f"{self.n} discrete actions" if self.discrete else f"continuous actions of size {self.dim}"


@struct.dataclass
class TimeStep:
    """What one call of ``reset`` or ``step`` returns beside the state.

    Shapes for ``A`` slots, observation size ``D`` and ``U`` actions (``U = 1``
    for a continuous task): obs ``[A, D] f32``, active ``[A] bool``, action_mask
    ``[A, U] bool``,
    reward ``[A] f32`` (individual rewards of the agents that acted),
    group_reward ``[] f32``, terminated ``[] bool``, truncated ``[] bool``,
    spawned ``[A] bool`` (slot i's agent in ``obs`` is new: created by this step,
    or by the reset that started the episode ``obs`` belongs to; implies active),
    final_obs ``[A, D] f32``, final_active ``[A] bool`` and final_spawned ``[A]
    bool`` (the episode's true last observation when it ended at this step, with
    the agents this step created, else equal to obs/active/spawned) and info, a
    dict of scalar arrays (e.g. ``success``).
    """

    obs: jax.Array
    active: jax.Array
    spawned: jax.Array
    action_mask: jax.Array
    reward: jax.Array
    group_reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    final_active: jax.Array
    final_spawned: jax.Array
    info: dict[str, jax.Array]

    @property
    def done(self) -> jax.Array:
        """True where an episode ended at this step (either way)."""
        return self.terminated | self.truncated


@struct.dataclass
class Transition:
    """What a task's ``_transition`` reports about one step of its world."""

    state: Any
    reward: jax.Array  # [A], zero in slots that did not act
    group_reward: jax.Array  # []
    terminated: jax.Array  # [] bool: the episode reached a terminal state
    truncated: jax.Array  # [] bool: a task-specific cap (the time limit is added by Env)
    info: dict[str, jax.Array]
    # [A] bool: the slots that received a new agent at this step (None: none did).
    # A task where agents appear must set it; Env keeps only the active slots.
    spawned: jax.Array | None = None


class Env:
    """Base class of every task (the only level of inheritance in the package).

    Subclasses set ``params`` (a frozen dataclass with at least ``max_steps``),
    ``num_agents``, ``obs_dim`` and either ``num_actions`` (discrete actions) or
    ``action_dim`` (continuous ones, in ``[-1, 1]``), keep the episode's step count
    in ``state.time``, and implement ``_reset``, ``_transition`` and ``_observe``.
    ``info_keys`` names the scalar entries of ``info`` (always present, also at
    reset, so that every TimeStep has the same structure).
    """

    name: ClassVar[str] = "env"
    info_keys: ClassVar[tuple[str, ...]] = ("success",)

    def __init__(self, params: Any):
        self.params = params

    # -- to be written by each task -------------------------------------------------
    num_agents: int
    obs_dim: int
    num_actions: int  # a discrete task's number of actions
    action_dim: int = 0  # a continuous task's action size (0: the task is discrete)

    def _reset(self, key: jax.Array) -> Any:
        raise NotImplementedError

    def _transition(self, key: jax.Array, state: Any, actions: jax.Array) -> Transition:
        raise NotImplementedError

    def _observe(self, state: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
        raise NotImplementedError

    # -- the public, pure API ---------------------------------------------------------
    @property
    def max_steps(self) -> int:
        return int(self.params.max_steps)

    @property
    def action_space(self) -> ActionSpace:
        """One agent's action (:class:`ActionSpace`)."""
        if self.action_dim:
            return ActionSpace("continuous", dim=int(self.action_dim))
        return ActionSpace("discrete", n=int(self.num_actions))

    def reset(self, key: jax.Array) -> tuple[Any, TimeStep]:
        """Start an episode: ``(state, ts)`` with zero rewards and no episode end;
        every live agent is new (``spawned == active``)."""
        state = self._reset(key)
        obs, active, mask = self._observe_masked(state)
        A = self.num_agents
        ts = TimeStep(
            obs=obs,
            active=active,
            spawned=active,
            action_mask=mask,
            reward=jnp.zeros((A,), jnp.float32),
            group_reward=jnp.zeros((), jnp.float32),
            terminated=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            final_obs=obs,
            final_active=active,
            final_spawned=active,
            info={k: jnp.zeros((), jnp.float32) for k in self.info_keys},
        )
        self._check_shapes(ts)
        return state, ts

    def step(self, key: jax.Array, state: Any, actions: jax.Array) -> tuple[Any, TimeStep]:
        """Advance one step; auto-resets when the episode ends (see module doc)."""
        key_step, key_reset = jax.random.split(key)
        state, ts = self.step_no_reset(key_step, state, actions)
        fresh = self._reset(key_reset)
        return _restart_where(ts.done, fresh, self._observe_masked(fresh), state, ts)

    def step_batch(self, key: jax.Array, state: Any, actions: jax.Array) -> tuple[Any, TimeStep]:
        """One step of ``B`` environments (batched ``state``, ``actions [B, A]``) from
        one key: environment ``b`` steps with ``keys[0, b]`` and, if its episode
        ended, restarts from ``reset(keys[1, b])``, ``keys = split_keys(key, (2, B))``.

        Equal to ``step`` on every environment except for how the keys are made, and
        cheaper: the fresh episodes are drawn only at steps where some episode of
        the batch ended (a ``lax.cond`` outside the vmap, where ``step`` computes a
        reset at every step and selects it), and the keys come from one split.
        (Under a further ``vmap`` the cond becomes a select and both branches run.)"""
        B = actions.shape[0]
        keys = split_keys(key, (2, B))
        state, ts = jax.vmap(self.step_no_reset)(keys[0], state, actions)
        done = ts.done  # [B]

        def with_resets(operand):
            fresh = jax.vmap(self._reset)(keys[1])
            return _restart_where(done, fresh, jax.vmap(self._observe_masked)(fresh), *operand)

        return jax.lax.cond(jnp.any(done), with_resets, lambda operand: operand, (state, ts))

    def step_no_reset(self, key: jax.Array, state: Any, actions: jax.Array) -> tuple[Any, TimeStep]:
        """One step without the auto-reset: the state and observation stay those of
        the episode, also when it ends (``ts.obs == ts.final_obs``, ``ts.spawned ==
        ts.final_spawned``: the agents this step created)."""
        space = self.action_space
        actions = jnp.asarray(actions, space.dtype)
        if not space.discrete:  # the contract's range, whatever the policy sampled
            actions = jnp.clip(actions, -1.0, 1.0)
        chex.assert_shape(actions, (self.num_agents, *space.shape))
        tr = self._transition(key, state, actions)
        terminated = jnp.asarray(tr.terminated, bool)
        truncated = (jnp.asarray(tr.truncated, bool) | (tr.state.time >= self.max_steps)) & ~terminated
        obs, active, mask = self._observe_masked(tr.state)
        spawned = jnp.zeros_like(active) if tr.spawned is None else jnp.asarray(tr.spawned, bool) & active
        ts = TimeStep(
            obs=obs,
            active=active,
            spawned=spawned,
            action_mask=mask,
            reward=jnp.asarray(tr.reward, jnp.float32),
            group_reward=jnp.asarray(tr.group_reward, jnp.float32),
            terminated=terminated,
            truncated=truncated,
            final_obs=obs,
            final_active=active,
            final_spawned=spawned,
            info={k: jnp.asarray(tr.info[k], jnp.float32) for k in self.info_keys},
        )
        self._check_shapes(ts)
        return tr.state, ts

    def observe(self, state: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(obs [A, D], active [A], action_mask [A, U])`` of a state."""
        return self._observe_masked(state)

    def render(self, state: Any) -> np.ndarray:
        """An RGB frame ``[H, W, 3] uint8`` of the arena (host-side, not jittable)."""
        raise NotImplementedError(f"{self.name} has no renderer")

    def _check_shapes(self, ts: TimeStep) -> None:
        # The slot contract's shapes, checked when traced (no cost in the compiled step).
        A, D, U = self.num_agents, self.obs_dim, self.action_space.mask_size
        chex.assert_shape((ts.obs, ts.final_obs), (A, D))
        chex.assert_shape((ts.active, ts.spawned, ts.reward, ts.final_active, ts.final_spawned), (A,))
        chex.assert_shape(ts.action_mask, (A, U))
        chex.assert_shape((ts.group_reward, ts.terminated, ts.truncated), ())

    def _observe_masked(self, state: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
        # Enforce the slot contract once for every task: inactive slots see zeros
        # and may take no action.
        obs, active, mask = self._observe(state)
        active = jnp.asarray(active, bool)
        obs = jnp.where(active[:, None], jnp.asarray(obs, jnp.float32), 0.0)
        mask = jnp.asarray(mask, bool) & active[:, None]
        return obs, active, mask

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params})"


def split_keys(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """``jax.random.split(key, shape)``, except for ``unsafe_rbg`` keys, whose keys
    are the next words of the generator's output instead. That key type's own split
    draws ten times the words it keeps (every tenth), and is the slower (the
    figures: benchmarks/README.md); neither way carries an independence guarantee
    for it. (For ``threefry2x32`` and ``rbg`` keys the split is the cheaper, and is
    kept.)"""
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    if not typed or str(jax.random.key_impl(key)) != "unsafe_rbg":
        return jax.random.split(key, shape)
    words = jax.random.bits(key, tuple(shape) + jax.random.key_data(key).shape, jnp.uint32)
    return jax.random.wrap_key_data(words, impl="unsafe_rbg")


def _restart_where(done: jax.Array, fresh: Any, fresh_view: tuple, state: Any, ts: TimeStep):
    """Auto-reset: where ``done`` (a scalar, or ``[B]`` for a batch) the fresh
    episode's state and first ``(obs, active, action_mask)`` replace the ended
    one's, its live agents all new (``spawned = active``); ``ts.final_obs`` /
    ``final_active`` / ``final_spawned`` keep the episode's true last view."""
    pick = lambda f, s: jnp.where(done.reshape(done.shape + (1,) * (s.ndim - done.ndim)), f, s)
    obs, active, mask = fresh_view
    state = jax.tree.map(pick, fresh, state)
    return state, ts.replace(
        obs=pick(obs, ts.obs),
        active=pick(active, ts.active),
        spawned=pick(active, ts.spawned),
        action_mask=pick(mask, ts.action_mask),
    )


def require(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition`` (for the parameter checks
    of a task's ``validate``)."""
    if not condition:
        raise ValueError(message)
