"""BC's spread across demonstration sets: the same settings on several rule datasets, every policy on the
same held-out seeds.

    python tools/bc_spread.py --sets 5 --batch-size 64 --batch-size 256 --eval-episodes 2000 --out /tmp/bc-spread

Set k holds `--episodes` rule episodes from training seed k x 10,000 on (disjoint sets), collected with
`--action-noise` and `--noise-actions` as `drive collect` takes them. Each set trains one BC policy per
`--batch-size` (with `--patience`, `--lr-drops` and `--ensemble`), all other settings at drive's defaults; one
`drive eval` then drives every policy on the same held-out seeds (counting mode), so the spread is the sets', not
the seeds'. Each spread comes with its 95% bootstrap interval over those seeds: how much of it the evaluation's
own episodes could make. Everything goes through the CLI as a user runs it; finished steps are skipped when it
runs again.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

DRIVE = [sys.executable, "-m", "drive"]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def _drive(*args: str) -> None:
    subprocess.run([*DRIVE, *args, "--no-progress"], check=True, env=ENV, stdout=subprocess.DEVNULL)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=200, help="rule episodes per set")
    parser.add_argument("--batch-size", type=int, action="append", required=True)
    parser.add_argument(
        "--patience", type=int, default=10, help="BC's early-stopping patience (drive's default: 10)"
    )
    parser.add_argument(
        "--lr-drops", type=int, default=0, help="BC's learning-rate drops at a stall (drive's default: 0)"
    )
    parser.add_argument(
        "--ensemble",
        type=int,
        default=1,
        help="BC's ensemble members before the policy (here 1, one fit; drive's default is 5 on kinematics)",
    )
    parser.add_argument(
        "--action-noise", type=float, default=0.0, help="DART noise while collecting (drive collect's option)"
    )
    parser.add_argument(
        "--noise-actions", help="the meta-actions the noise draws from (drive collect's option)"
    )
    parser.add_argument("--eval-episodes", type=int, default=2000)
    parser.add_argument("--jobs", type=int, default=2, help="BC trainings at once (one thread each)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    noise = [] if not args.action_noise else ["--action-noise", str(args.action_noise)]
    noise += [] if not args.noise_actions else ["--noise-actions", args.noise_actions]
    noise_tag = "".join(f"-{part.lower().replace(',', '')}" for part in noise[1::2])
    datasets = [args.out / f"rule-{k}{noise_tag}" for k in range(args.sets)]
    for k, dataset in enumerate(datasets):
        if not dataset.exists():
            _drive("collect", "--scenario", "highway-fast", "--expert", "rule", "--episodes", str(args.episodes),
                   "--seed", str(k * 10_000), *noise, "--workers", "2", "--out", str(dataset))  # fmt: skip
    tag = (
        noise_tag
        + ("" if args.patience == 10 else f"-p{args.patience}")
        + ("" if not args.lr_drops else f"-d{args.lr_drops}")
        + ("" if args.ensemble == 1 else f"-e{args.ensemble}")
    )
    runs = {f"set{k}-bs{b}{tag}": (dataset, b) for k, dataset in enumerate(datasets) for b in args.batch_size}

    def train(label: str) -> None:
        dataset, batch = runs[label]
        if not (args.out / label / "model_card.json").exists():
            _drive("train", "bc", "--dataset", str(dataset), "--out", str(args.out / label),
                   "--batch-size", str(batch), "--patience", str(args.patience),
                   "--lr-drops", str(args.lr_drops), "--ensemble", str(args.ensemble), "--overwrite")  # fmt: skip

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(train, runs))
    # Named by its episodes too: a report of fewer episodes is not one to reuse.
    report = args.out / (f"report-{args.eval_episodes}-" + "-".join(runs))
    if not (report / "summary.json").exists():
        _drive("eval", "--scenario", "highway-fast", "--policy", "rule",
               *[f"--policy={label}={args.out / label}" for label in runs], "--episodes", str(args.eval_episodes),
               "--autonomy-mode", "counting", "--videos", "0", "--workers", "2", "--out", str(report))  # fmt: skip
    summary = json.loads((report / "summary.json").read_text())["policies"]
    episodes = pd.read_parquet(report / "episodes.parquet")
    crashed = episodes[episodes["mode"] == "counting"].pivot(
        index="seed", columns="policy", values="collision"
    )
    print("| policy | epochs (best) | validation accuracy | collision rate | return |")
    print("|---|---|---|---|---|")
    rates: dict[int, list[float]] = {b: [] for b in args.batch_size}
    for label, (_, batch) in runs.items():
        fit = json.loads((args.out / label / "model_card.json").read_text())["training"]
        figures = summary[label]
        low, high = figures["collision_rate_ci"]
        rates[batch].append(100 * figures["collision_rate"])
        print(
            f"| {label} | {fit['epochs_run']} ({fit['best_epoch']}) | {fit['val_accuracy']:.3f} | "
            f"{100 * figures['collision_rate']:.1f}% [{100 * low:.1f}, {100 * high:.1f}] | {figures['return_mean']:.2f} |"
        )
    rule = summary["rule"]
    print(f"| rule | - | - | {100 * rule['collision_rate']:.1f}% | {rule['return_mean']:.2f} |")
    for batch, values in rates.items():
        low, high = _spread_interval(
            crashed[[label for label, (_, b) in runs.items() if b == batch]].to_numpy(float)
        )
        print(
            f"batch {batch}: collision rates {min(values):.1f}-{max(values):.1f}%, spread "
            f"{max(values) - min(values):.1f} points [{low:.1f}, {high:.1f}] over {len(crashed)} seeds"
        )


def _spread_interval(crashed: np.ndarray, n_resamples: int = 2000) -> tuple[float, float]:
    """95% percentile bootstrap interval, in points, of the largest minus the smallest collision rate, the seeds
    (rows) resampled together so that every policy keeps the same episodes."""
    rng = np.random.default_rng(0)
    spreads = np.empty(n_resamples)
    for i in range(n_resamples):
        rates = crashed[rng.integers(0, len(crashed), len(crashed))].mean(axis=0)
        spreads[i] = 100 * (rates.max() - rates.min())
    return float(np.quantile(spreads, 0.025)), float(np.quantile(spreads, 0.975))


if __name__ == "__main__":
    main()
