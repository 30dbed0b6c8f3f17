"""Training throughput: env-steps/second of a full update (rollout + returns +
epochs of minibatch steps) for several ``num_envs``, compile time apart.

    python benchmarks/train_throughput.py --env dungeon_escape --num-envs 16 64 256 1024

Each configuration compiles one update, runs ``--warmup`` updates, then times
``--reps`` repetitions of ``--updates`` updates and reports the median. The
rollout length stays fixed (``--num-steps``), so the batch grows with num_envs;
minibatches are sized to hold ``--minibatch-size`` env-steps.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from bench_util import compiled_update, machine, write_table  # noqa: E402

from mapoca_jax.config import TrainConfig  # noqa: E402


def measure(config: TrainConfig, warmup: int, updates: int, reps: int) -> dict[str, float]:
    update, state, hp, compile_s = compiled_update(config)
    for _ in range(warmup):
        state, m = update(state, hp)
    jax.block_until_ready(state)
    times = []
    for _ in range(reps):
        tic = time.perf_counter()
        for _ in range(updates):
            state, m = update(state, hp)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - tic)
    per_update = statistics.median(times) / updates
    return {
        "compile_s": compile_s,
        "update_ms": 1e3 * per_update,
        "steps_per_s": config.batch_size / per_update,
        "spread": (max(times) - min(times)) / statistics.median(times),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="dungeon_escape")
    p.add_argument("--algo", default="mapoca")
    p.add_argument("--num-envs", type=int, nargs="+", default=[16, 64, 256, 1024])
    p.add_argument("--num-steps", type=int, default=64)
    p.add_argument("--minibatch-size", type=int, default=1024)
    p.add_argument("--hidden", type=int, default=TrainConfig.hidden)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--updates", type=int, default=3)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", help="also write the markdown table here")
    args = p.parse_args(argv)

    lines = [
        f"Machine: {machine()}",
        "",
        f"`{args.algo}` on `{args.env}`, hidden {args.hidden}, rollout {args.num_steps} steps, "
        f"3 epochs, minibatches of {args.minibatch_size} env-steps",
        "",
        "| num_envs | batch | compile (s) | update (ms) | train env-steps/s | spread |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    print("\n".join(lines), flush=True)
    for n in args.num_envs:
        batch = n * args.num_steps
        config = TrainConfig(
            env=args.env,
            algo=args.algo,
            num_envs=n,
            num_steps=args.num_steps,
            num_minibatches=max(1, batch // args.minibatch_size),
            hidden=args.hidden,
            total_steps=batch,
        )
        r = measure(config, args.warmup, args.updates, args.reps)
        line = (
            f"| {n} | {batch} | {r['compile_s']:.1f} | {r['update_ms']:.0f} | "
            f"{r['steps_per_s']:,.0f} | {100 * r['spread']:.0f}% |"
        )
        print(line, flush=True)
        lines.append(line)
    write_table(lines, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
