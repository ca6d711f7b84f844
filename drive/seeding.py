"""Scenario seeds as data: fixed, disjoint ranges per use, so every stage and policy sees the traffic it should.

A dataset collected with `--seed 0 --episodes 200` drives training seeds 0..199; evaluation always
draws from the held-out range, which no demonstration, DAgger round or RL run ever touches. Training
picks its checkpoints on the validation range, so a report on the held-out range carries no selection bias.
"""

from __future__ import annotations

from typing import Literal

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
