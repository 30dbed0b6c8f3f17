"""Learning curves from run folders (``metrics.csv``).

    python -m mapoca_jax.plot RUN_DIR [RUN_DIR ...] --out curves.png

Runs with the same label (by default ``ALGO on ENV`` from ``config.json``) are
drawn as one curve: the mean over runs with a 95% normal-approximation band.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from collections.abc import Sequence

import numpy as np


def read_metrics(run_dir: str) -> dict[str, np.ndarray]:
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    as_float = lambda v: float(v) if v not in ("", None) else math.nan
    return {k: np.array([as_float(r[k]) for r in rows]) for k in rows[0]}


def _label(run_dir: str) -> str:
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            cfg = json.load(f)
        return f"{cfg['algo']} on {cfg['env']}"
    except (OSError, KeyError, json.JSONDecodeError):
        return os.path.basename(os.path.normpath(run_dir))


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` points, skipping NaN."""
    out = np.full_like(y, np.nan)
    for i in range(len(y)):
        seg = y[max(0, i - window + 1) : i + 1]
        seg = seg[~np.isnan(seg)]
        if seg.size:
            out[i] = seg.mean()
    return out


def plot_runs(
    run_dirs: Sequence[str],
    out: str,
    title: str | None = None,
    keys: Sequence[str] = ("episode_return", "success_rate"),
    smooth: int = 5,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[dict[str, np.ndarray]]] = {}
    for d in run_dirs:
        m = read_metrics(d)
        if m:
            groups.setdefault(_label(d), []).append(m)
    fig, axes = plt.subplots(1, len(keys), figsize=(5.5 * len(keys), 4), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        for label, runs in groups.items():
            n = min(len(r["env_steps"]) for r in runs)
            x = runs[0]["env_steps"][:n]
            ys = np.stack([_smooth(r[key][:n], smooth) for r in runs if key in r])
            mean = np.nanmean(ys, axis=0)
            line = ax.plot(x, mean, label=f"{label} (n={len(runs)})")[0]
            if len(runs) > 1:
                half = 1.96 * np.nanstd(ys, axis=0, ddof=1) / math.sqrt(len(runs))
                ax.fill_between(x, mean - half, mean + half, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(key.replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mapoca_jax.plot", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders holding metrics.csv")
    parser.add_argument("--out", default="curves.png")
    parser.add_argument("--smooth", type=int, default=5, help="trailing-mean window in updates")
    args = parser.parse_args(argv)
    missing = [d for d in args.runs if not os.path.exists(os.path.join(d, "metrics.csv"))]
    if missing:
        parser.exit(2, f"{parser.prog}: error: no metrics.csv in {', '.join(missing)}\n")
    plot_runs(args.runs, args.out, smooth=args.smooth)
    return 0


if __name__ == "__main__":
    sys.exit(main())
