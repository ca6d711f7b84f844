"""Scenario seeds as data: fixed, disjoint ranges per use, so every stage and policy sees the traffic it should.

A dataset collected with `--seed 0 --episodes 200` drives training seeds 0..199; evaluation always
draws from the held-out range, which no demonstration, DAgger round or RL run ever touches. Training
picks its checkpoints on the validation range, so a report on the held-out range carries no selection bias.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator
from typing import Literal

import numpy as np

SeedUse = Literal["train", "dagger", "rl", "validation", "eval"]

SEED_RANGES: dict[str, range] = {
    "train": range(1_000_000),
    "dagger": range(1_000_000, 2_000_000),
    "rl": range(2_000_000, 3_000_000),
    "validation": range(8_000_000, 9_000_000),
    "eval": range(9_000_000, 10_000_000),
}


def scenario_seeds(use: SeedUse, first: int, n: int) -> list[int]:
    """`n` consecutive seeds of the `use` range, starting at offset `first` within it."""
    block = SEED_RANGES[use]
    if first < 0 or n < 0 or first + n > len(block):
        raise ValueError(f"seeds {first}..{first + n - 1} fall outside the {use} range of {len(block)} seeds")
    return list(block[first : first + n])


@contextlib.contextmanager
def global_generators_kept() -> Iterator[None]:
    """Restore Python's, numpy's and torch's global generators on exit.

    SB3's `load` reseeds all three with the seed saved in the model: a training run that loads a policy to
    evaluate it in-process would otherwise restart its own random stream at every evaluation."""
    import torch

    states = random.getstate(), np.random.get_state(), torch.get_rng_state()
    try:
        yield
    finally:
        random.setstate(states[0])
        np.random.set_state(states[1])
        torch.set_rng_state(states[2])
