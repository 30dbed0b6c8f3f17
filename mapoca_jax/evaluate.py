"""Evaluate a trained policy: return and success with 95% intervals, and a GIF.

    python -m mapoca_jax.evaluate RUN_DIR --episodes 100 [--gif episode.gif]

Each of ``--episodes`` vmapped environments plays its first complete episode
with the run's actor, once with the most likely action of every agent
("greedy") and once with actions sampled from the policy ("sampled"). Returns
are team returns (``group_reward + sum of individual rewards``); the interval
of a mean return is the normal one (``1.96 s / sqrt(n)``), that of a success
rate is Wilson's score interval. The parameters come from ``RUN_DIR/params.msgpack``
(a finished run) or else from the latest checkpoint of a run in progress.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mapoca_jax import envs
from mapoca_jax.algos.common import sample_categorical

# policy(key, obs [..., A, D], action_mask [..., A, U]) -> actions [..., A]
Policy = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def uniform_policy(key: jax.Array, obs: jax.Array, action_mask: jax.Array) -> jax.Array:
    """Uniformly random among each agent's available actions."""
    return jax.random.categorical(key, jnp.where(action_mask, 0.0, -1e9))


def first_episodes(
    env: envs.Env, key: jax.Array, num_envs: int, policy: Policy = uniform_policy
) -> dict[str, np.ndarray]:
    """Team return, success and length of each environment's first episode ``[num_envs]``
    under ``policy`` (a batched policy: obs ``[num_envs, A, D]``)."""

    def run(key):
        k_reset, k_steps = jax.random.split(key)
        state, ts = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        zeros = jnp.zeros((num_envs,), jnp.float32)
        carry = (state, ts, zeros, zeros, zeros, jnp.zeros((num_envs,), bool))

        def body(carry, k):
            state, ts, ret, success, length, finished = carry
            ka, ks = jax.random.split(k)
            actions = jnp.where(ts.active, policy(ka, ts.obs, ts.action_mask), 0)
            state, ts = jax.vmap(env.step)(jax.random.split(ks, num_envs), state, actions)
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


def mean_interval(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% normal interval."""
    x = np.asarray(x, np.float64)
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else math.nan
    return float(x.mean()), float(half)


def wilson_interval(successes: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson's 95% score interval ``(low, high)`` of a success probability."""
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def load_actor(run_dir: str):
    """(trainer, actor parameters) of the run in ``run_dir``; ValueError if unusable."""
    from flax import serialization

    from mapoca_jax import checkpoint
    from mapoca_jax.train import load_config, make_trainer

    config = load_config(run_dir)
    config.validate()
    trainer = make_trainer(config)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), config.hparams())
    path = os.path.join(run_dir, "params.msgpack")
    if os.path.exists(path):
        with open(path, "rb") as f:
            try:
                params = serialization.from_bytes(template.params, f.read())
            except (ValueError, KeyError, TypeError) as err:
                raise ValueError(f"{path} does not match the run's config: {err}") from None
    else:
        ckpt = checkpoint.Checkpointer(os.path.join(run_dir, "checkpoints"))
        if not ckpt.steps():
            raise ValueError(f"no parameters in {run_dir}: neither params.msgpack nor a checkpoint")
        try:
            params = ckpt.restore(template, config)[0].params
        finally:
            ckpt.close()
    return trainer, params["actor"]


def actor_policy(trainer, actor_params, greedy: bool) -> Policy:
    def policy(key, obs, action_mask):
        logits = trainer.actor.apply(actor_params, obs, action_mask)
        return jnp.argmax(logits, -1) if greedy else sample_categorical(key, jax.nn.softmax(logits, -1))

    return policy


def evaluate(trainer, actor_params, episodes: int = 100, seed: int = 0) -> dict[str, dict[str, float]]:
    """Greedy and sampled evaluation of an actor (``load_actor(run_dir)``): mean
    return with its 95% half-width, success rate with Wilson's interval, mean
    episode length."""
    report = {}
    for mode in ("greedy", "sampled"):
        policy = actor_policy(trainer, actor_params, greedy=mode == "greedy")
        r = first_episodes(trainer.env, jax.random.PRNGKey(seed), episodes, policy)
        ret, half = mean_interval(r["return"])
        low, high = wilson_interval(float(r["success"].sum()), episodes)
        report[mode] = {
            "episodes": episodes,
            "return_mean": ret,
            "return_ci95": half,
            "success_rate": float(r["success"].mean()),
            "success_low": low,
            "success_high": high,
            "length_mean": float(r["length"].mean()),
        }
    return report


def main(argv: Sequence[str] | None = None) -> int:
    class Parser(argparse.ArgumentParser):
        def error(self, message: str) -> None:
            self.exit(2, f"{self.prog}: error: {message}\n")

    parser = Parser(prog="python -m mapoca_jax.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("run", metavar="RUN_DIR", help="a run folder written by mapoca_jax.train")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per mode (vmapped)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gif", help="also record one greedy episode as a GIF here")
    parser.add_argument("--json", dest="json_out", help="write the report as JSON here")
    args = parser.parse_args(argv)
    try:
        if args.episodes < 2:
            raise ValueError(f"--episodes must be at least 2, got {args.episodes}")
        if not os.path.isdir(args.run):
            raise ValueError(f"no run folder {args.run}")
        trainer, actor_params = load_actor(args.run)
        report = evaluate(trainer, actor_params, args.episodes, args.seed)
    except ValueError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    print(f"{'mode':8} {'return (95% CI)':>22} {'success (95% CI)':>24} {'length':>8}")
    for mode, r in report.items():
        ret = f"{r['return_mean']:.3f} ± {r['return_ci95']:.3f}"
        success = f"{r['success_rate']:.3f} [{r['success_low']:.3f}, {r['success_high']:.3f}]"
        print(f"{mode:8} {ret:>22} {success:>24} {r['length_mean']:8.1f}")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(report, f, indent=2)
    if args.gif:
        from mapoca_jax.envs.render import record, save_gif

        frames = record(trainer.env, jax.random.PRNGKey(args.seed), actor_policy(trainer, actor_params, True))
        save_gif(frames, args.gif)
        print(f"wrote {args.gif}: {len(frames)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
