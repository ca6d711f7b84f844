"""The stack at batch speed: `drive eval`, `drive collect` and a DAgger round's rollouts, wall clock, on the
exact core (`--sim fast`, one episode at a time per worker) and the batched core (`--sim batch`, envs in
lockstep), side by side in one run.

    python tools/bench/stack.py                       # 2,000 eval and 1,000 collect episodes batched
    python tools/bench/stack.py --baseline 200        # the exact core on the first 200 of them

The exact core runs the first `--baseline` episodes of each job (all of them take it about 20 minutes for
eval alone), the batched core those and the whole job; the ratio is on the shared episodes. Collection also
runs with its datasets written through LeRobot's own writer, frame by frame, instead of drive's commit
writer. Every command is the CLI's, run as a user runs it, with 2 workers. Appends a dated section to
docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results_file import append, heading

import drive

POLICY = "policies/highway-fast-dagger"


# `python -m drive`, with image-free datasets written through LeRobot's own writer, frame by frame, as
# drive wrote them before its commit writer.
_LEROBOT_WRITER = (
    "import sys, drive.dataset, drive.cli; drive.dataset._ARRAY_WRITER = False; sys.exit(drive.cli.main())"
)


def _timed(command: list[str], lerobot_writer: bool = False) -> float:
    start = time.perf_counter()
    python = [sys.executable, "-c", _LEROBOT_WRITER] if lerobot_writer else [sys.executable, "-m", "drive"]
    subprocess.run([*python, *command], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def _eval(sim: str, episodes: int, out: Path, workers: int) -> float:
    return _timed([
        "eval", "--policy", POLICY, "--episodes", str(episodes), "--autonomy-mode", "counting",
        "--videos", "0", "--sim", sim, "--workers", str(workers), "--out", str(out), "--no-progress",
    ])  # fmt: skip


def _collect(sim: str, episodes: int, out: Path, workers: int, lerobot_writer: bool = False) -> float:
    return _timed([
        "collect", "--expert", "rule", "--episodes", str(episodes), "--sim", sim, "--workers", str(workers),
        "--out", str(out), "--no-progress",
    ], lerobot_writer)  # fmt: skip


def _dagger_round(sim: str, episodes: int, workers: int) -> float:
    """The rollouts of one DAgger round: the learner acting (beta 0), the rule labelling every step."""
    from drive.dagger import MixtureSource
    from drive.envs import ScenarioConfig
    from drive.rollout import run_episodes
    from drive.seeding import scenario_seeds

    start = time.perf_counter()
    seeds = scenario_seeds("dagger", 0, episodes)
    source = MixtureSource(POLICY, "rule", 0.0, 1)
    for _ in run_episodes(ScenarioConfig(sim=sim), source, seeds, n_workers=workers, record_frames=False):
        pass
    return time.perf_counter() - start


def _time_lerobot_writer(args: argparse.Namespace, folder: Path, lines: list[str]) -> None:
    """The batched core's collection again, its dataset written through LeRobot's own writer."""
    base = min(args.baseline, args.collect_episodes)
    lerobot = _collect("batch", base, folder / "collect-lerobot", args.workers, lerobot_writer=True)
    whole = _collect(
        "batch", args.collect_episodes, folder / "collect-lerobot-whole", args.workers, lerobot_writer=True
    )
    lines.append(
        f"| drive collect, rule, batched core, written through LeRobot's writer frame by frame "
        f"| {base} / {args.collect_episodes} | | {lerobot:.1f} s | | {whole:.1f} s | |"
    )
    print(lines[-1], flush=True)


def _time_dagger_rounds(args: argparse.Namespace, lines: list[str]) -> None:
    base = min(args.baseline, args.dagger_episodes)
    exact = _dagger_round("fast", base, args.workers)
    batched = _dagger_round("batch", base, args.workers)
    whole = _dagger_round("batch", args.dagger_episodes, args.workers)
    lines.append(
        f"| DAgger round's rollouts (learner acts, rule labels) | {base} / {args.dagger_episodes} "
        f"| {exact:.1f} s | {batched:.1f} s | {exact / batched:.1f}x | {whole:.1f} s | <= 1 min + training |"
    )
    print(lines[-1], flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--eval-episodes", type=int, default=2000)
    parser.add_argument("--collect-episodes", type=int, default=1000)
    parser.add_argument("--dagger-episodes", type=int, default=200)
    parser.add_argument("--baseline", type=int, default=200, help="episodes of each job on the exact core")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--jobs",
        default="eval,collect,dagger",
        help="which of eval, collect and dagger to time (default: all)",
    )
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    lines = [
        heading("The stack on the batched core"),
        "",
        f"`python tools/bench/stack.py --eval-episodes {args.eval_episodes} --collect-episodes "
        f"{args.collect_episodes} --dagger-episodes {args.dagger_episodes} --baseline {args.baseline} "
        f"--jobs {args.jobs}` "
        f"(drive {drive.__version__}, {args.workers} workers, wall clock)",
        "",
        "| job | episodes | exact core (`--sim fast`) | batched core | speed-up | batched, whole job | target |",
        "|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        chosen = set(args.jobs.split(","))
        jobs = [
            ("drive eval, DAgger policy, counting", args.eval_episodes, _eval, "<= 3 min (aim 1)"),
            ("drive collect, rule", args.collect_episodes, _collect, "<= 1 min"),
        ]
        for name, total, run, target in jobs:
            if run.__name__.removeprefix("_") not in chosen:
                continue
            base = min(args.baseline, total)
            exact = run("fast", base, folder / f"{run.__name__}-fast", args.workers)
            batched = run("batch", base, folder / f"{run.__name__}-batch", args.workers)
            whole = run("batch", total, folder / f"{run.__name__}-whole", args.workers)
            lines.append(
                f"| {name} | {base} / {total} | {exact:.1f} s | {batched:.1f} s | {exact / batched:.1f}x "
                f"| {whole:.1f} s | {target} |"
            )
            print(lines[-1], flush=True)
        if "collect" in chosen:  # the same collection through LeRobot's writer: what drive's own saves
            _time_lerobot_writer(args, folder, lines)
        if "dagger" in chosen:
            _time_dagger_rounds(args, lines)
    lines += [
        "",
        "Wall clock includes each command's start (imports, loading the policy, compiling from the cache), "
        "the report or the dataset's writing, and for eval the rule's reference run on the same seeds.",
    ]
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
