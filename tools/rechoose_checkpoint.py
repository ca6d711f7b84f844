"""A fine-tuning run's checkpoint chosen again by its own rule, on more validation episodes than the run drove.

    python tools/rechoose_checkpoint.py sac-fade-s0 sac-fade-s1 --episodes 500 --out rechosen

`drive finetune` evaluates each checkpoint on the first validation seeds (200 by default) and keeps one by its
`--best-by` rule; the return floor of score-at-start-return is then read from an interval about +-1.7 wide.
`drive finetune --confirm-episodes` does this within a run; this tool does it for a finished run. It
drives every checkpoint of each run, its start included, on the next `--episodes` validation seeds (never a
held-out one), pools them with the run's own evaluations, and applies the same rule to the pooled figures. It
prints each run's checkpoints and the one chosen; each run's report goes to OUT/RUN-NAME. Held-out evaluation of
the chosen checkpoints is `drive eval`'s.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drive.envs import ScenarioConfig
from drive.evaluate import EvalConfig, evaluate
from drive.finetune import best_of, validation_scenario
from drive.runs import RunError


def rechoose(
    run: Path, state: dict, n_episodes: int, out: Path, n_workers: int, overwrite: bool = False
) -> tuple[list[dict], dict]:
    """The run's evaluations (`state`, its finetune-state.json) pooled with `n_episodes` more validation episodes
    each, and the one its rule keeps."""
    config, curve = state["config"], state["curve"]
    own = config["n_eval_episodes"]
    labels = {f"step-{row['step']}": row for row in curve}
    summary = evaluate(
        EvalConfig(
            scenario=validation_scenario(
                ScenarioConfig.from_dict(config["scenario"]), config.get("eval_density")
            ),
            policies=tuple(f"{label}={run / 'checkpoints' / label}" for label in labels),
            n_episodes=n_episodes,
            first_seed=own,  # the seeds after those the run drove
            seed_range="validation",
            out=out / run.name,
            n_workers=n_workers,
            overwrite=overwrite,
            autonomy_mode="counting",
            n_videos=0,
            progress=False,
        )
    ).summary["policies"]
    total = own + n_episodes
    pooled = [
        {
            "step": row["step"],
            **{
                key: (own * row[key] + n_episodes * summary[label][key]) / total
                for key in ("return_mean", "score", "collision_rate")
            },
        }
        for label, row in labels.items()
    ]
    return pooled, best_of(pooled, config["best_by"])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="drive finetune output folders")
    parser.add_argument("--episodes", type=int, default=500, help="more validation episodes per checkpoint")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="folder for the validation reports")
    parser.add_argument("--overwrite", action="store_true", help="replace reports already in --out")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes is {args.episodes}: use at least 1")
    states = {}
    for run in args.runs:
        try:
            states[run] = json.loads((run / "finetune-state.json").read_text())
        except (OSError, ValueError) as error:
            parser.error(f"{run} is not a readable drive finetune run ({error}): pass its output folder")
    for run, state in states.items():
        try:
            pooled, chosen = rechoose(run, state, args.episodes, args.out, args.workers, args.overwrite)
        except RunError as error:  # an --out that already holds this run's report, say
            parser.error(str(error))
        total = state["config"]["n_eval_episodes"] + args.episodes
        print(f"{run.name}: {total} validation episodes a checkpoint; kept before {state['best']['step']}")
        for row in pooled:
            mark = "  <- chosen" if row is chosen else ""
            print(
                f"  {row['step']:>7}  return {row['return_mean']:7.2f}  score {row['score']:.3f}"
                f"  collisions {100 * row['collision_rate']:.2f}%{mark}"
            )


if __name__ == "__main__":
    main()
