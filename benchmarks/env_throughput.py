"""Random-action throughput of every registered environment (env-steps per second).

For each environment in ``envs.names()`` and each batch size, one jitted program
runs ``--steps`` steps of ``num_envs`` vmapped environments under ``lax.scan``
with uniformly random actions (an action the mask forbids is replaced by the
lowest allowed one). Every step's observation, rewards and episode end are
folded into a checksum carried by the scan, so that XLA cannot drop the
observation as dead code (a learner reads it). Compilation is timed apart (with
the extra time of the first call); that warm-up call is excluded; the figure is
``num_envs * steps / median(seconds)`` over ``--reps`` calls, the programs of one
row timed in turn within each repetition so that a ratio sees the same load.

``simple_spread`` is also measured against JaxMARL's ``MPE_simple_spread_v3``
(its ``step``, auto-reset included) in the same run, at the same batch sizes, with
the same uniform random actions and checksum, and reported as a ratio; those
columns are left out when ``jaxmarl`` is not installed. ``--continuous`` adds the
rows of ``simple_spread`` with ``action_type="continuous"`` against JaxMARL's with
``action_type="Continuous"``, each with uniform actions in its own box (ours
``[-1, 1]^2``, JaxMARL's ``[0, 1]^5``), e.g. ``--envs simple_spread --continuous``
for the two action types side by side.

``--breakdown`` adds, per environment, the throughput of the same step without
the auto-reset of ``core.Env.step`` (``_transition`` + observation only), to show
what computing a fresh reset at every step costs. ``--batched`` adds
``Env.step_batch``, which draws fresh episodes only at steps where one ended (what
the trainer steps with).

    python benchmarks/env_throughput.py                       # all envs, 1/64/1024/4096
    python benchmarks/env_throughput.py --num-envs 4096 --steps 200 --reps 7 --out table.md
    python benchmarks/env_throughput.py --envs ant_push --num-envs 1 64 1024 --steps 16 --reps 3

``--envs`` also takes the tasks of ``envs.registry.optional_names()`` (e.g. ``ant_push``,
which needs brax: ``pip install -e '.[brax]'``), which the default list leaves out; a
continuous task's random actions are uniform in ``[-1, 1]``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import platform
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

import mapoca_jax.envs as envs


def import_all_envs() -> None:
    """Import every module of ``mapoca_jax.envs`` so that each registers its tasks
    (also those not yet imported by the package's ``__init__``)."""
    for info in pkgutil.iter_modules(envs.__path__):
        importlib.import_module(f"{envs.__name__}.{info.name}")


def sample_actions(key: jax.Array, mask: jax.Array, space: envs.ActionSpace | None = None) -> jax.Array:
    """``[B, A]`` uniform actions over all ``U``; a masked one becomes the lowest allowed.
    A continuous ``space``: ``[B, A, dim]`` uniform in ``[-1, 1]``."""
    B, A, U = mask.shape
    if space is not None and not space.discrete:
        return jax.random.uniform(key, (B, A, space.dim), minval=-1.0, maxval=1.0)
    actions = jax.random.randint(key, (B, A), 0, U)
    allowed = jnp.take_along_axis(mask, actions[..., None], axis=-1)[..., 0]
    return jnp.where(allowed, actions, jnp.argmax(mask, axis=-1)).astype(jnp.int32)


def _no_reset_step(env: envs.Env):
    """``env.step`` without the auto-reset: what a step costs when no fresh episode
    is computed (the state simply runs on past the time limit)."""

    def step(key, state, actions):
        tr = env._transition(key, state, jnp.asarray(actions, env.action_space.dtype))
        truncated = (jnp.asarray(tr.truncated, bool) | (tr.state.time >= env.max_steps)) & ~tr.terminated
        obs, active, mask = env._observe_masked(tr.state)
        spawned = jnp.zeros_like(active) if tr.spawned is None else tr.spawned & active
        ts = envs.TimeStep(
            obs=obs,
            active=active,
            spawned=spawned,
            action_mask=mask,
            reward=jnp.asarray(tr.reward, jnp.float32),
            group_reward=jnp.asarray(tr.group_reward, jnp.float32),
            terminated=jnp.asarray(tr.terminated, bool),
            truncated=truncated,
            final_obs=obs,
            final_active=active,
            final_spawned=spawned,
            info={k: jnp.asarray(tr.info[k], jnp.float32) for k in env.info_keys},
        )
        return tr.state, ts

    return step


def ours_program(
    env: envs.Env, num_envs: int, steps: int, step_fn=None, batched: bool = False
) -> tuple[Callable, tuple]:
    """``(jitted run, args)``: ``run(key, state, mask, checksum)`` scans ``steps`` steps
    of ``vmap(step_fn)`` (default ``env.step``), or of ``env.step_batch`` if ``batched``."""
    step_fn = env.step if step_fn is None else step_fn
    if batched:
        vstep = lambda keys, state, actions: env.step_batch(keys[0], state, actions)
    else:
        vstep = jax.vmap(step_fn)

    def run(key, state, mask, checksum):
        def body(carry, key):
            state, mask, checksum = carry
            k_act, k_env = jax.random.split(key)
            actions = sample_actions(k_act, mask, env.action_space)
            state, ts = vstep(jax.random.split(k_env, num_envs), state, actions)
            checksum = (
                checksum
                + jnp.sum(ts.obs, axis=(1, 2))
                + jnp.sum(ts.reward, axis=1)
                + ts.group_reward
                + ts.done.astype(jnp.float32)
            )
            return (state, ts.action_mask, checksum), None

        (state, mask, checksum), _ = jax.lax.scan(body, (state, mask, checksum), jax.random.split(key, steps))
        return state, mask, checksum

    state, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    args = (state, ts.action_mask, jnp.zeros((num_envs,), jnp.float32))
    return jax.jit(run, donate_argnums=(1, 2, 3)), args


def jaxmarl_program(num_envs: int, steps: int, action_type: str = "Discrete") -> tuple[Callable, tuple]:
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", action_type=action_type)
    agents = env.agents
    space = env.action_space(agents[0])
    vstep = jax.vmap(env.step)

    def sample(key):  # uniform over the action space ([0, 1]^5 for continuous actions)
        if action_type == "Discrete":
            return jax.random.randint(key, (num_envs, len(agents)), 0, space.n)
        shape = (num_envs, len(agents), *space.shape)
        return jax.random.uniform(key, shape, jnp.float32, space.low, space.high)

    def run(key, state, checksum):
        def body(carry, key):
            state, checksum = carry
            k_act, k_env = jax.random.split(key)
            actions = sample(k_act)
            acts = {a: actions[:, i] for i, a in enumerate(agents)}
            obs, state, rew, dones, _ = vstep(jax.random.split(k_env, num_envs), state, acts)
            checksum = (
                checksum
                + sum(jnp.sum(obs[a], axis=1) for a in agents)
                + sum(rew[a] for a in agents)
                + dones["__all__"].astype(jnp.float32)
            )
            return (state, checksum), None

        (state, checksum), _ = jax.lax.scan(body, (state, checksum), jax.random.split(key, steps))
        return state, checksum

    _, state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    return jax.jit(run, donate_argnums=(1, 2)), (state, jnp.zeros((num_envs,), jnp.float32))


def measure(
    programs: dict[str, tuple[Callable, tuple]], num_envs: int, steps: int, reps: int
) -> dict[str, tuple[float, float]]:
    """``{name: (env-steps per second (median of reps), compile seconds)}``; the
    compile time counts lowering, compiling and what the first call takes beyond a
    timed one.

    The programs are compiled and warmed up, then timed in turn within each
    repetition, so that programs compared as a ratio see the same machine load.
    """
    key = jax.random.PRNGKey(1)
    compiled, outs, compile_s, times = {}, {}, {}, {}
    for name, (run, args) in programs.items():
        t0 = time.perf_counter()
        compiled[name] = run.lower(key, *args).compile()
        compile_s[name] = time.perf_counter() - t0
        outs[name] = jax.tree.map(jnp.copy, args)  # the program donates its inputs
        times[name] = []
    first = {}
    for name in programs:  # warm-up; XLA:CPU finishes compiling kernels in the first call
        t0 = time.perf_counter()
        outs[name] = jax.block_until_ready(compiled[name](key, *outs[name]))
        first[name] = time.perf_counter() - t0
    keys = jax.block_until_ready(list(jax.random.split(key, reps)))  # made before any timing
    for r in range(reps):
        for name in programs:
            t0 = time.perf_counter()
            outs[name] = jax.block_until_ready(compiled[name](keys[r], *outs[name]))
            times[name].append(time.perf_counter() - t0)
    result = {}
    for name in programs:
        median = statistics.median(times[name])
        result[name] = (num_envs * steps / median, compile_s[name] + max(first[name] - median, 0.0))
    return result


def _fmt_rate(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{x / 1e6:.2f} M" if x >= 1e6 else f"{x / 1e3:.1f} k"


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=128, help="steps per timed call (one lax.scan)")
    parser.add_argument("--reps", type=int, default=5, help="timed calls per cell (median reported)")
    parser.add_argument("--envs", nargs="+", default=None, help="only these registered environments")
    parser.add_argument("--no-jaxmarl", action="store_true", help="skip the JaxMARL comparison")
    parser.add_argument(
        "--continuous",
        action="store_true",
        help="also simple_spread with continuous actions, against JaxMARL's",
    )
    parser.add_argument("--breakdown", action="store_true", help="also time the step without auto-reset")
    parser.add_argument(
        "--batched", action="store_true", help="also time Env.step_batch (what the trainer steps with)"
    )
    parser.add_argument("--out", default=None, help="also write the markdown table to this file")
    args = parser.parse_args(argv)

    import_all_envs()
    names = args.envs or envs.names()
    try:
        if args.no_jaxmarl:
            raise ImportError
        import jaxmarl  # noqa: F401

        have_jaxmarl = True
    except ImportError:
        have_jaxmarl = False

    header = ["env", "num_envs", "env-steps/s", "compile (s)"]
    if args.breakdown:
        header += ["no auto-reset env-steps/s", "auto-reset share of step time"]
    if args.batched:
        header += ["step_batch env-steps/s", "step_batch / vmap(step)"]
    if have_jaxmarl:
        header += ["JaxMARL env-steps/s", "JaxMARL compile (s)", "ours / JaxMARL"]
    rows = []
    # (row label, environment, the action_type of JaxMARL's simple_spread to compare with or None)
    cases = [(name, envs.make(name), "Discrete" if name == "simple_spread" else None) for name in names]
    if args.continuous:
        continuous = envs.make("simple_spread", action_type="continuous")
        cases.append(("simple_spread (continuous)", continuous, "Continuous"))
    for name, env, jaxmarl_action_type in cases:
        for B in args.num_envs:
            programs = {"ours": ours_program(env, B, args.steps)}
            if args.breakdown:
                programs["no_reset"] = ours_program(env, B, args.steps, _no_reset_step(env))
            if args.batched:
                programs["batched"] = ours_program(env, B, args.steps, batched=True)
            if have_jaxmarl and jaxmarl_action_type:
                programs["jaxmarl"] = jaxmarl_program(B, args.steps, jaxmarl_action_type)
            res = measure(programs, B, args.steps, args.reps)
            rate, comp = res["ours"]
            row = [name, str(B), _fmt_rate(rate), f"{comp:.2f}"]
            if args.breakdown:
                fast = res["no_reset"][0]
                row += [_fmt_rate(fast), f"{1 - rate / fast:.0%}"]
            if args.batched:
                batched = res["batched"][0]
                row += [_fmt_rate(batched), f"{batched / rate:.2f}x"]
            if have_jaxmarl:
                if "jaxmarl" in res:
                    theirs, their_comp = res["jaxmarl"]
                    row += [_fmt_rate(theirs), f"{their_comp:.2f}", f"{rate / theirs:.2f}x"]
                else:
                    row += ["–", "–", "–"]
            rows.append(row)
            print(" | ".join(row), flush=True)

    dev = jax.devices()[0]
    lines = [
        f"Random-action env throughput: {args.steps} steps per call, median of {args.reps} calls, "
        f"jax {jax.__version__} on {dev.platform} ({dev.device_kind}), {os.cpu_count()} CPU cores, "
        f"{platform.python_version()}.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    table = "\n".join(lines)
    print()
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")
    return table


if __name__ == "__main__":
    main()
