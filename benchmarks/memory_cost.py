"""What ``--memory gru`` costs: the time of a training update with and without the
recurrent actor and critic memory, timed in turn, as a ratio.

    python benchmarks/memory_cost.py                                  # Baton Pass, Dungeon Escape hard
    python benchmarks/memory_cost.py --envs push_block --algos mapoca --reps 5

Every configuration is the trainer's default (``TrainConfig``: 64 environments x
64 steps, 3 epochs of 4 minibatches, width 64) with ``memory`` none or gru. With
memory the rollout steps two GRUs per agent slot and the update re-runs them over
each minibatch's sequences (a ``lax.scan`` of ``num_steps`` steps on 16
environments, instead of one product over 1024 shuffled env-steps). Per task and
algorithm both updates are compiled (time reported apart), then ``--reps`` rounds
time ``--updates`` updates of each in turn; the table gives medians and the ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from bench_util import UpdateRunner, load, machine, time_in_turn, write_table

from mapoca_jax import envs
from mapoca_jax.config import TrainConfig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["baton_pass", "dungeon_escape_hard"])
    p.add_argument("--algos", nargs="+", default=["mapoca", "mappo"])
    p.add_argument("--updates", type=int, default=2, help="updates per timed call")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", help="also write the markdown table here")
    args = p.parse_args(argv)

    c = TrainConfig()
    lines = [
        f"Machine: {machine()}; load {load()}",
        "",
        f"hidden {c.hidden}, {c.num_envs} envs x {c.num_steps} steps per update, "
        f"{c.num_epochs} epochs x {c.num_minibatches} minibatches; median of {args.reps} rounds "
        f"of {args.updates} updates, none and gru in turn",
        "",
        "| env | A | algo | compile none / gru (s) | update none (ms) | update gru (ms) | gru / none | "
        "spread none / gru |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    print("\n".join(lines), flush=True)
    for env_name in args.envs:
        A = envs.make(env_name).num_agents
        for algo in args.algos:
            config = TrainConfig(env=env_name, algo=algo, total_steps=c.batch_size)
            runners = {m: UpdateRunner(dataclasses.replace(config, memory=m)) for m in ("none", "gru")}
            res = time_in_turn({m: (lambda r=r: r(args.updates)) for m, r in runners.items()}, args.reps)
            ms = {m: 1e3 * res[m]["wall"] / args.updates for m in runners}
            compile_s = f"{runners['none'].compile_s:.1f} / {runners['gru'].compile_s:.1f}"
            line = (
                f"| {env_name} | {A} | {algo} | {compile_s} | {ms['none']:.0f} | {ms['gru']:.0f} | "
                f"{ms['gru'] / ms['none']:.2f} | "
                f"{100 * res['none']['spread']:.0f}% / {100 * res['gru']['spread']:.0f}% |"
            )
            print(line, flush=True)
            lines.append(line)
            del runners
    lines += ["", f"(after: load {load()})"]
    write_table(lines, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
