"""Why an image policy does or does not learn: what the data holds, what the network sees, whether it can fit.

    python tools/image_diagnostics.py --dataset datasets/highway-fast-image-rule \
        --policy policies/highway-fast-image-bc --out docs/image-diagnostics

Writes `diagnostics.json` and `input.png` under `--out`:
- the label histogram of the dataset;
- the frames as the network receives them (after SB3's scaling and PilotNet's centring), for a few samples;
- with `--policy`: per-class recall and precision and the confusion matrix on the validation episodes BC held
  out (the same split `drive train bc` draws with its default seed), and the norm of the gradient of the
  likelihood at each layer on one validation batch;
- an overfitting check: a fresh PilotNet policy fitted to `--overfit-frames` training frames for
  `--overfit-steps` Adam steps (batch 64, no augmentation), its accuracy on those frames and the gradient
  norm of each layer every 50 steps. A network that cannot overfit a thousand frames has a defect of its
  own, whatever the data.
"""

from __future__ import annotations  # noqa: I001

import argparse
import json
from pathlib import Path

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.envs import META_ACTIONS as ACTION_NAMES


def _layer_gradient_norms(network) -> dict[str, float]:
    """The gradient norm of each layer with weights, named by its module path."""
    norms: dict[str, float] = {}
    for name, module in network.named_modules():
        weight = getattr(module, "weight", None)
        if weight is not None and weight.grad is not None and not list(module.children()):
            norms[name] = float(weight.grad.norm())
    return norms


def _confusion(predicted: np.ndarray, labels: np.ndarray, n: int) -> dict:
    matrix = np.zeros((n, n), dtype=int)
    np.add.at(matrix, (labels, predicted), 1)
    recall = [float(matrix[a, a] / matrix[a].sum()) if matrix[a].sum() else None for a in range(n)]
    precision = [float(matrix[a, a] / matrix[:, a].sum()) if matrix[:, a].sum() else None for a in range(n)]
    return {
        "accuracy": float(np.trace(matrix) / max(matrix.sum(), 1)),
        "recall": dict(zip(ACTION_NAMES[:n], recall)),
        "precision": dict(zip(ACTION_NAMES[:n], precision)),
        "confusion (rows: expert, columns: policy)": matrix.tolist(),
    }


def _predict(model, observations: np.ndarray) -> np.ndarray:
    import torch

    out = []
    with torch.no_grad():
        for start in range(0, len(observations), 256):
            obs = torch.as_tensor(observations[start : start + 256])
            out.append(model.policy._predict(obs, deterministic=True).numpy().reshape(-1))
    return np.concatenate(out)


def _network_input(model, observations: np.ndarray):
    """What PilotNet's first convolution receives: SB3's [0, 1] scaling, then PilotNet's centring."""
    import torch
    from stable_baselines3.common.preprocessing import preprocess_obs

    scaled = preprocess_obs(torch.as_tensor(observations), model.observation_space, normalize_images=True)
    return (scaled * 2.0 - 1.0).numpy()


def _picture(model, demos, indices: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = _network_input(model, demos.observations[indices])
    stack = frames.shape[1]
    figure, axes = plt.subplots(len(indices), stack, figsize=(3.2 * stack, 1.3 * len(indices)), squeeze=False)
    for row, index in enumerate(indices):
        for k in range(stack):
            axis = axes[row, k]
            axis.imshow(frames[row, k].T, cmap="gray", vmin=-1, vmax=1, interpolation="nearest")
            axis.set_xticks([])
            axis.set_yticks([])
            age = stack - 1 - k
            axis.set_title(
                f"frame t-{age}" if age else f"frame t, expert: {ACTION_NAMES[int(demos.actions[index])]}",
                fontsize=8,
            )
    figure.suptitle(
        "PilotNet's input (values in [-1, 1]); the road runs left to right, traffic overtaken moves left"
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _overfit(scenario, demos, train_idx: np.ndarray, frames: int, steps: int, seed: int) -> dict:
    import torch

    from drive.envs import make_env
    from drive.policies import new_model

    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(train_idx, size=min(frames, len(train_idx)), replace=False))
    obs_all, act_all = torch.as_tensor(demos.observations[chosen]), torch.as_tensor(demos.actions[chosen])
    env = make_env(scenario)
    model = new_model(scenario, "ppo", env, seed=seed, for_bc=True)
    env.close()
    policy = model.policy
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    curve = []
    for step in range(1, steps + 1):
        batch = torch.as_tensor(rng.choice(len(chosen), size=64, replace=False))
        _, log_prob, _ = policy.evaluate_actions(obs_all[batch], act_all[batch])
        loss = -log_prob.mean()
        optimizer.zero_grad()
        loss.backward()
        if step == 1 or step % 50 == 0:
            predicted = _predict(model, demos.observations[chosen])
            curve.append(
                {
                    "step": step,
                    "loss": float(loss.detach()),
                    "accuracy": float((predicted == demos.actions[chosen]).mean()),
                    "gradient_norms": _layer_gradient_norms(policy),
                }
            )
        optimizer.step()
    majority = float(np.bincount(demos.actions[chosen]).max() / len(chosen))
    return {"frames": len(chosen), "steps": steps, "majority_share": majority, "curve": curve}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="an image dataset (drive collect)")
    parser.add_argument("--policy", type=Path, help="an image policy trained on it (drive train bc)")
    parser.add_argument("--overfit-frames", type=int, default=1000)
    parser.add_argument("--overfit-steps", type=int, default=1000, help="0: no overfitting check")
    parser.add_argument("--seed", type=int, default=0, help="the BC seed whose validation split is used")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()

    import torch

    from drive.bc import FitConfig, _split
    from drive.dataset import load_demonstrations
    from drive.envs import ScenarioConfig, make_env
    from drive.policies import load_model, new_model, set_training_threads

    set_training_threads()  # one thread unless DRIVE_TORCH_THREADS says otherwise, as BC trains
    torch.manual_seed(args.seed)
    demos = load_demonstrations(args.dataset)
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    if scenario.observation != "image":
        raise SystemExit(f"{args.dataset} holds {scenario.observation} observations: give an image dataset")
    n = len(ACTION_NAMES)
    histogram = np.bincount(demos.actions, minlength=n)
    train_idx, val_idx = _split(
        demos.episode_index, FitConfig().val_fraction, np.random.default_rng(args.seed)
    )
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict = {
        "dataset": str(args.dataset),
        "frames": len(demos.actions),
        "camera": {k: v for k, v in scenario.to_dict().items() if k.startswith("image_")},
        "labels": {name: int(c) for name, c in zip(ACTION_NAMES, histogram)},
        "label_shares": {name: float(c / histogram.sum()) for name, c in zip(ACTION_NAMES, histogram)},
    }
    if args.policy is not None:
        model = load_model(args.policy)
        report["policy"] = str(args.policy)
        report["validation"] = _confusion(
            _predict(model, demos.observations[val_idx]), demos.actions[val_idx], n
        )
        batch = torch.as_tensor(val_idx[:64])
        _, log_prob, _ = model.policy.evaluate_actions(
            torch.as_tensor(demos.observations[batch]), torch.as_tensor(demos.actions[batch])
        )
        model.policy.zero_grad()
        (-log_prob.mean()).backward()
        report["validation_gradient_norms"] = _layer_gradient_norms(model.policy)
    else:
        env = make_env(scenario)
        model = new_model(scenario, "ppo", env, seed=args.seed, for_bc=True)
        env.close()
    # One sample of each action the dataset holds, taken from the validation episodes.
    shown = [
        int(val_idx[np.flatnonzero(demos.actions[val_idx] == a)[0]])
        for a in range(n)
        if (demos.actions[val_idx] == a).any()
    ]
    _picture(model, demos, shown, args.out / "input.png")
    if args.overfit_steps > 0:
        report["overfit"] = _overfit(
            scenario, demos, train_idx, args.overfit_frames, args.overfit_steps, args.seed
        )
    (args.out / "diagnostics.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "overfit"}, indent=1))
    if "overfit" in report:
        last = report["overfit"]["curve"][-1]
        print(
            f"overfit: {last['accuracy']:.3f} accuracy on {report['overfit']['frames']} frames after"
            f" {last['step']} steps (majority share {report['overfit']['majority_share']:.3f})"
        )


if __name__ == "__main__":
    main()
