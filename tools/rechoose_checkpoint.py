"""A fine-tuning run's checkpoint chosen again by its own rule, on more validation episodes than the run drove.

    python tools/rechoose_checkpoint.py sac-fade-s0 sac-fade-s1 --episodes 500 --out rechosen
    python tools/rechoose_checkpoint.py ppo-s0 ppo-stage2-s0 --chain --episodes 700 --out rechosen

`drive finetune` evaluates each checkpoint on the first validation seeds (200 by default) and keeps one by its
`--best-by` rule; the return floor of score-at-start-return is then read from an interval about +-1.7 wide.
`drive finetune --confirm-episodes` does this within a run; this tool does it for a finished run. It
drives every checkpoint of each run, its start included, on the next `--episodes` validation seeds (never a
held-out one), pools them with the run's own evaluations, and applies the same rule to the pooled figures. It
prints each run's checkpoints and the one chosen; each run's report goes to OUT/RUN-NAME, and a finished report
there for the same checkpoints and seeds is read again rather than driven again. Held-out evaluation of the
chosen checkpoints is `drive eval`'s.

With `--chain` the runs are the stages of one fine-tuning, each started (`--init`) from a checkpoint of the run
before it: their checkpoints are pooled into one curve, steps counted from the first run's start, and the first
run's rule and start choose among all of them. Run it from the folder the runs were started in: an --init recorded
as a relative path is read from there.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drive.envs import ScenarioConfig
from drive.evaluate import EvalConfig, evaluate
from drive.finetune import best_of, validation_scenario
from drive.runs import RunError


def _validation_figures(
    run: Path, config: dict, labels: list[str], n_episodes: int, out: Path, n_workers: int, overwrite: bool
) -> dict:
    """Each checkpoint's figures on the `n_episodes` validation seeds after the run's own: from a finished report
    in OUT/RUN-NAME for these checkpoints and seeds, else driven now."""
    own = config["n_eval_episodes"]
    specs = {label: f"{label}={run / 'checkpoints' / label}" for label in labels}
    report = out / run.name / "summary.json"
    if report.is_file() and not overwrite:
        try:
            summary = json.loads(report.read_text())
            first, last = summary["seeds"]
            reusable = summary["policy_specs"] == specs and last - first + 1 == n_episodes
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise RunError(
                f"{report} is unreadable ({error!r}): pass --overwrite to drive it again"
            ) from error
        if reusable:
            return summary["policies"]
    return evaluate(
        EvalConfig(
            scenario=validation_scenario(
                ScenarioConfig.from_dict(config["scenario"]), config.get("eval_density")
            ),
            policies=tuple(specs.values()),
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


def pooled_curve(
    run: Path, state: dict, n_episodes: int, out: Path, n_workers: int, overwrite: bool = False
) -> list[dict]:
    """The run's evaluations (`state`, its finetune-state.json) pooled with `n_episodes` more validation episodes
    each."""
    config, curve = state["config"], state["curve"]
    own = config["n_eval_episodes"]
    labels = {f"step-{row['step']}": row for row in curve}
    figures = _validation_figures(run, config, list(labels), n_episodes, out, n_workers, overwrite)
    total = own + n_episodes
    return [
        {
            "step": row["step"],
            **{
                key: (own * row[key] + n_episodes * figures[label][key]) / total
                for key in ("return_mean", "score", "collision_rate")
            },
        }
        for label, row in labels.items()
    ]


def chained(runs: list[Path], states: dict[Path, dict], curves: dict[Path, list[dict]]) -> list[dict]:
    """The runs' pooled curves as one, each later run's steps counted on from the checkpoint it started from
    (whose row, the later run's step 0, the earlier run already has)."""
    offsets = {runs[0]: 0}
    for earlier, later in zip(runs, runs[1:], strict=False):
        init = states[later]["config"].get("init")
        started_at = next(
            (
                row["step"]
                for row in curves[earlier]
                if init
                and Path(init).resolve() == (earlier / "checkpoints" / f"step-{row['step']}").resolve()
            ),
            None,
        )
        if started_at is None:
            raise ValueError(
                f"{later} started from {init or 'no policy'}, not a checkpoint of {earlier}: "
                "pass --chain only for runs that each continue the one before"
            )
        offsets[later] = offsets[earlier] + started_at
    return [
        {
            **row,
            "step": offsets[run] + row["step"],
            "run": run,
            "checkpoint": run / "checkpoints" / f"step-{row['step']}",
        }
        for run in runs
        for row in curves[run]
        if run == runs[0] or row["step"] > 0
    ]


def _show(title: str, curve: list[dict], chosen: dict) -> None:
    print(title)
    for row in curve:
        mark = "  <- chosen" if row is chosen else ""
        stage = f"  {row['run'].name}" if "run" in row else ""
        print(
            f"  {row['step']:>7}{stage}  return {row['return_mean']:7.2f}  score {row['score']:.3f}"
            f"  collisions {100 * row['collision_rate']:.2f}%{mark}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="drive finetune output folders")
    parser.add_argument("--episodes", type=int, default=500, help="more validation episodes per checkpoint")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="folder for the validation reports")
    parser.add_argument("--overwrite", action="store_true", help="replace reports already in --out")
    parser.add_argument(
        "--chain",
        action="store_true",
        help="the runs are stages of one fine-tuning, each from the one before",
    )
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes is {args.episodes}: use at least 1")
    states = {}
    for run in args.runs:
        try:
            state = json.loads((run / "finetune-state.json").read_text())
            if not {"config", "curve", "best"} <= state.keys() or "n_eval_episodes" not in state["config"]:
                raise ValueError("no config, curve or best")
            states[run] = state
        except (OSError, ValueError, AttributeError, TypeError) as error:
            parser.error(f"{run} is not a readable drive finetune run ({error}): pass its output folder")
    curves = {}
    for run, state in states.items():
        try:
            curves[run] = pooled_curve(run, state, args.episodes, args.out, args.workers, args.overwrite)
        except RunError as error:  # an --out that already holds something else, say
            parser.error(str(error))
        total = state["config"]["n_eval_episodes"] + args.episodes
        title = f"{run.name}: {total} validation episodes a checkpoint; kept before {state['best']['step']}"
        _show(title, curves[run], best_of(curves[run], state["config"]["best_by"]))
    if args.chain:
        try:
            curve = chained(args.runs, states, curves)
        except ValueError as error:
            parser.error(str(error))
        chosen = best_of(curve, states[args.runs[0]]["config"]["best_by"])
        _show(
            " then ".join(run.name for run in args.runs) + ": steps from the first run's start", curve, chosen
        )
        print(f"chosen checkpoint: {chosen['checkpoint']}")


if __name__ == "__main__":
    main()
