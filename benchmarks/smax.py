"""Win rate on SMAX (JaxMARL) of mapoca, mappo and ippo, several seeds in one program.

    python benchmarks/smax.py                                   # 3m, 3 algos x 3 seeds
    python benchmarks/smax.py --maps 3m 2s3z --total-steps 1000000 --out docs/smax
    python benchmarks/smax.py --env-throughput                  # adapter vs raw JaxMARL only
    python benchmarks/smax.py --maps 3m 2s3z --algos mappo mapoca --memory gru --out docs/smax-gru

The environment is ``jaxmarl:HeuristicEnemySMAX`` (``--env``): the ally units are
the agents, the enemies follow JaxMARL's scripted heuristic, as in JaxMARL's own
SMAX baselines. A unit that dies leaves its slot (``active`` false) for the rest of
the episode; an episode is won when every enemy is dead and an ally lives, which
the adapter reports as ``info["success"]``, so the trainer's ``success_rate`` is
the win rate.

For each map and algorithm, ``mapoca_jax.sweep.train_grid`` trains the seeds as
one vmapped program with the default ``TrainConfig`` (``--num-envs`` x
``--num-steps`` env steps per update). The "final" win rate of a seed is the mean
over its last 5% of updates (at least 3) of the per-update win rate (episodes that
ended during the update); across seeds the table gives the mean with a 95%
Student-t interval and every seed's value. Wall time is per (map, algorithm), all
seeds together, compile included.

Outputs in ``--out``: ``curves.csv`` (one row per map, algorithm, seed and update),
``win_rate_<map>.png`` (mean over seeds with a 95% band, smoothed over 5 updates),
``results.md`` (the table) and ``summary.json``; with ``--env-throughput``,
``throughput.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from mapoca_jax import envs
from mapoca_jax.config import TrainConfig
from mapoca_jax.stats import mean_and_halfwidth
from mapoca_jax.sweep import train_grid

# Two-sided 95% Student-t quantiles by degrees of freedom (n - 1).
CSV_COLUMNS = (
    "map",
    "algo",
    "seed",
    "update",
    "env_steps",
    "wall_time",
    "episodes",
    "success_rate",
    "episode_return",
    "episode_length",
)


def mean_ci(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95% Student-t interval (0 for one value)."""
    if len(values) < 2:
        return statistics.fmean(values), 0.0
    mean, half = mean_and_halfwidth(np.asarray(values, float)[:, None])
    return float(mean[0]), float(half[0])


def tail_mean(rows: list[dict[str, float]], key: str, fraction: float = 0.05) -> float:
    """Mean of ``key`` over the last ``fraction`` of the rows (at least 3), NaNs skipped."""
    n = max(3, int(round(len(rows) * fraction)))
    values = [r[key] for r in rows[-n:] if not math.isnan(r[key])]
    return statistics.fmean(values) if values else math.nan


def random_win_rate(env: envs.Env, key: jax.Array, num_envs: int = 1024) -> tuple[float, float]:
    """Win rate of uniformly random available actions over ``num_envs`` first episodes,
    with its 95% (normal) interval half-width."""

    def run(key):
        state, ts = jax.vmap(env.reset)(jax.random.split(key, num_envs))

        def body(carry, k):
            state, ts, won, finished = carry
            ka, ks = jax.random.split(k)
            actions = jax.random.categorical(ka, jnp.where(ts.action_mask, 0.0, -1e9))
            state, ts = jax.vmap(env.step)(jax.random.split(ks, num_envs), state, actions)
            won = won + ~finished * ts.info["success"]
            return (state, ts, won, finished | ts.done), None

        init = (state, ts, jnp.zeros((num_envs,)), jnp.zeros((num_envs,), bool))
        (_, _, won, finished), _ = jax.lax.scan(body, init, jax.random.split(key, env.max_steps))
        return won, finished

    won, finished = jax.device_get(jax.jit(run)(key))
    assert finished.all()
    p = float(np.mean(won))
    return p, 1.96 * math.sqrt(max(p * (1 - p), 1e-12) / num_envs)


# -- environment throughput: the adapter against JaxMARL's own step -----------------
def env_throughput(env_name: str, scenario: str, num_envs: int, steps: int, reps: int) -> dict[str, float]:
    """Env-steps/s of ``num_envs`` vmapped environments over ``steps`` scanned steps
    with random available actions: our adapter's ``step`` and JaxMARL's ``step`` (both
    with auto-reset; the same actions; a checksum of observations and rewards keeps
    XLA from dropping work). Median of ``reps`` timed calls after a warm-up."""
    ours = envs.make(env_name, scenario=scenario)
    theirs = ours.inner
    agents = ours.agents

    def ours_run(key):
        state, ts = jax.vmap(ours.reset)(jax.random.split(key, num_envs))

        def body(carry, k):
            state, mask, acc = carry
            ka, ks = jax.random.split(k)
            actions = jax.random.categorical(ka, jnp.where(mask, 0.0, -1e9))
            state, ts = jax.vmap(ours.step)(jax.random.split(ks, num_envs), state, actions)
            acc = acc + jnp.sum(ts.obs) + jnp.sum(ts.group_reward) + jnp.sum(ts.reward)
            return (state, ts.action_mask, acc), None

        (_, _, acc), _ = jax.lax.scan(body, (state, ts.action_mask, 0.0), jax.random.split(key, steps))
        return acc

    def theirs_run(key):
        _, state = jax.vmap(theirs.reset)(jax.random.split(key, num_envs))

        def body(carry, k):
            state, acc = carry
            ka, ks = jax.random.split(k)
            avail = jax.vmap(theirs.get_avail_actions)(state)
            mask = jnp.stack([avail[a] for a in agents], axis=1).astype(bool)  # [B, A, U]
            actions = jax.random.categorical(ka, jnp.where(mask, 0.0, -1e9))
            acts = {a: actions[:, i] for i, a in enumerate(agents)}
            obs, state, rew, _, _ = jax.vmap(theirs.step)(jax.random.split(ks, num_envs), state, acts)
            acc = acc + sum(jnp.sum(obs[a]) + jnp.sum(rew[a]) for a in agents)
            return (state, acc), None

        (_, acc), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, steps))
        return acc

    out: dict[str, float] = {}
    compiled, times = {}, {}
    for label, fn in (("adapter", ours_run), ("jaxmarl", theirs_run)):
        t0 = time.perf_counter()
        compiled[label] = jax.jit(fn).lower(jax.random.PRNGKey(0)).compile()
        jax.block_until_ready(compiled[label](jax.random.PRNGKey(0)))  # warm-up
        out[f"{label}_compile_s"] = time.perf_counter() - t0
        times[label] = []
    for r in range(reps):  # in turn, so that both see the same load
        for label in compiled:
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[label](jax.random.PRNGKey(r + 1)))
            times[label].append(time.perf_counter() - t0)
    for label in compiled:
        out[f"{label}_steps_per_s"] = num_envs * steps / statistics.median(times[label])
    return out


# -- training ------------------------------------------------------------------------
def train_map(args: argparse.Namespace, scenario: str, algo: str) -> tuple[list[list[dict]], dict]:
    config = TrainConfig(
        env=args.env,
        env_kwargs=(("scenario", scenario),),
        algo=algo,
        total_steps=args.total_steps,
        num_envs=args.num_envs,
        num_steps=args.num_steps,
        log_every=args.log_every,
        memory=args.memory,
    )
    config.validate()
    t0 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        print(f"  {scenario} {algo}: {done}/{total} updates, {time.perf_counter() - t0:.0f} s", flush=True)

    rows, timing = train_grid(config, [config.hparams()], args.seeds, on_chunk=progress)
    timing["wall_seconds"] = time.perf_counter() - t0
    timing["env_steps_per_run"] = config.num_updates * config.batch_size
    return rows, timing


def plot_map(path: str, scenario: str, curves: dict[str, list[list[dict]]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for algo, runs in curves.items():
        steps = np.array([r["env_steps"] for r in runs[0]], float)
        win = np.array([[r["success_rate"] for r in run] for run in runs], float)  # [seeds, updates]
        k = min(5, len(steps))  # smoothing window (updates)
        kernel = np.ones(k) / k
        smooth = np.stack([np.convolve(np.nan_to_num(w, nan=0.0), kernel, mode="valid") for w in win])
        x = steps[k - 1 :]
        n = smooth.shape[0]
        mean, half = mean_and_halfwidth(smooth)
        half = np.nan_to_num(half)  # one seed: no band
        (line,) = ax.plot(x, mean, label=f"{algo} ({n} seeds)")
        ax.fill_between(
            x, np.clip(mean - half, 0, 1), np.clip(mean + half, 0, 1), color=line.get_color(), alpha=0.2
        )
    ax.set_xlabel("environment steps")
    ax.set_ylabel("win rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="jaxmarl:HeuristicEnemySMAX")
    p.add_argument("--maps", nargs="+", default=["3m"])
    p.add_argument("--algos", nargs="+", default=["mapoca", "mappo", "ippo"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--total-steps", type=int, default=300_000)
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--num-steps", type=int, default=64)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--memory", default="none", choices=["none", "gru"], help="--memory of every run")
    p.add_argument("--out", default="docs/smax")
    p.add_argument("--env-throughput", action="store_true", help="only time the adapter against JaxMARL")
    p.add_argument("--throughput-envs", type=int, default=64)
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {jax.default_backend()}"
    )

    if args.env_throughput:
        lines = [
            f"Machine: {machine}. `{args.env}`, {args.throughput_envs} vmapped envs x 128 steps, "
            "random available actions, auto-reset included, median of 5.",
            "",
            "| map | adapter env-steps/s | JaxMARL env-steps/s | adapter / JaxMARL "
            "| compile adapter / JaxMARL (s) |",
            "|---|---:|---:|---:|---:|",
        ]
        for scenario in args.maps:
            r = env_throughput(args.env, scenario, args.throughput_envs, 128, 5)
            lines.append(
                f"| {scenario} | {r['adapter_steps_per_s']:,.0f} | {r['jaxmarl_steps_per_s']:,.0f} | "
                f"{r['adapter_steps_per_s'] / r['jaxmarl_steps_per_s']:.2f}x | "
                f"{r['adapter_compile_s']:.1f} / {r['jaxmarl_compile_s']:.1f} |"
            )
            print(lines[-1], flush=True)
        with open(os.path.join(args.out, "throughput.md"), "w") as f:
            f.write("\n".join(lines) + "\n")
        return 0

    summary: dict = {"machine": machine, "env": args.env, "seeds": args.seeds, "maps": {}}
    csv_path = os.path.join(args.out, "curves.csv")
    with open(csv_path, "w", newline="") as f:
        csv.writer(f).writerow(CSV_COLUMNS)
    table = [
        "| map | algo | final win rate, mean (95% CI) | per seed | env steps per run | wall time (all seeds) "
        "| env-steps/s (all seeds) |",
        "|---|---|---:|---|---:|---:|---:|",
    ]
    for scenario in args.maps:
        env = envs.make(args.env, scenario=scenario)
        rand, rand_half = random_win_rate(env, jax.random.PRNGKey(0))
        summary["maps"][scenario] = {
            "agents": env.num_agents,
            "obs_dim": env.obs_dim,
            "actions": env.num_actions,
            "random_win_rate": rand,
            "random_win_rate_ci": rand_half,
            "algos": {},
        }
        print(f"{scenario}: random policy wins {rand:.3f} ± {rand_half:.3f}", flush=True)
        curves = {}
        for algo in args.algos:
            rows, timing = train_map(args, scenario, algo)
            curves[algo] = rows
            with open(csv_path, "a", newline="") as f:
                w = csv.writer(f)
                for seed, run in zip(args.seeds, rows, strict=True):
                    for r in run:
                        w.writerow([scenario, algo, seed] + [r[c] for c in CSV_COLUMNS[3:]])
            finals = [tail_mean(run, "success_rate") for run in rows]
            m, half = mean_ci(finals)
            steps = timing["env_steps_per_run"]
            wall = timing["wall_seconds"]
            summary["maps"][scenario]["algos"][algo] = {
                "final_win_rate": finals,
                "mean": m,
                "ci95": half,
                "final_return": [tail_mean(run, "episode_return") for run in rows],
                "env_steps_per_run": steps,
                **timing,
            }
            table.append(
                f"| {scenario} | {algo} | {m:.3f} ({max(m - half, 0):.3f} to {min(m + half, 1):.3f}) | "
                f"{', '.join(f'{v:.3f}' for v in finals)} | {steps / 1e3:,.0f}k | "
                f"{wall / 60:.1f} min (compile {timing['compile_seconds']:.0f} s) | "
                f"{len(args.seeds) * steps / timing['train_seconds']:,.0f} |"
            )
            print(table[-1], flush=True)
            with open(os.path.join(args.out, "summary.json"), "w") as f:
                json.dump(summary, f, indent=2)
        plot_map(
            os.path.join(args.out, f"win_rate_{scenario}.png"),
            scenario,
            curves,
            f"SMAX {scenario} vs heuristic enemies (random policy: {rand:.2f})",
        )
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(f"Machine: {machine}; `{args.env}`; seeds {args.seeds}.\n\n" + "\n".join(table) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
