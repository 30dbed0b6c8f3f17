"""A grid of configs as one vmapped program against the same configs one after another.

    python benchmarks/sweep_throughput.py --env dungeon_escape --algo mapoca --num-envs 16 --updates 10

The grid is 8 hyperparameter configs (learning rate x entropy coefficient x clip
range), seed 0 each. "vmapped" trains all 8 with ``sweep.train_grid``: one
compile, one program of width 8. "sequential" trains them one after another the
way 8 separate runs would: for each, a fresh trainer, its own compile, then its
updates. "one program reused" also trains them one after another, through a
single compiled (unvmapped) update that takes the hyperparameters as arguments.
Compile time is reported apart from run time, and the ratios vmapped / sequential
of both the totals and the run times alone.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax

from mapoca_jax.config import TrainConfig
from mapoca_jax.sweep import hparams_of, train_grid
from mapoca_jax.trainer import make_trainer

GRID = [
    dict(learning_rate=lr, ent_coef=ent, clip_eps=clip)
    for lr in (3e-4, 1e-3)
    for ent in (0.0, 0.01)
    for clip in (0.1, 0.2)
]


def sequential(config: TrainConfig, seed: int = 0) -> tuple[float, float]:
    """(compile seconds, run seconds) summed over the configs of ``GRID``, each
    compiled and run on its own."""
    compile_seconds = run_seconds = 0.0
    for overrides in GRID:
        trainer = make_trainer(config)  # a fresh trainer: a fresh compile, as a new run would
        hp = hparams_of(config, **overrides)
        t0 = time.perf_counter()
        rs = jax.jit(trainer.init)(jax.random.PRNGKey(seed), hp)
        update = jax.jit(trainer.update).lower(rs, hp).compile()
        t1 = time.perf_counter()
        for _ in range(config.num_updates):
            rs, metrics = update(rs, hp)
        jax.block_until_ready((rs, metrics))
        compile_seconds += t1 - t0
        run_seconds += time.perf_counter() - t1
    return compile_seconds, run_seconds


def sequential_shared(config: TrainConfig, seed: int = 0) -> tuple[float, float]:
    """(compile seconds, run seconds): ``GRID`` one config after another through
    one compiled update (the hyperparameters are arguments, not constants)."""
    trainer = make_trainer(config)
    hps = [hparams_of(config, **overrides) for overrides in GRID]
    t0 = time.perf_counter()
    init = jax.jit(trainer.init)
    update = jax.jit(trainer.update).lower(init(jax.random.PRNGKey(seed), hps[0]), hps[0]).compile()
    t1 = time.perf_counter()
    for hp in hps:
        rs = init(jax.random.PRNGKey(seed), hp)
        for _ in range(config.num_updates):
            rs, metrics = update(rs, hp)
        jax.block_until_ready((rs, metrics))
    return t1 - t0, time.perf_counter() - t1


def vmapped(config: TrainConfig, seed: int = 0) -> tuple[float, float]:
    """(compile seconds, run seconds) of ``GRID`` as one vmapped program."""
    hps = [hparams_of(config, **overrides) for overrides in GRID]
    _, timing = train_grid(config, hps, [seed], log_every=config.num_updates)
    return timing["compile_seconds"], timing["train_seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dungeon_escape")
    parser.add_argument("--algo", default="mapoca")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--num-steps", type=int, default=64)
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--updates", type=int, default=10, help="updates per run")
    parser.add_argument("--out", default=None, help="append the markdown table to this file")
    args = parser.parse_args()
    batch = args.num_envs * args.num_steps
    config = TrainConfig(
        env=args.env,
        algo=args.algo,
        num_envs=args.num_envs,
        num_steps=args.num_steps,
        hidden=args.hidden,
        num_minibatches=max(1, batch // 1024),
        total_steps=args.updates * batch,
    )
    config.validate()
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
        f"on {jax.default_backend()}; load average {os.getloadavg()[0]:.1f}"
    )
    print(
        f"{config.algo} on {config.env}: {len(GRID)} configs x {config.num_updates} updates of "
        f"{config.num_envs} envs x {config.num_steps} steps, hidden {config.hidden}"
    )
    v_compile, v_run = vmapped(config)
    s_compile, s_run = sequential(config)
    o_compile, o_run = sequential_shared(config)
    steps = len(GRID) * config.num_updates * config.batch_size
    row = lambda name, c, r: f"| {name} | {c:.1f} | {r:.1f} | {c + r:.1f} | {steps / r:,.0f} |"
    lines = [
        "| | compile (s) | run (s) | total (s) | train env-steps/s (all configs) |",
        "|---|---:|---:|---:|---:|",
        row("vmapped, one program", v_compile, v_run),
        row(f"sequential, {len(GRID)} programs", s_compile, s_run),
        row("sequential, one program reused", o_compile, o_run),
        f"| vmapped / sequential | {v_compile / s_compile:.2f} | {v_run / s_run:.2f} | "
        f"**{(v_compile + v_run) / (s_compile + s_run):.2f}** | |",
    ]
    table = "\n".join(lines)
    print(table)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    if args.out:
        with open(args.out, "a") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
