"""Paired tests between any two policies of one `drive eval` report, as the pipeline's verdict words them.

    python tools/paired_tests.py reports/highway-fast dqfd-0:bc-dqn dqfd-0:ppo-finetuned
    python tools/paired_tests.py new-eval --also old-eval new:old      # policies of two reports on the same seeds
    python tools/paired_tests.py ens --also one set0-e5:set0 set1-e5:set1 --pooled   # and all pairs as one

For each A:B, on the seeds both drove (counting mode): collision rates with McNemar's exact p-value and mean
returns with the paired bootstrap's. A report compares every policy with its first one only; this compares
the pairs asked for. `--pooled` then tests the pairs together, each pair's seeds its own episodes: the first
policy of every pair against the second (five BC fits against their five ensembles, say).
"""

from __future__ import annotations  # noqa: I001

import argparse
from pathlib import Path

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import pandas as pd

from drive.pipeline import paired_verdict


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("report", type=Path, help="a drive eval report folder (with episodes.parquet)")
    parser.add_argument("pairs", nargs="+", metavar="A:B", help="two policy labels of the report(s)")
    parser.add_argument(
        "--also",
        type=Path,
        action="append",
        default=[],
        help="another report's policies too; a label in both must have driven the same episodes",
    )
    parser.add_argument(
        "--pooled",
        action="store_true",
        help="also test the first of every pair against the second, all together",
    )
    args = parser.parse_args()
    frames: dict[str, pd.DataFrame] = {}
    for report in (args.report, *args.also):
        episodes = report / "episodes.parquet"
        if not episodes.is_file():
            parser.error(f"no episodes.parquet in {report}: pass a drive eval report folder")
        table = pd.read_parquet(episodes)
        table = table[table["mode"] == "counting"].drop(columns=["elapsed_s"], errors="ignore")
        for label in dict.fromkeys(table["policy"]):
            episodes_of = table[table["policy"] == label].reset_index(drop=True)
            if label in frames and not frames[label].equals(episodes_of):  # equals: NaN where NaN is alike
                parser.error(
                    f"{label} drove other episodes in {report}: these reports do not share its seeds"
                )
            frames[label] = episodes_of
    rows = {label: frame.to_dict("records") for label, frame in frames.items()}
    pairs = [pair.partition(":")[::2] for pair in args.pairs]
    for pair, labels in zip(args.pairs, pairs, strict=True):
        unknown = [label for label in labels if label not in rows]
        if unknown:
            parser.error(
                f"{pair}: no policy {', '.join(unknown)} in the reports (they have {', '.join(rows)})"
            )
    for first, second in pairs:
        print(f"{first} {paired_verdict(rows, first, second)}")
    if args.pooled:
        # A pair's seeds keyed by the pair, so that a seed of one pair meets only itself in that pair.
        pooled = {
            side: [{**row, "seed": (i, row["seed"])} for i, pair in enumerate(pairs) for row in rows[pair[k]]]
            for k, side in enumerate(("the firsts", "the seconds"))
        }
        print(
            f"pooled over {len(pairs)} pairs, the firsts {paired_verdict(pooled, 'the firsts', 'the seconds')}"
        )


if __name__ == "__main__":
    main()
