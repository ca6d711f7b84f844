"""Give a discrete policy fitted with class balance and no prior correction the decisions the correction gives.

    python tools/correct_prior.py --policy policies/highway-fast-image-dagger --dataset img5-sdart \
        --out policies/highway-fast-image-dagger-corrected

A class-balanced fit leans a policy's decisions towards its rare labels (lane changes); `FitConfig.prior_correction`
fits the logits less class_balance · log(label count) so that the policy decides by the labels' own frequencies.
For a policy fitted before that option, this adds the same shift to its action head's bias: the counts come from
`--dataset`, a dataset of the policy's teacher's labels, and the class balance from its card. The new policy's card
records the dataset, the counts and the commit under `prior_correction`.
"""

from __future__ import annotations  # noqa: I001

import argparse
from pathlib import Path

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.bc import FitConfig, logit_shift
from drive.dataset import DatasetError, load_demonstrations
from drive.policies import PolicyError, load_model, read_card, save_policy
from drive.runs import RunError, open_run, provenance


def corrected(policy: Path, dataset: Path) -> tuple[object, dict]:
    """The policy's model with its action logits shifted by its class balance times the log label counts, and its card."""
    import torch

    card = read_card(policy)
    training = card.get("training") or {}
    balance = float(training.get("class_balance") or 0.0)
    if card.get("action_space", "").split("(")[0] != "Discrete" or card.get("algorithm") != "ppo":
        raise PolicyError(f"{policy} is not a discrete PPO policy: only its action logits can be corrected")
    if balance == 0.0 or training.get("prior_correction") or "prior_correction" in card:
        raise PolicyError(
            f"{policy} was fitted without class balance or is corrected already: nothing to correct"
        )
    if (card.get("dataset") or {}).get("teacher"):
        raise PolicyError(
            f"{policy} was distilled from a teacher's probabilities, which class balance leaves unbiased"
        )
    model = load_model(policy)
    labels = load_demonstrations(dataset).actions
    if labels.ndim != 1:
        raise DatasetError(
            f"{dataset} holds continuous actions: use a dataset of the policy's discrete labels"
        )
    n_actions = int(model.action_space.n)
    shift = logit_shift(labels, np.arange(len(labels)), FitConfig(class_balance=balance), n_actions)
    with torch.no_grad():
        model.policy.action_net.bias += torch.as_tensor(shift, dtype=torch.float32)
    counts = np.bincount(labels, minlength=n_actions)
    card["prior_correction"] = {
        "dataset": str(dataset),
        "label_counts": [int(c) for c in counts],
        "class_balance": balance,
        "logit_shift": [float(s) for s in shift],
        "git_commit": provenance()["git_commit"],
    }
    return model, card


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, required=True, help="a drive policy folder")
    parser.add_argument(
        "--dataset", type=Path, required=True, help="a dataset of the policy's teacher's labels"
    )
    parser.add_argument("--out", type=Path, required=True, help="the corrected policy's folder")
    parser.add_argument("--overwrite", action="store_true", help="replace a corrected policy at --out")
    args = parser.parse_args()
    if not (args.policy / "model_card.json").is_file():
        parser.error(f"{args.policy} is not a drive policy folder (no model_card.json): name one")
    run = None
    try:
        # Staged and locked: a second writer is refused, and a killed run leaves no half-written policy at --out.
        run = open_run(
            args.out,
            "prior-correction",
            {"policy": str(args.policy), "dataset": str(args.dataset)},
            staged=True,
            overwrite=args.overwrite,
            inputs=(args.policy, args.dataset),
            what="a corrected policy",
        )
        model, card = corrected(args.policy, args.dataset)
        save_policy(model, run.work, card)
        run.finish()
    except (ValueError, PolicyError, DatasetError, RunError) as error:
        if run is not None:
            run.abandon()  # refused inputs leave nothing behind
        parser.error(str(error))
    print(f"{args.out}: logit shift {card['prior_correction']['logit_shift']}")


if __name__ == "__main__":
    main()
