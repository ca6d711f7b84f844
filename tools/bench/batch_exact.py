"""The batched core against the exact core, episode by episode, from the same seeds and actions.

    python tools/bench/batch_exact.py --scenario highway-fast --driver rule --episodes 1000

Each episode runs on both cores with the same seed; the driver (`rule`, `random`, or a policy path such
as policies/highway-fast-dagger) acts on each core's own observations. An episode counts as identical
when every step's observation bytes, reward bits, flags, info and every vehicle's state agree (the
record of tests/test_batch.py). The summary statistics of both cores (collision rate, mean speed,
return, ego lane changes per km, with 95% intervals, and Welch's t on per-episode returns) are printed
beside, for the case where some episode differs. Appends to docs/RESULTS.md (--no-write to print).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

import drive  # noqa: E402, F401, I001  (before numpy and torch: it pins their CPU paths)
import numpy as np  # noqa: E402
from results_file import append, heading  # noqa: E402
from test_batch import _episode  # noqa: E402  (the tests' own step-by-step record)

from drive.envs import ScenarioConfig, register_envs  # noqa: E402
from drive.stats import wilson_interval  # noqa: E402


def _summary(record: list) -> dict[str, float]:
    steps = record[1:]
    crashed = any(step[2] for step in steps)
    speeds = [step[4][0] for step in steps]
    ego = [step[5][0] for step in steps]
    distance_km = max(ego[-1][0] - record[0][1][0][0], 1e-9) / 1000
    lane_changes = sum(a[4] != b[4] for a, b in zip(ego, ego[1:], strict=False))
    rewards = [float(np.frombuffer(step[1], dtype=np.float64)[0]) for step in steps]
    return {
        "crashed": float(crashed),
        "speed": float(np.mean(speeds)),
        "return": float(np.sum(rewards)),
        "lane_changes_per_km": lane_changes / distance_km,
    }


def _mean_interval(values: np.ndarray) -> str:
    half = 1.96 * values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return f"{values.mean():.4f} [{values.mean() - half:.4f}, {values.mean() + half:.4f}]"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenario", default="highway-fast", choices=("highway-fast", "highway"))
    parser.add_argument("--action", default="discrete", choices=("discrete", "continuous"))
    parser.add_argument("--driver", default="rule", help="rule, pursuit, random, or a policy folder")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    register_envs()
    scenario = ScenarioConfig(name=args.scenario, action=args.action)
    driver: object = args.driver
    if Path(args.driver).exists():
        from drive.policies import load_model

        driver = load_model(Path(args.driver))
    identical, differing = 0, []
    summaries: dict[str, list[dict[str, float]]] = {"fast": [], "batch": []}
    seconds = {"fast": 0.0, "batch": 0.0}
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        records = {}
        for sim in ("fast", "batch"):
            start = time.process_time()
            records[sim] = _episode(scenario.replace(sim=sim), seed, driver)
            seconds[sim] += time.process_time() - start
            summaries[sim].append(_summary(records[sim]))
        if records["fast"] == records["batch"]:
            identical += 1
        else:
            step = next(t for t, (a, b) in enumerate(zip(records["fast"], records["batch"])) if a != b)
            differing.append(f"seed {seed} from step {step}")
    n = args.episodes
    name = Path(args.driver).name
    lines = [
        heading(f"Batched core against the exact core: {args.scenario}, {args.action}, {name}"),
        "",
        f"`python tools/bench/batch_exact.py --scenario {args.scenario} --action {args.action} "
        f"--driver {args.driver} --episodes {n} --first-seed {args.first_seed}`",
        "",
        f"- bitwise identical episodes: {identical}/{n}"
        + (f" (differing: {', '.join(differing[:10])})" if differing else ""),
        f"- CPU seconds (driver included): exact {seconds['fast']:.0f}, batched {seconds['batch']:.0f}",
        "",
        "| statistic | exact core | batched core |",
        "|---|---|---|",
    ]
    for key in ("crashed", "speed", "return", "lane_changes_per_km"):
        a = np.array([s[key] for s in summaries["fast"]])
        b = np.array([s[key] for s in summaries["batch"]])
        if key == "crashed":
            cells = [
                f"{v.mean():.4f} [{wilson_interval(int(v.sum()), n)[0]:.4f}, {wilson_interval(int(v.sum()), n)[1]:.4f}]"
                for v in (a, b)
            ]
        else:
            cells = [_mean_interval(a), _mean_interval(b)]
        lines.append(f"| {key} | {cells[0]} | {cells[1]} |")
    a = np.array([s["return"] for s in summaries["fast"]])
    b = np.array([s["return"] for s in summaries["batch"]])
    se = math.sqrt(a.var(ddof=1) / n + b.var(ddof=1) / n)
    lines.append("")
    lines.append(f"- Welch's t on per-episode returns: {(a.mean() - b.mean()) / se if se > 0 else 0.0:.3f}")
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
