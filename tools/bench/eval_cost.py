"""What evaluation costs: per-frame recording and the metric suite against bare simulation, and the wall
time of a full `drive eval` run.

    python tools/bench/eval_cost.py --episodes 100              # overhead, interleaved seed by seed
    python tools/bench/eval_cost.py --episodes 100 --full 1000  # also time `drive eval` on 1,000 episodes

Bare and recorded episodes alternate on the same seeds in one process, so machine noise hits both alike.
Appends a dated section to docs/RESULTS.md (--no-write to only print).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from results_file import append, heading

import drive
from drive.envs import ScenarioConfig, make_env
from drive.metrics import MetricsConfig, episode_metrics
from drive.rollout import ExpertSource, run_episode
from drive.seeding import scenario_seeds


def overhead(scenario: ScenarioConfig, expert: str, n_episodes: int) -> dict[str, float]:
    env = make_env(scenario)
    source, config = ExpertSource(expert), MetricsConfig()
    bare = recorded = measured = 0.0
    for seed in scenario_seeds("eval", 0, n_episodes):
        start = time.perf_counter()
        run_episode(env, source.build(scenario, env, seed), seed, record_frames=False)
        bare += time.perf_counter() - start
        start = time.perf_counter()
        episode = run_episode(env, source.build(scenario, env, seed), seed, record_frames=True)
        middle = time.perf_counter()
        episode_metrics(
            episode.frames,
            episode.frame_dt_s,
            episode_duration_s=scenario.episode_duration_s,
            episode_return=episode.episode_return,
            reference_distance_m=None,
            config=config,
        )
        recorded += middle - start
        measured += time.perf_counter() - middle
    env.close()
    return {
        "bare_s": bare,
        "recording_s": recorded - bare,
        "metrics_s": measured,
        "overhead_pct": 100.0 * (recorded + measured - bare) / bare,
    }


def full_eval(n_episodes: int, n_workers: int, mode: str) -> float:
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "drive",
                "eval",
                "--policy",
                "rule",
                "--scenario",
                "highway-fast",
                "--episodes",
                str(n_episodes),
                "--workers",
                str(n_workers),
                "--autonomy-mode",
                mode,
                "--out",
                f"{folder}/r",
                "--no-progress",
            ],
            check=True,
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
            capture_output=True,
        )
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--episodes", type=int, default=100, help="episodes per variant for the overhead (default 100)"
    )
    parser.add_argument("--expert", default="rule")
    parser.add_argument(
        "--full", type=int, default=0, help="also time drive eval on this many episodes (0: skip)"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    lines = [
        heading("Evaluation cost"),
        "",
        f"`python tools/bench/eval_cost.py --episodes {args.episodes} --full {args.full}` (drive {drive.__version__})",
        "",
    ]
    for name in ("highway-fast", "highway"):
        n = args.episodes if name == "highway-fast" else max(1, args.episodes // 10)
        r = overhead(ScenarioConfig(name=name), args.expert, n)
        lines.append(
            f"- {name}, {args.expert}, {n} episodes interleaved: bare simulation {r['bare_s']:.1f} s, per-frame "
            f"recording +{r['recording_s']:.1f} s, metrics +{r['metrics_s']:.1f} s: overhead {r['overhead_pct']:.0f}% "
            "(target <= 30%)"
        )
        print(lines[-1], flush=True)
    for mode in ("counting", "both") if args.full else ():
        seconds = full_eval(args.full, args.workers, mode)
        lines.append(
            f"- `drive eval --policy rule --scenario highway-fast --episodes {args.full} --workers {args.workers} "
            f"--autonomy-mode {mode}`: {seconds / 60:.1f} min wall (reference driver runs included; target: 10 min "
            "for 1,000 episodes with the fast core)"
        )
        print(lines[-1], flush=True)
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
