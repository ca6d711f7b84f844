"""What a user waits for before drive does anything: `drive --help`, and `drive dataset info` read from the
parquet files against the same summary through LeRobot's loader (the path it took before).

    python tools/bench/cli_start.py --dataset datasets/highway-fast-rule --repeats 3

Each repeat runs every command once, in turn, in fresh processes, so machine noise hits all alike. Appends a
dated section to docs/RESULTS.md (--no-write to only print).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from results_file import append, heading

# The summary as `drive dataset info` computed it before: every frame through LeRobot, then numpy.
THROUGH_LEROBOT = """
import sys
import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np
from drive.dataset import load_demonstrations
demos = load_demonstrations(sys.argv[1])
episodes = np.unique(demos.episode_index)
print(len(episodes), sum(demos.rewards[demos.episode_index == e].sum() for e in episodes) / len(episodes))
"""


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", required=True, help="a drive dataset folder")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--no-write", action="store_true", help="print only; do not append to docs/RESULTS.md"
    )
    args = parser.parse_args()
    commands = {
        "drive --help": [sys.executable, "-m", "drive", "--help"],
        "drive dataset info (parquet columns)": [
            sys.executable,
            "-m",
            "drive",
            "dataset",
            "info",
            args.dataset,
        ],
        "the same summary through LeRobot's loader": [sys.executable, "-c", THROUGH_LEROBOT, args.dataset],
    }
    times: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(args.repeats):
        for name, command in commands.items():
            times[name].append(timed(command))
    lines = [
        heading("Time to first output of the CLI"),
        "",
        f"`python tools/bench/cli_start.py --dataset {args.dataset} --repeats {args.repeats}` (median of fresh processes, "
        "interleaved):",
        "",
        "| command | median | runs |",
        "|---|---|---|",
        *(
            f"| {name} | {statistics.median(runs):.2f} s | {', '.join(f'{t:.2f}' for t in runs)} |"
            for name, runs in times.items()
        ),
        "",
    ]
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
