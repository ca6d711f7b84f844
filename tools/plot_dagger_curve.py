"""DAgger's learning curve: held-out collision rate and return of each round's policy against labelled frames.

    drive eval --policy rule --policy r1=dagger/rounds/round-1 ... --policy r10=dagger/rounds/round-10 --out curve
    python tools/plot_dagger_curve.py --report curve --run "seed 0=dagger" --line rule --out docs/dagger-curve.png

`--run LABEL=FOLDER` names a `drive train dagger` output; its rounds.csv gives each round's aggregate size,
and the report's policy `rN` (or `LABEL:rN` where several runs share one report, e.g. "s1:r10") gives the
round's held-out figures. Rounds the report lacks are left out. `--line NAME` draws a policy of the report
(an expert, a baseline) as a horizontal reference, with its interval shaded.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--report", type=Path, required=True, help="a drive eval report of the rounds")
    parser.add_argument(
        "--run",
        action="append",
        required=True,
        help="LABEL=FOLDER of a DAgger run; its rounds are the report's rN (or LABEL:rN with several runs)",
    )
    parser.add_argument("--line", action="append", default=[], help="a policy of the report to draw flat")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    policies = json.loads((args.report / "summary.json").read_text())["policies"]
    figure, (collisions, returns) = plt.subplots(1, 2, figsize=(11, 3.8))
    for item in args.run:
        label, _, folder = item.partition("=")
        rounds = list(csv.DictReader((Path(folder) / "rounds.csv").open()))
        prefix = "" if len(args.run) == 1 else f"{label}:"
        named = {f"{prefix}r{r['round']}": int(r["dataset_frames"]) for r in rounds}
        points = [(frames, policies[name]) for name, frames in named.items() if name in policies]
        if not points:
            raise SystemExit(f"{args.report} holds none of {label}'s rounds (policies named like {prefix}r1)")
        frames = [f for f, _ in points]
        rate = [100 * p["collision_rate"] for _, p in points]
        low = [100 * p["collision_rate_ci"][0] for _, p in points]
        high = [100 * p["collision_rate_ci"][1] for _, p in points]
        collisions.errorbar(
            frames,
            rate,
            yerr=[[r - lo for r, lo in zip(rate, low)], [hi - r for r, hi in zip(rate, high)]],
            marker="o",
            capsize=3,
            label=label,
        )
        returns.plot(frames, [p["return_mean"] for _, p in points], marker="o", label=label)
    for name, colour in zip(args.line, ("black", "tab:red", "tab:purple", "tab:brown")):
        if name not in policies:
            raise SystemExit(f"{args.report} has no policy {name}: --line names one of {', '.join(policies)}")
        stats = policies[name]
        for axis, key, scale in ((collisions, "collision_rate", 100), (returns, "return_mean", 1)):
            low, high = stats[f"{key}_ci"]
            line = axis.axhline(scale * stats[key], linestyle="--", color=colour, label=name)
            axis.axhspan(scale * low, scale * high, color=line.get_color(), alpha=0.12)
    collisions.set(xlabel="expert-labelled frames", ylabel="collision rate (%)", ylim=(0, None))
    returns.set(xlabel="expert-labelled frames", ylabel="return")
    episodes = next(iter(policies.values()))["episodes"]
    collisions.set_title(f"held-out collisions ({episodes} episodes, 95% Wilson)")
    returns.set_title("held-out return")
    for axis in (collisions, returns):
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
