"""The trainer: rollouts, returns and PPO-style updates in one compiled program.

Read top to bottom, ``make_trainer`` is the whole algorithm loop:

1. ``rollout``: ``lax.scan`` over ``num_steps`` steps of ``num_envs`` vmapped
   environments; the shared actor samples an action for every live slot. Then the
   algorithm's critic evaluates what it needs (baselines, bootstrap values) on the
   whole segment at once, with the same parameters, given the actor's action
   probabilities too.
2. ``algo.targets``: lambda-returns and per-agent advantages, normalised over the
   live (step, agent) entries of the batch.
3. ``update``: ``num_epochs`` x ``num_minibatches`` Adam steps on
   ``L = L_clip + L_critic - ent_coef * H``, all inside ``lax.scan``.

``make_train(config)`` returns ``train(key, hparams=None)``, the whole run as one
pure function (``jax.jit`` it, or ``jax.vmap`` it over keys and hyperparameters).
The command line runs the same updates in jitted chunks so that the host can log,
plot and checkpoint in between::

    python -m mapoca_jax.train --env dungeon_escape
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import datetime
import hashlib
import json
import math
import os
import signal
import sys
import time
from collections.abc import Collection, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from mapoca_jax import algos, checkpoint, distributed, envs, stats
from mapoca_jax.algos.common import (
    HParams,
    Trajectory,
    log_prob_and_entropy,
    masked_mean,
    normalize,
    ppo_policy_loss,
    sample_categorical,
)
from mapoca_jax.networks import INITS, Actor

PRESETS = ("none", "paper")
# The paper's trainer settings (ML-Agents' POCA configuration): its buffer and
# batch are counted in agent experiences; see ``preset_fields``.
PAPER_AGENT_BUFFER, PAPER_AGENT_BATCH, PAPER_TIME_HORIZON = 10240, 1024, 64
PAPER = dict(
    learning_rate=3e-4,
    hidden=256,
    layers=2,
    num_epochs=3,
    ent_coef=0.01,
    clip_eps=0.2,
    gae_lambda=0.95,
    gamma=0.99,
    init="mlagents",
)


def preset_fields(
    name: str, env: str, env_kwargs: tuple = (), num_steps: int | None = None
) -> dict[str, Any]:
    """The ``TrainConfig`` fields preset ``name`` sets for environment ``env``
    (``{}`` for "none"; ``ValueError`` for an unknown name or environment).

    "paper" (see ``TrainConfig``): the settings of ``PAPER``, ``num_steps`` 64
    (or the one given), ``num_minibatches = buffer / batch = 10``, and
    ``num_envs`` such that a batch holds about ``PAPER_AGENT_BUFFER`` agent slots
    (``env.num_agents`` per env-step), a multiple of ``10 / gcd(num_steps, 10)``
    so that the minibatches divide it."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    if name == "none":
        return {}
    agents = envs.make(env, **dict(env_kwargs)).num_agents
    T = PAPER_TIME_HORIZON if num_steps is None else num_steps
    minibatches = PAPER_AGENT_BUFFER // PAPER_AGENT_BATCH
    step = minibatches // math.gcd(T, minibatches)  # num_envs * T divides into the minibatches
    num_envs = max(1, round(PAPER_AGENT_BUFFER / (T * agents * step))) * step
    return {
        **PAPER,
        "num_steps": T,
        "num_envs": num_envs,
        "num_minibatches": minibatches,
        "preset": name,
    }


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every setting of a run. Sizes and counts are static (they shape the
    program); the floats in ``HParams`` may vary across a vmapped sweep.

    ``preset`` records which preset the fields were filled from ("none", or
    "paper": :func:`preset_fields`, which the command line applies before flags
    given explicitly); it sets nothing by itself. ``init`` is the networks'
    initialisation, one of ``networks.INITS`` ("default", or ML-Agents'
    "mlagents"; see ``mapoca_jax/networks.py``).

    The ``paper`` preset is the paper's (ML-Agents' POCA) trainer settings:
    learning rate 3e-4 (constant, as every setting here), 2 hidden layers of 256,
    3 epochs, beta (``ent_coef``) 0.01, epsilon (``clip_eps``) 0.2, lambda 0.95,
    gamma 0.99, ``init="mlagents"``; ML-Agents' buffer of 10240 and batch of 1024
    agent experiences with time horizon 64 become, in this trainer's env-steps of
    ``A = env.num_agents`` slots each, ``num_steps = 64``, ``num_minibatches = 10``
    and ``num_envs`` the multiple of 5 nearest ``10240 / (64 A)`` (so the 10
    minibatches divide the batch): 55 envs for 3 agents (3520 env-steps, 10560
    agent slots, minibatches of 1056), 25 for 6 (1600 env-steps, 9600 slots,
    minibatches of 960). The count is of slots, not of live agents: the live
    count depends on the policy (Baton Pass starts each episode with one agent,
    Dungeon Escape loses one), so a batch holds at most the paper's experiences.
    With another ``num_steps``, ``num_envs`` is rounded to the multiple of
    ``10 / gcd(num_steps, 10)`` nearest ``10240 / (num_steps A)``."""

    env: str = "dungeon_escape"
    algo: str = "mapoca"
    seed: int = 0
    total_steps: int = 600_000  # environment steps (group transitions) in all
    num_envs: int = 64
    num_steps: int = 64  # rollout length per update; batch = num_envs * num_steps
    num_epochs: int = 3
    num_minibatches: int = 4
    learning_rate: float = 1e-3
    ent_coef: float = 0.01
    clip_eps: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    vf_coef: float = 0.5
    max_grad_norm: float = 0.0  # 0 turns gradient clipping off (the paper uses none)
    hidden: int = 64
    layers: int = 2
    heads: int = 4
    # The PRNG behind every random draw of a run (actions, environments, minibatch
    # order). "unsafe_rbg" uses XLA's RngBitGenerator: on CPU it halves the update
    # time and compiles faster than the default "threefry2x32" (measured: 3.3 s vs
    # 6.3 s per update, 33 s vs 55 s compile); it is deterministic, but its split
    # streams carry no independence guarantee. Choose "threefry2x32" for that.
    prng_impl: str = "unsafe_rbg"
    log_every: int = 5  # updates between metric fetches (one metrics row per update)
    checkpoint_every: int = 20  # updates between resumable checkpoints (at the next metric fetch)
    keep_checkpoints: int = 3  # the last K checkpoints are kept
    env_kwargs: tuple[tuple[str, Any], ...] = ()  # overrides for envs.make
    # Devices the environment batch is sharded over (0: all of every process). The
    # math is the same on any number; 1 compiles the plain single-device program.
    devices: int = 1
    init: str = "default"  # the networks' initialisation: networks.INITS
    preset: str = "none"  # the preset the fields were filled from: PRESETS

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_updates(self) -> int:
        return self.total_steps // self.batch_size

    def hparams(self) -> HParams:
        f = lambda x: jnp.asarray(x, jnp.float32)
        return HParams(
            learning_rate=f(self.learning_rate),
            ent_coef=f(self.ent_coef),
            clip_eps=f(self.clip_eps),
            gamma=f(self.gamma),
            gae_lambda=f(self.gae_lambda),
            vf_coef=f(self.vf_coef),
        )

    def validate(self) -> None:
        """Raise ``ValueError`` with one line saying what is wrong and what is allowed."""
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{field.name} must be a finite number, got {value}")
        envs.make(self.env, **dict(self.env_kwargs))  # unknown env or parameter: ValueError
        if self.algo not in algos.names():
            raise ValueError(f"unknown algo {self.algo!r}; choose one of: {', '.join(algos.names())}")
        for name in ("num_envs", "num_steps", "num_epochs", "num_minibatches", "hidden", "layers", "heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        for name in ("log_every", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"num_envs * num_steps = {self.batch_size} does not divide into "
                f"{self.num_minibatches} minibatches"
            )
        if self.devices < 0:
            raise ValueError(f"devices must be 'all', 0 (all) or a positive integer, got {self.devices}")
        n = distributed.device_count(self.devices)
        if n > jax.device_count():
            raise ValueError(f"devices: {n} asked for, {jax.device_count()} available")
        minibatch = self.batch_size // self.num_minibatches
        if self.num_envs % n or minibatch % n:
            raise ValueError(
                f"num_envs ({self.num_envs}) and the minibatch size ({minibatch}) "
                f"must divide over {n} devices"
            )
        if self.total_steps < self.batch_size:
            raise ValueError(
                f"total_steps ({self.total_steps}) must be at least num_envs * num_steps ({self.batch_size})"
            )
        if self.prng_impl not in PRNG_IMPLS:
            raise ValueError(f"unknown prng_impl {self.prng_impl!r}; choose one of: {', '.join(PRNG_IMPLS)}")
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        if self.init not in INITS:
            raise ValueError(f"unknown init {self.init!r}; choose one of: {', '.join(INITS)}")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of: {', '.join(PRESETS)}")
        for name, lo, hi in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0)):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {value}")
        for name in ("learning_rate", "clip_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("ent_coef", "vf_coef", "max_grad_norm"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@struct.dataclass
class RunnerState:
    """Everything that carries over from one update to the next."""

    params: Any  # {"actor": ..., "critic": ...}
    opt_state: Any
    env_state: Any  # [B, ...]
    obs: jax.Array  # [B, A, D]
    active: jax.Array  # [B, A]
    spawned: jax.Array  # [B, A] the agents of obs that are new (TimeStep.spawned)
    action_mask: jax.Array  # [B, A, U]
    key: jax.Array
    episode_return: jax.Array  # [B] running team return of the current episodes
    episode_length: jax.Array  # [B]
    episode_info: dict[str, jax.Array]  # [B] each: info summed over the current episodes
    update: jax.Array  # [] int32


class Trainer(NamedTuple):
    """The pure functions of a run: ``init(key, hp)``, ``update(state, hp)``,
    ``run_chunk(state, hp, n)`` (n updates, metrics stacked ``[n]``) and
    ``train(key, hp)`` (the whole run); ``rollout(state)`` (one segment with the
    critic's outputs, as an update collects it); and the two loop bodies of an
    update, ``rollout_step`` and ``minibatch_step`` (benchmarks compile them alone)."""

    config: TrainConfig
    env: envs.Env
    algo: Any
    actor: Actor
    init: Any
    update: Any
    run_chunk: Any
    train: Any
    rollout: Any  # ``state -> (state, trajectory [T, B, ...], episode stats)``
    rollout_step: Any  # the rollout scan's body, ``(state, None) -> (state, outputs)``
    minibatch_step: Any  # ``((params, opt_state), (batch, targets, advantage), hp)``


PRNG_IMPLS = ("threefry2x32", "rbg", "unsafe_rbg")


def as_key(key: jax.Array | int, impl: str) -> jax.Array:
    """A typed PRNG key of ``impl`` from an int seed, a legacy ``uint32`` key
    (``jax.random.PRNGKey``) or a typed key of any implementation."""
    if isinstance(key, int):
        return jax.random.key(key, impl=impl)
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if str(jax.random.key_impl(key)) == impl:
            return key
        key = jax.random.key_data(key)
    words = key.reshape(-1).astype(jnp.uint32)
    typed = jax.random.key(words[0], impl=impl)
    for w in range(1, words.shape[0]):
        typed = jax.random.fold_in(typed, words[w])
    return typed


def shuffle_order(key: jax.Array, n: int) -> jax.Array:
    """A random permutation of ``range(n)`` ``[n]``: the descending order of ``n``
    random 30-bit keys, found with ``lax.top_k``. Each key is written as the bits of
    a float in ``[2^-126, 4)`` (normal and finite, so the order of the floats is the
    order of the bits). Two equal keys, about ``n^2 / 2^31`` likely per shuffle
    (0.2% for 2048), are put in an order ``top_k`` chooses, not at random;
    otherwise every order is equally likely. On XLA's CPU backend ``top_k`` is a
    library call about 15x faster than the sort ``jax.random.permutation`` uses (2
    rounds of 32-bit keys)."""
    bits = jax.random.bits(key, (n,), jnp.uint32)
    keys = jax.lax.bitcast_convert_type((bits >> 2) + jnp.uint32(0x00800000), jnp.float32)
    return jax.lax.top_k(keys, n)[1]


def make_trainer(config: TrainConfig) -> Trainer:
    env = envs.make(config.env, **dict(config.env_kwargs))
    algo = algos.make(config.algo, env, config)
    actor = Actor(env.num_actions, hidden=config.hidden, layers=config.layers, init_scheme=config.init)
    B, T, A = config.num_envs, config.num_steps, env.num_agents
    M = config.batch_size // config.num_minibatches

    def make_optimizer(learning_rate):
        adam = optax.adam(learning_rate)
        if config.max_grad_norm > 0:
            return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)
        return adam

    tx = optax.inject_hyperparams(make_optimizer)(learning_rate=config.learning_rate)

    def init(key: jax.Array, hp: HParams) -> RunnerState:
        key = as_key(key, config.prng_impl)
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        env_state, ts = jax.vmap(env.reset)(jax.random.split(k_env, B))
        params = {
            "actor": actor.init(k_actor, ts.obs[0], ts.action_mask[0]),
            "critic": algo.init(k_critic, ts.obs[0], jnp.zeros((A,), jnp.int32), ts.active[0]),
        }
        opt_state = tx.init(params)
        opt_state.hyperparams["learning_rate"] = jnp.asarray(hp.learning_rate, jnp.float32)
        return RunnerState(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            obs=ts.obs,
            active=ts.active,
            spawned=ts.spawned,
            action_mask=ts.action_mask,
            key=key,
            episode_return=jnp.zeros((B,), jnp.float32),
            episode_length=jnp.zeros((B,), jnp.int32),
            episode_info={k: jnp.zeros((B,), jnp.float32) for k in env.info_keys},
            update=jnp.zeros((), jnp.int32),
        )

    def rollout_step(rs: RunnerState, _=None):
        """One step of the rollout scan: the actor acts, the environments step."""
        key, k_act, k_env = jax.random.split(rs.key, 3)
        logits = actor.apply(rs.params["actor"], rs.obs, rs.action_mask)  # [B, A, U]
        policy = jax.nn.softmax(logits, axis=-1)  # [B, A, U]; 0 on unavailable actions
        action = jnp.where(rs.active, sample_categorical(k_act, policy), 0)
        log_prob, _ = log_prob_and_entropy(logits, action)
        env_state, ts = env.step_batch(k_env, rs.env_state, action)
        transition = Trajectory(
            obs=rs.obs,
            active=rs.active,
            spawned=rs.spawned,
            action_mask=rs.action_mask,
            action=action,
            log_prob=jnp.where(rs.active, log_prob, 0.0),
            reward=ts.reward,
            group_reward=ts.group_reward,
            terminated=ts.terminated,
            truncated=ts.truncated,
            next_active=ts.final_active,
            next_spawned=ts.final_spawned,
            critic={},
        )
        # Episode statistics, reduced to scalars at once (nothing piles up):
        # sums over the episodes that ended at this step.
        done = ts.done
        episode_return = rs.episode_return + ts.group_reward + jnp.sum(ts.reward, axis=-1)
        episode_length = rs.episode_length + 1
        episode_info = {k: rs.episode_info[k] + v for k, v in ts.info.items()}
        ended = lambda x: jnp.sum(jnp.where(done, x, 0))
        stats = {
            "episodes": jnp.sum(done),
            "return_sum": ended(episode_return),
            "length_sum": ended(episode_length),
            **{f"{k}_sum": ended(v) for k, v in episode_info.items()},
        }
        rs = rs.replace(
            env_state=env_state,
            obs=ts.obs,
            active=ts.active,
            spawned=ts.spawned,
            action_mask=ts.action_mask,
            key=key,
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_length=jnp.where(done, 0, episode_length),
            episode_info={k: jnp.where(done, 0.0, v) for k, v in episode_info.items()},
        )
        return rs, (transition, ts.final_obs, policy, stats)

    def rollout(rs: RunnerState) -> tuple[RunnerState, Trajectory, dict]:
        critic_params = rs.params["critic"]
        rs, (traj, next_obs, policy, stats) = jax.lax.scan(rollout_step, rs, None, length=T)
        # The critic's rollout outputs for the whole segment at once ([T, B, ...]),
        # with the parameters that collected it: the same numbers as evaluating it
        # inside the scan, in T times fewer, T times larger products.
        current = (traj.obs, traj.action, traj.active, traj.spawned)
        true_next = (next_obs, traj.next_active, traj.next_spawned)
        critic_out = algo.rollout(critic_params, *current, *true_next, policy)
        return rs, traj.replace(critic=critic_out), jax.tree.map(jnp.sum, stats)

    def loss_fn(params, batch: Trajectory, targets, advantage, hp: HParams):
        logits = actor.apply(params["actor"], batch.obs, batch.action_mask)
        log_prob, entropy = log_prob_and_entropy(logits, batch.action)
        policy_loss, clip_fraction = ppo_policy_loss(
            log_prob, batch.log_prob, advantage, batch.active, hp.clip_eps
        )
        entropy = masked_mean(entropy, batch.active)
        critic_loss, critic_metrics = algo.critic_loss(params["critic"], batch, targets, hp)
        total = policy_loss + critic_loss - hp.ent_coef * entropy
        metrics = {
            "loss": total,
            "policy_loss": policy_loss,
            "entropy": entropy,
            "approx_kl": masked_mean(batch.log_prob - log_prob, batch.active),
            "clip_fraction": clip_fraction,
            **critic_metrics,
        }
        return total, metrics

    def minibatch_step(carry, mb, hp: HParams):
        """One Adam step: ``carry = (params, opt_state)``, ``mb = (batch, targets,
        advantage)`` of one minibatch -> ``(carry, metrics)``."""
        params, opt_state = carry
        grads, metrics = jax.grad(loss_fn, has_aux=True)(params, *mb, hp)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), metrics

    def update(rs: RunnerState, hp: HParams) -> tuple[RunnerState, dict]:
        rs, traj, stats = rollout(rs)
        # The algorithm may refresh statistics it keeps in its critic parameters
        # (e.g. MAPPO's value normaliser); they reach the loss only through
        # stop_gradient, so the optimiser leaves them as they are.
        targets, advantage, critic_params = algo.targets(traj, hp, rs.params["critic"])
        params = {**rs.params, "critic": critic_params}
        advantage = normalize(advantage, traj.active)
        flat = jax.tree.map(lambda x: x.reshape((T * B,) + x.shape[2:]), (traj, targets, advantage))

        def epoch(carry, key):
            permutation = shuffle_order(key, T * B)
            shuffled = jax.tree.map(
                lambda x: x[permutation].reshape((config.num_minibatches, M) + x.shape[1:]), flat
            )

            return jax.lax.scan(lambda carry, mb: minibatch_step(carry, mb, hp), carry, shuffled)

        key, k_epochs = jax.random.split(rs.key)
        (params, opt_state), metrics = jax.lax.scan(
            epoch, (params, rs.opt_state), jax.random.split(k_epochs, config.num_epochs)
        )
        rs = rs.replace(params=params, opt_state=opt_state, key=key, update=rs.update + 1)
        metrics = jax.tree.map(jnp.mean, metrics)
        return rs, {**metrics, **stats}

    def run_chunk(rs: RunnerState, hp: HParams, n: int) -> tuple[RunnerState, dict]:
        return jax.lax.scan(lambda s, _: update(s, hp), rs, None, length=n)

    def train(key: jax.Array, hp: HParams | None = None) -> tuple[RunnerState, dict]:
        hp = config.hparams() if hp is None else hp
        return run_chunk(init(key, hp), hp, config.num_updates)

    return Trainer(
        config, env, algo, actor, init, update, run_chunk, train, rollout, rollout_step, minibatch_step
    )


def make_train(config: TrainConfig):
    """``train(key, hparams=None) -> (final RunnerState, metrics [num_updates])``."""
    return make_trainer(config).train


# -- metrics on the host ------------------------------------------------------------
LOSS_KEYS = (
    "policy_loss",
    "value_loss",
    "baseline_loss",
    "q_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
)


def summarize(raw: dict[str, np.ndarray], info_keys: Sequence[str]) -> list[dict[str, float]]:
    """Per-update rows from a chunk's stacked metrics; episode means are NaN for an
    update in which no episode ended."""
    rows = []
    for u in range(len(raw["episodes"])):
        n = float(raw["episodes"][u])

        def mean(key: str, u: int = u, n: float = n) -> float:
            return float(raw[key][u]) / n if n > 0 else math.nan

        row = {
            "episodes": n,
            "episode_return": mean("return_sum"),
            "episode_length": mean("length_sum"),
            "success_rate": mean("success_sum"),
        }
        row.update({f"{k}_per_episode": mean(f"{k}_sum") for k in info_keys if k != "success"})
        row.update({k: float(raw[k][u]) for k in LOSS_KEYS if k in raw})
        rows.append(row)
    return rows


# -- the command line ---------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parse_env_kwargs(items: Sequence[str]) -> tuple[tuple[str, Any], ...]:
    pairs = []
    for item in items:
        if "=" not in item:
            raise ValueError(f"--env-kw takes KEY=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        pairs.append((key, value))
    return tuple(pairs)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m mapoca_jax.train",
        description="Train cooperative multi-agent policies (MA-POCA and baselines) end to end in JAX.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    defaults = TrainConfig()
    helps = {
        "env": f"environment: {', '.join(envs.names())}, or jaxmarl:NAME (a JaxMARL environment)",
        "algo": f"algorithm: {', '.join(algos.names())}",
        "seed": "seed of every random draw of the run",
        "total_steps": "environment steps (group transitions) in all",
        "num_envs": "environments run side by side (vmapped)",
        "num_steps": "rollout length per update; batch = num_envs * num_steps",
        "num_epochs": "passes over each batch",
        "num_minibatches": "minibatches per epoch (must divide the batch)",
        "learning_rate": "Adam step size (constant)",
        "ent_coef": "entropy bonus coefficient",
        "clip_eps": "PPO ratio clip range",
        "gamma": "discount factor",
        "gae_lambda": "lambda of the lambda-returns",
        "vf_coef": "weight of the critic loss",
        "max_grad_norm": "global gradient-norm clip (0: off)",
        "hidden": "width of every hidden layer (actor and critic)",
        "layers": "hidden layers of the actor and of the critic body",
        "heads": "attention heads (must divide hidden)",
        "prng_impl": f"PRNG implementation: {', '.join(PRNG_IMPLS)}",
        "log_every": "updates between metric fetches (one metrics row per update)",
        "checkpoint_every": "updates between resumable checkpoints",
        "keep_checkpoints": "how many of the latest checkpoints to keep",
        "devices": "devices to shard the environment batch over: N or 'all'",
        "init": f"initialisation of the networks: {', '.join(INITS)} "
        "(mlagents: as ML-Agents' POCA networks, see mapoca_jax/networks.py)",
        "preset": f"start from a preset: {', '.join(PRESETS)}. paper: the paper's (ML-Agents') "
        "trainer settings: lr 3e-4, hidden 256, 2 layers, 3 epochs, ent-coef 0.01, clip-eps 0.2, "
        "lambda 0.95, gamma 0.99, --init mlagents, and ML-Agents' buffer 10240 / batch 1024 agent "
        "experiences with time horizon 64 as num-steps 64, num-minibatches 10 and num-envs the "
        "multiple of 5 nearest 10240 / (64 A) for A = the env's agent slots (55 for 3, 25 for 6). "
        "Flags given explicitly override the preset",
    }
    for field in dataclasses.fields(TrainConfig):
        if field.name == "env_kwargs":
            continue
        flag = "--" + field.name.replace("_", "-")
        default = getattr(defaults, field.name)
        kind = _devices if field.name == "devices" else type(default)
        parser.add_argument(flag, type=kind, default=default, help=helps[field.name])
    parser.add_argument(
        "--env-kw", nargs="*", default=[], metavar="KEY=VALUE", help="environment parameters, e.g. size=9"
    )
    parser.add_argument(
        "--out", default=argparse.SUPPRESS, help="run folder (default: runs/ENV-ALGO-sSEED-TIME)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue the run in RUN_DIR from its latest checkpoint (its config.json is used; "
        f"only {', '.join('--' + k.replace('_', '-') for k in checkpoint.MAY_CHANGE)} may be given)",
    )
    parser.add_argument(
        "--compile-cache",
        metavar="DIR",
        default=os.environ.get("MAPOCA_JAX_COMPILE_CACHE", DEFAULT_COMPILE_CACHE),
        help="persistent XLA compilation cache, so that a second run of a config starts sooner "
        "('off' disables; env MAPOCA_JAX_COMPILE_CACHE)",
    )
    multi = parser.add_argument_group("several processes (jax.distributed)")
    multi.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    multi.add_argument("--num-processes", type=int, help="processes in the run")
    multi.add_argument("--process-id", type=int, help="this process's index, 0 to num-processes - 1")
    return parser


def _devices(text: str) -> int:
    if text == "all":
        return 0
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or 'all', got {text!r}") from None


DEFAULT_COMPILE_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "mapoca_jax", "xla")


def config_from_args(args: argparse.Namespace, given: Collection[str] = ()) -> TrainConfig:
    """The ``TrainConfig`` of parsed flags: the preset ``args.preset`` names fills
    in every field whose flag is not in ``given`` (the destinations of the flags
    on the command line, :func:`_explicit_flags`)."""
    values = {
        f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name != "env_kwargs"
    }
    env_kwargs = _parse_env_kwargs(args.env_kw)
    steps = values["num_steps"] if "num_steps" in given else None
    fills = preset_fields(values["preset"], values["env"], env_kwargs, steps)
    values.update({k: v for k, v in fills.items() if k not in given})
    return TrainConfig(**values, env_kwargs=env_kwargs)


def config_from_dict(raw: Any, where: str = "config") -> TrainConfig:
    """A ``TrainConfig`` from JSON-style data (a run folder's ``config.json``),
    checked field by field: an object with exactly ``TrainConfig``'s keys, each of
    the type of its default (an integer for an int, a finite number for a float,
    a string for a string) and ``env_kwargs`` an object of plain values. Nothing
    is built from it here; ``validate()`` checks the values. ``ValueError`` (one
    line, naming ``where`` and the field) otherwise."""
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    unknown, missing = sorted(set(raw) - set(fields)), sorted(set(fields) - set(raw))
    if unknown or missing:
        parts = [f"unknown key(s) {', '.join(unknown)}"] * bool(unknown)
        parts += [f"missing key(s) {', '.join(missing)}"] * bool(missing)
        raise ValueError(f"{where}: {'; '.join(parts)}")
    defaults = TrainConfig()
    values: dict[str, Any] = {}
    for name, value in raw.items():
        if name == "env_kwargs":
            if not isinstance(value, dict):
                raise ValueError(f"{where}: env_kwargs must be an object, got {type(value).__name__}")
            values[name] = tuple(sorted(value.items()))
            continue
        values[name] = _typed(where, name, value, type(getattr(defaults, name)))
    return TrainConfig(**values)


def _typed(where: str, name: str, value: Any, kind: type) -> Any:
    """``value`` if it is of the field type ``kind`` (ints are welcome as floats)."""
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: is_number and math.isfinite(value),
        str: isinstance(value, str),
    }[kind]
    if not ok:
        want = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}[kind]
        raise ValueError(f"{where}: {name} must be {want}, got {json.dumps(value)}")
    return kind(value)


def load_config(run_dir: str) -> TrainConfig:
    """The ``TrainConfig`` stored in ``run_dir/config.json``, read as untrusted input
    (:func:`config_from_dict`); ValueError if unusable."""
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as f:
            raw = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ValueError(f"cannot read the run's config {path}: {err}") from None
    return config_from_dict(raw, path)


def enable_compile_cache(directory: str | None) -> None:
    """Keep compiled programs in ``directory`` across processes (None or 'off': no cache)."""
    if not directory or directory == "off":
        return
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# -- a run on the host: chunks, metrics, checkpoints ---------------------------------
class RunStopped(Exception):
    """The run stopped before its end; ``code`` is the process exit status."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


TIMING_KEYS = ("wall_time", "steps_per_second")  # the only metrics.csv columns that vary between runs
TB_KEYS = ("episode_return", "success_rate", "episode_length", *LOSS_KEYS, "steps_per_second")


class _Interrupt:
    """SIGINT (Ctrl-C) asks the loop to stop at the next chunk boundary; a second
    Ctrl-C stops at once."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\ninterrupted: finishing this chunk and saving a checkpoint (Ctrl-C again to abort)",
            file=sys.stderr,
        )

    def __enter__(self):
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: leave signals alone
            self._previous = None
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _first_non_finite(raw: dict[str, np.ndarray]) -> tuple[int, str, float] | None:
    """(update index in the chunk, metric, value) of the first non-finite metric."""
    n = len(raw["episodes"])
    for u in range(n):
        for key in sorted(raw):
            value = float(raw[key][u])
            if not math.isfinite(value):
                return u, key, value
    return None


@jax.jit
def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _read_rows(path: str, upto: int) -> tuple[list[str], list[dict[str, float]]]:
    """Header and the first ``upto`` rows of ``metrics.csv`` (a resumed run redoes the rest)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        fields = list(reader.fieldnames or [])
        rows = []
        for row in reader:
            if len(rows) == upto:
                break
            rows.append({k: float(v) if v not in ("", None) else math.nan for k, v in row.items()})
    if len(rows) < upto or any(int(r["update"]) != i + 1 for i, r in enumerate(rows)):
        raise ValueError(
            f"{path} holds {len(rows)} complete rows, fewer than the checkpoint's {upto} updates"
        )
    return fields, rows


def _tensorboard(out: str, purge_step: int | None):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional: metrics.csv has everything
        return None
    return SummaryWriter(logdir=out, purge_step=purge_step, flush_secs=30)


def run(config: TrainConfig, out: str, quiet: bool = False, resume: bool = False) -> list[dict[str, float]]:
    """Train with chunked host logging; write config, metrics, TensorBoard events,
    resumable checkpoints, curves, summary and the final parameters into ``out``.

    With ``resume``, continue from the latest checkpoint in ``out``. Raises
    ``checkpoint.CheckpointError`` (before writing anything) for a checkpoint that
    cannot be used, and ``RunStopped`` after a non-finite loss or parameter (the last
    good state is saved) or a Ctrl-C (the current state is saved).

    With ``config.devices`` other than 1 the environment batch is sharded over a
    device mesh (``mapoca_jax.distributed``); with several processes every process
    calls ``run`` and only process 0 writes files."""
    ckpt = checkpoint.Checkpointer(os.path.join(out, "checkpoints"), keep=config.keep_checkpoints)
    try:
        return _run(config, out, quiet, resume, ckpt)
    finally:
        ckpt.close()  # orbax's threads would otherwise outlive the run


def _run(
    config: TrainConfig, out: str, quiet: bool, resume: bool, ckpt: checkpoint.Checkpointer
) -> list[dict[str, float]]:
    from tqdm import tqdm

    from mapoca_jax import plot

    trainer = make_trainer(config)
    hp = config.hparams()
    primary = jax.process_index() == 0
    quiet = quiet or not primary
    metrics_path = os.path.join(out, "metrics.csv")

    t0 = time.perf_counter()
    key = jax.random.PRNGKey(config.seed)
    template = jax.eval_shape(trainer.init, key, hp)
    init, update, hp, shardings = distributed.jit_trainer(trainer, key, hp, config.devices)
    if resume:
        rs, _ = ckpt.restore(template, config)
        if shardings is not None:
            rs = distributed.place(rs, shardings)
        fields, rows = _read_rows(metrics_path, int(rs.update))
    else:
        rs = init(key, hp)
        fields, rows = [], []
    # One compiled update, called repeatedly: dispatch is asynchronous, so the
    # host only waits when it fetches a chunk of metrics every ``log_every`` updates.
    update = update.lower(rs, hp).compile()
    compile_time = time.perf_counter() - t0

    def save(state: RunnerState, f) -> None:
        host = distributed.fetch(checkpoint.storable(state))  # a collective: every process calls it
        if primary:
            f.flush()
            os.fsync(f.fileno())
            ckpt.save(host, config)

    if primary:
        os.makedirs(out, exist_ok=True)
        _write_json(os.path.join(out, "config.json"), checkpoint.config_dict(config))
    if resume and primary:  # cut metrics.csv back to the checkpoint: the updates after it are redone
        with open(metrics_path + ".tmp", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows([{k: _csv_value(k, v) for k, v in r.items()} for r in rows])
        os.replace(metrics_path + ".tmp", metrics_path)
    tb = _tensorboard(out, purge_step=int(rows[-1]["env_steps"]) + 1 if rows else None) if primary else None

    done = int(rs.update)
    saved = done if resume else -1
    bar = tqdm(total=config.num_updates * config.batch_size, unit="step", unit_scale=True, disable=quiet)
    bar.update(done * config.batch_size)
    bar.set_description(f"{config.algo} on {config.env} (compiled in {compile_time:.1f}s)")
    start = time.perf_counter() - (rows[-1]["wall_time"] if rows else 0.0)
    sink = open(metrics_path, "a", newline="") if primary else open(os.devnull, "w")  # noqa: SIM115
    with sink as f, _Interrupt() as interrupt:
        writer = csv.DictWriter(f, fieldnames=fields) if fields else None
        while done < config.num_updates and not distributed.agree(interrupt.requested):
            n = min(config.log_every, config.num_updates - done)
            chunk_start = rs
            tic = time.perf_counter()
            pending = []
            for _ in range(n):
                rs, metrics = update(rs, hp)
                pending.append(metrics)
            raw = distributed.fetch(jax.tree.map(lambda *x: jnp.stack(x), *pending))
            elapsed = time.perf_counter() - tic
            bad = _first_non_finite(raw)
            if bad is None and not bool(distributed.fetch(_all_finite(rs.params))):
                bad = (n - 1, "parameters", math.nan)
            new_rows = []
            for i, row in enumerate(summarize(raw, trainer.env.info_keys)):
                u = done + i + 1
                new_rows.append(
                    {
                        "update": u,
                        "env_steps": u * config.batch_size,
                        "wall_time": round(time.perf_counter() - start, 3),
                        "steps_per_second": n * config.batch_size / elapsed,
                        **row,
                    }
                )
            if bad is not None:
                new_rows = new_rows[: bad[0]]
            for row in new_rows:
                if writer is None:
                    fields = ["update", "env_steps", *TIMING_KEYS] + [k for k in row if k not in _FIRST]
                    writer = csv.DictWriter(f, fieldnames=fields)
                    writer.writeheader()
                writer.writerow({k: _csv_value(k, v) for k, v in row.items()})
                if tb is not None:
                    for key in TB_KEYS:
                        if key in row and math.isfinite(row[key]):
                            tb.add_scalar(f"{_tb_group(key)}/{key}", row[key], row["env_steps"])
            rows += new_rows
            f.flush()
            if tb is not None:
                tb.flush()
            if bad is not None:
                if saved != done:
                    save(chunk_start, f)
                what = "parameters" if bad[1] == "parameters" else f"{bad[1]} ({bad[2]})"
                raise RunStopped(
                    f"non-finite {what} at update {done + bad[0] + 1}; stopped. The last good state "
                    f"(update {done}) is the checkpoint {ckpt.path(done)}",
                    code=1,
                )
            done += n
            bar.update(n * config.batch_size)
            recent = [r for r in rows[-25:] if not math.isnan(r["episode_return"])]
            if recent:
                bar.set_postfix(
                    ret=f"{np.mean([r['episode_return'] for r in recent]):.3f}",
                    success=f"{np.mean([r['success_rate'] for r in recent]):.2f}",
                    sps=f"{rows[-1]['steps_per_second']:.0f}",
                )
            if done - max(saved, 0) >= config.checkpoint_every or done == config.num_updates:
                save(rs, f)
                saved = done
        if done < config.num_updates:  # interrupted
            if saved != done:
                save(rs, f)
            bar.close()
            raise RunStopped(
                f"interrupted at update {done} of {config.num_updates}; checkpoint {ckpt.path(done)}. "
                f"Continue with: python -m mapoca_jax.train --resume {out}",
                code=130,
            )
    bar.close()
    if tb is not None:
        tb.close()
    train_time = time.perf_counter() - start

    params = distributed.fetch(rs.params)
    params_bytes = serialization.to_bytes(params)
    summary = {
        "compile_seconds": compile_time,
        "train_seconds": train_time,
        "env_steps": len(rows) * config.batch_size,
        "steps_per_second": len(rows) * config.batch_size / train_time,
        "final_episode_return": stats.tail_mean([r["episode_return"] for r in rows]),
        "final_success_rate": stats.tail_mean([r["success_rate"] for r in rows]),
        "devices": distributed.device_count(config.devices),
        "processes": jax.process_count(),
        "params_sha256": hashlib.sha256(params_bytes).hexdigest(),
    }
    if jax.process_count() > 1:
        print(
            f"process {jax.process_index()}: final parameters sha256 {summary['params_sha256']}", flush=True
        )
    if not primary:
        return rows
    _write_bytes(os.path.join(out, "params.msgpack"), params_bytes)
    plot.plot_runs([out], os.path.join(out, "curves.png"), title=f"{config.algo} on {config.env}")
    _write_json(os.path.join(out, "summary.json"), summary)
    if not quiet:
        print(
            f"done: {summary['env_steps']:,} env steps in {train_time:.1f}s "
            f"({summary['steps_per_second']:,.0f} steps/s) + {compile_time:.1f}s compile; "
            f"final return {summary['final_episode_return']:.3f}, "
            f"success {summary['final_success_rate']:.3f}; run folder {out}"
        )
    return rows


_FIRST = ("update", "env_steps", *TIMING_KEYS)


def _tb_group(key: str) -> str:
    return "episode" if key in ("episode_return", "success_rate", "episode_length") else "train"


def _csv_value(key: str, value: float) -> Any:
    """Counters as integers, everything else as Python's shortest exact float repr."""
    return int(value) if key in ("update", "env_steps") else value


def _write_json(path: str, value: Any) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(value, f, indent=2)
    os.replace(path + ".tmp", path)


def _write_bytes(path: str, data: bytes) -> None:
    with open(path + ".tmp", "wb") as f:
        f.write(data)
    os.replace(path + ".tmp", path)


def _explicit_flags(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> set[str]:
    """The destinations of the options actually given on the command line."""
    probe = copy.deepcopy(parser)
    for action in probe._actions:
        action.default = argparse.SUPPRESS
    return set(vars(probe.parse_args(argv)))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    enable_compile_cache(args.compile_cache)
    resume = args.resume is not None
    try:
        multi = [args.coordinator, args.num_processes, args.process_id]
        if any(v is not None for v in multi):
            if any(v is None for v in multi):
                raise ValueError("--coordinator, --num-processes and --process-id go together")
            if not 0 <= args.process_id < args.num_processes:
                raise ValueError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
            distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        if resume:
            if not os.path.isdir(args.resume):
                raise ValueError(f"--resume: no run folder {args.resume}")
            extra = _explicit_flags(parser, argv) - {
                "resume",
                "quiet",
                "compile_cache",
                *checkpoint.MAY_CHANGE,
            }
            if extra:
                flags = ", ".join(sorted("--" + k.replace("_", "-") for k in extra))
                raise ValueError(f"--resume takes the run's config from its config.json; drop {flags}")
            config = load_config(args.resume)
            given = _explicit_flags(parser, argv)
            config = dataclasses.replace(
                config, **{k: getattr(args, k) for k in checkpoint.MAY_CHANGE if k in given}
            )
            config.validate()  # before anything else reads the folder
            out = args.resume
            if not checkpoint.Checkpointer(os.path.join(out, "checkpoints")).steps():
                raise ValueError(f"--resume: no checkpoint in {os.path.join(out, 'checkpoints')}")
        else:
            config = config_from_args(args, _explicit_flags(parser, argv))
            stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
            out = getattr(args, "out", None) or os.path.join(
                "runs", f"{config.env}-{config.algo}-s{config.seed}-{stamp}"
            )
            if os.path.exists(os.path.join(out, "metrics.csv")):
                raise ValueError(
                    f"run folder {out} already holds a run; choose another --out, or --resume it"
                )
        config.validate()
    except ValueError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    try:
        run(config, out, quiet=args.quiet, resume=resume)
    except checkpoint.CheckpointError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    except RunStopped as err:
        parser.exit(err.code, f"{parser.prog}: {'error: ' if err.code == 1 else ''}{err}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
