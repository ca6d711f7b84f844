"""What a camera can show of what the rule decides on: kinematics BC with the information an image lacks removed.

    python tools/camera_information.py --dataset datasets/highway-fast-rule --view full --view no-ego-speed \
        --view window:-21:52 --view window:-27:82 --view still:-27:82 --out /tmp/camera-information.json

The rule decides from the kinematics observation, so BC on that observation with parts blanked out tells
which parts its decisions need, without the cost of training on images. Each view trains drive's default BC
(attention network, FitConfig defaults, seed 0) on the dataset's frames with:
- full: nothing removed;
- no-ego-speed: the ego's own velocity zeroed (a camera that follows the ego does not show its speed);
- window:BEHIND:AHEAD: the ego's speed and every vehicle outside [BEHIND, AHEAD] metres along the road
  removed (what a frame of that extent holds; the default camera's is -21:52);
- still:BEHIND:AHEAD: the window, and the other vehicles' relative velocities zeroed (what one frame holds;
  a frame stack holds them only as displacements between frames a decision apart).
It reports the validation accuracy and per-action recall of each, on BC's own validation episodes.
"""

from __future__ import annotations  # noqa: I001

import argparse
import json
from pathlib import Path

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.envs import META_ACTIONS as ACTION_NAMES


def _view(observations: np.ndarray, view: str) -> np.ndarray:
    """The observations with what `view` removes zeroed (rows: ego first; columns: drive's features)."""
    from drive.envs import KINEMATICS_FEATURES, KINEMATICS_RANGES

    column = {name: k for k, name in enumerate(KINEMATICS_FEATURES)}
    out = observations.copy()
    kind, *bounds = view.split(":")
    if kind == "full":
        return out
    out[:, 0, [column["vx"], column["vy"]]] = 0.0
    if kind == "no-ego-speed":
        return out
    behind, ahead = (float(b) for b in bounds)
    x_m = out[:, 1:, column["x"]] * KINEMATICS_RANGES["x"][1]
    others = out[:, 1:, :]
    others[(x_m < behind) | (x_m > ahead)] = 0.0
    if kind == "still":
        others[:, :, [column["vx"], column["vy"]]] = 0.0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, required=True, help="a discrete kinematics dataset of the rule"
    )
    parser.add_argument(
        "--view", action="append", required=True, help="full, no-ego-speed, window:B:A, still:B:A"
    )
    parser.add_argument("--out", type=Path, required=True, help="JSON file of the results")
    args = parser.parse_args()
    for view in args.view:
        kind, *bounds = view.split(":")
        if kind not in ("full", "no-ego-speed", "window", "still") or len(bounds) != (
            2 if kind in ("window", "still") else 0
        ):
            raise SystemExit(
                f"--view {view!r}: use full, no-ego-speed, window:BEHIND:AHEAD or still:BEHIND:AHEAD"
            )

    import torch
    from stable_baselines3.common.logger import Logger

    from drive.bc import FitConfig, _split, fit_policy
    from drive.dataset import load_demonstrations
    from drive.envs import ScenarioConfig, make_env
    from drive.policies import new_model, set_training_threads

    set_training_threads()  # before any network is built: its initial weights depend on the thread count
    demos = load_demonstrations(args.dataset)
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    if scenario.observation != "kinematics" or scenario.action != "discrete":
        raise SystemExit(f"{args.dataset}: give a discrete kinematics dataset")
    config = FitConfig()
    _, val_idx = _split(demos.episode_index, config.val_fraction, np.random.default_rng(config.seed))
    results = {}
    for view in args.view:
        observations = _view(demos.observations, view)
        model = new_model(scenario, "ppo", make_env(scenario), seed=config.seed, for_bc=True)
        fit = fit_policy(model, "ppo", observations, demos.actions, demos.episode_index, config,
                         sb3_logger=Logger(None, []), progress=False)  # fmt: skip
        with torch.no_grad():
            predicted = model.policy._predict(torch.as_tensor(observations[val_idx]), deterministic=True)
        predicted, labels = predicted.numpy().reshape(-1), demos.actions[val_idx]
        results[view] = {
            "val_accuracy": float(np.mean(predicted == labels)),
            "recall": {
                ACTION_NAMES[a]: float(np.mean(predicted[labels == a] == a)) for a in np.unique(labels)
            },
            "epochs": fit.epochs,
            "best_epoch": fit.best_epoch,
        }
        print(view, json.dumps(results[view]), flush=True)
    args.out.write_text(json.dumps({"dataset": str(args.dataset), "views": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
