"""What a policy's evaluation holds in memory, episode after episode: the process's resident size with the
rollout's heap trim after each episode (drive's behaviour) and without it.

    python tools/bench/eval_memory.py --episodes 20                   # the shipped camera policy, exact core
    python tools/bench/eval_memory.py --policy policies/highway-fast-dagger --episodes 200

The two arms run side by side, one process each on the same seeds, so machine noise hits both alike.
Appends a dated section to docs/RESULTS.md (--no-write to only print).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from results_file import append, heading

ROOT = Path(__file__).resolve().parents[2]


def resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def arm(policy: str, n_episodes: int, trim: bool, every: int) -> None:
    """Run the episodes in this process through `drive.rollout.run_episodes`; print one JSON line per sample."""
    import drive.rollout
    from drive.envs import ScenarioConfig
    from drive.policies import PolicySource, read_card
    from drive.seeding import scenario_seeds

    if not trim:
        drive.rollout._release_freed_memory = lambda: None
    # The policy's own settings (camera, decision rate, set-points) on the exact core, as drive eval drives it.
    scenario = ScenarioConfig.from_dict({**read_card(Path(policy))["scenario"], "sim": "fast"})
    start = time.perf_counter()
    seeds = scenario_seeds("eval", 0, n_episodes)
    for i, _ in enumerate(drive.rollout.run_episodes(scenario, PolicySource(policy), seeds), start=1):
        if i % every == 0 or i == 1:
            sample = {"episodes": i, "resident_mb": resident_mb(), "seconds": time.perf_counter() - start}
            print(json.dumps(sample), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--policy", default="policies/highway-fast-image-dagger", help="relative to the repository"
    )
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--every", type=int, default=5, help="episodes between samples")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--arm", choices=["trim", "no-trim"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.arm:
        arm(args.policy, args.episodes, args.arm == "trim", args.every)
        return
    policy = str(ROOT / args.policy)
    command = [sys.executable, __file__, "--policy", policy, "--episodes", str(args.episodes)]
    command += ["--every", str(args.every)]
    runs = {
        name: subprocess.Popen([*command, "--arm", name], stdout=subprocess.PIPE, text=True)
        for name in ("trim", "no-trim")
    }
    samples = {}
    for name, process in runs.items():
        out, _ = process.communicate()
        if process.returncode:
            raise SystemExit(f"the {name} arm failed (exit {process.returncode})")
        samples[name] = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    lines = [
        heading("Evaluation memory: the heap trim after each episode"),
        "",
        f"`python tools/bench/eval_memory.py --policy {args.policy} --episodes {args.episodes}`, "
        "both arms side by side on the same seeds, one process each.",
        "",
        "| episodes | resident, trim (MB) | resident, no trim (MB) | seconds, trim | seconds, no trim |",
        "|---|---|---|---|---|",
    ]
    for with_trim, without in zip(samples["trim"], samples["no-trim"], strict=True):
        lines.append(
            f"| {with_trim['episodes']} | {with_trim['resident_mb']:.0f} | {without['resident_mb']:.0f} | "
            f"{with_trim['seconds']:.0f} | {without['seconds']:.0f} |"
        )
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
