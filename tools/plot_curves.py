"""Learning curves of fine-tuning runs: return, collision rate and score against environment steps.

    python tools/plot_curves.py --run "PPO from DAgger=policies/highway-fast-ppo-ft" \
        --run "PPO from scratch=policies/highway-fast-ppo-scratch" --line "rule expert=22.70/1" \
        --line "BC=22.53/5" --out docs/finetune-curves.png

Each run is LABEL=FOLDER with the curve.csv `drive finetune` writes, or LABEL=FOLDER@STEP for a run continued from
another run's checkpoint at STEP, drawn from there on; each line is LABEL=RETURN,
LABEL=RETURN/COLLISION% or LABEL=RETURN/COLLISION%/SCORE, drawn horizontally on the return panel and, given
a collision rate or a score, on those too (say where its figures were measured: runs evaluate on validation
seeds).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", action="append", required=True, help="LABEL=FOLDER[@STEP] holding curve.csv")
    parser.add_argument(
        "--line",
        action="append",
        default=[],
        help="LABEL=RETURN[/COLLISION%%[/SCORE]], a horizontal reference",
    )
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    figure, (returns, collisions, scores) = plt.subplots(1, 3, figsize=(15, 3.6))
    for item in args.run:
        label, _, folder = item.partition("=")
        folder, _, start = folder.partition("@")
        if start and not start.isdigit():
            parser.error(
                f"--run {item!r}: the step after @ is {start!r}; write LABEL=FOLDER@STEP, e.g. run@1007616"
            )
        if not (Path(folder) / "curve.csv").is_file():
            parser.error(
                f"--run {item!r}: no curve.csv in {folder}; give LABEL=FOLDER of a drive finetune run"
            )
        rows = list(csv.DictReader((Path(folder) / "curve.csv").open()))
        steps = [int(start or 0) + int(r["step"]) for r in rows]
        returns.plot(steps, [float(r["return_mean"]) for r in rows], marker="o", label=label)
        returns.fill_between(
            steps,
            [float(r["return_mean_ci_low"]) for r in rows],
            [float(r["return_mean_ci_high"]) for r in rows],
            alpha=0.15,
        )
        collisions.plot(steps, [100 * float(r["collision_rate"]) for r in rows], marker="o", label=label)
        if rows and "score" in rows[0]:  # curves written before the score was evaluated have none
            scores.plot(steps, [float(r["score"]) for r in rows], marker="o", label=label)
    for item in args.line:
        label, _, values = item.partition("=")
        try:
            references = [float(v) for v in values.split("/")]
        except ValueError:
            references = []
        if not 1 <= len(references) <= 3:
            parser.error(f'--line {item!r}: write LABEL=RETURN[/COLLISION%[/SCORE]], e.g. "BC=22.53/5/0.77"')
        for axis, value in zip((returns, collisions, scores), references):
            axis.axhline(value, linestyle="--", linewidth=1, color="gray")
            axis.annotate(label, (0, value), fontsize=7, color="gray", va="bottom")
    returns.set(xlabel="environment steps", ylabel="return (evaluations during training)")
    collisions.set(xlabel="environment steps", ylabel="collision rate (%)")
    scores.set(xlabel="environment steps", ylabel="highway score")
    returns.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(args.out, dpi=90)


if __name__ == "__main__":
    main()
