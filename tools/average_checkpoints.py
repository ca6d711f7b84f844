"""One policy whose weights are the mean of a fine-tuning run's checkpoints (stochastic weight averaging).

    python tools/average_checkpoints.py ppo-s0/checkpoints/step-250880 ppo-s0/checkpoints/step-301056 ... --out ppo-s0-avg

The checkpoints of one run share a start and a small learning rate, so their weights lie in one basin and their
mean is a policy too; SWA (Izmailov et al., 2018) finds it generalises better than the checkpoints it averages.
Every floating-point tensor of the SB3 policy (actor, critic, their shared extractor) is averaged; the first
checkpoint gives everything else (hyperparameters, the optimizer's state). The result is an SB3 model, opened by
`PPO.load` as any other, with the first checkpoint's card and the averaged checkpoints recorded in it. Choose it
against the run's own checkpoints on validation seeds (tools/rechoose_checkpoint.py's figures) before any
held-out evaluation.
"""

from __future__ import annotations  # noqa: I001

import argparse
from pathlib import Path

import drive  # noqa: F401  (before torch: it pins its CPU paths)
import torch

from drive.policies import PolicyError, load_model, read_card, save_policy


def average_weights(state_dicts: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The element-wise mean of each floating-point tensor; other tensors (counters) from the first."""
    first = state_dicts[0]
    if any(
        state.keys() != first.keys() or any(state[key].shape != first[key].shape for key in first)
        for state in state_dicts[1:]
    ):
        raise PolicyError("the checkpoints have different networks: average checkpoints of one run")
    return {
        key: torch.stack([state[key] for state in state_dicts]).mean(dim=0)
        if first[key].is_floating_point()
        else first[key]
        for key in first
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="Policy folders of one run's checkpoints.")
    parser.add_argument("--out", type=Path, required=True, help="Policy folder to write the average to.")
    args = parser.parse_args()
    if len(args.checkpoints) < 2:
        parser.error("pass at least two checkpoints to average")
    if (args.out / "model.zip").exists():
        parser.error(f"{args.out} already holds a policy: pass another --out")
    try:
        models = [load_model(path) for path in args.checkpoints]
        models[0].policy.load_state_dict(average_weights([model.policy.state_dict() for model in models]))
        card = read_card(args.checkpoints[0])
        card["kind"] = "checkpoint-average"
        card["averaged"] = [str(path) for path in args.checkpoints]
        save_policy(models[0], args.out, card)
    except (PolicyError, OSError) as error:
        parser.error(str(error))
    print(f"{args.out}: the mean of {len(models)} checkpoints")


if __name__ == "__main__":
    main()
