"""Where a learner's crashes come from: the expert's own, a fatal decision just before, or a state set up earlier.

Each policy drives the seeds with the expert labelling every state (DAgger's mixture at beta 0). A crash on a
seed where the expert, driving alone, crashes too is the expert's own. For every other crash the episode is
replayed with the expert taking over after the learner's first k decisions, for every k: the latest k from
which the expert still avoids the crash is where the learner decided it. Decided within `--horizon` decisions
of the crash, it is a mistake DAgger's `--critical-weight` can find; decided earlier, the expert itself could
not save the state the learner left it many decisions on. The expert's own crashes are searched for escapes:
states within `--horizon` decisions of the crash where another meta-action, the expert driving on, avoids it
(DAgger's `--escape-labels`).

    python tools/crash_anatomy.py --policy dagger=policies/highway-fast-dagger --first-seed 5000 --episodes 2500
"""

from __future__ import annotations  # noqa: I001

import argparse
import statistics

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.dagger import MixtureSource, find_escapes, replay_crashes
from drive.envs import ScenarioConfig
from drive.rollout import ExpertSource, run_episodes


def crash_seeds(scenario: ScenarioConfig, source, seeds, workers: int) -> dict[int, tuple[int, ...]]:
    """seed -> the executed actions, up to the crash, for the seeds whose episode crashes."""
    return {
        e.seed: tuple(int(a) for a in np.asarray(e.actions).reshape(-1))
        for e in run_episodes(scenario, source, seeds, n_workers=workers, record_frames=False)
        if e.crashed
    }


def decided_at(
    scenario: ScenarioConfig, expert: str, executed: dict[int, list[int]], workers: int
) -> dict[int, int]:
    """seed -> the latest k from which the expert, taking over after the first k executed actions, avoids the
    crash (-1 where it never does)."""
    recorded = {seed: tuple(a) for seed, a in executed.items()}
    crash_at = replay_crashes(
        scenario,
        expert,
        recorded,
        {seed: list(range(len(a) + 1)) for seed, a in recorded.items()},
        n_workers=workers,
    )
    return {
        seed: max((k for k in range(len(a) + 1) if crash_at[(seed, k)] is None), default=-1)
        for seed, a in recorded.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", required=True, help="NAME=PATH of a discrete policy")
    parser.add_argument("--expert", default="rule")
    parser.add_argument("--scenario", default="highway-fast")
    parser.add_argument("--first-seed", type=int, default=5000, help="validation seeds by default")
    parser.add_argument("--episodes", type=int, default=2500)
    parser.add_argument(
        "--horizon", type=int, default=5, help="decisions before the crash that count as just before"
    )
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    scenario = ScenarioConfig(name=args.scenario)
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    expert_crashes = crash_seeds(scenario, ExpertSource(args.expert), seeds, args.workers)
    escapes = find_escapes(
        scenario,
        args.expert,
        [(seed, actions, actions) for seed, actions in expert_crashes.items()],
        args.horizon,
        n_workers=args.workers,
    )
    print(
        f"{args.expert} alone: {len(expert_crashes)} crashes in {args.episodes} episodes, "
        f"{len({seed for seed, _, _ in escapes})} with an escape within the horizon ({len(escapes)} states)"
    )
    print(
        "| policy | crashes | on the expert's crash seeds | own | decided within the horizon | decided earlier | "
        "decisions from deciding to crashing (earlier ones) |"
    )
    print("|---|---|---|---|---|---|---|")
    for named in args.policy:
        name, path = named.split("=", 1)
        executed, crash_at = {}, {}
        source = MixtureSource(path, args.expert, beta=0.0, round_number=1)
        for e in run_episodes(scenario, source, seeds, n_workers=args.workers, record_frames=False):
            if e.crashed:
                crash_at[e.seed] = len(e) - 1
                if e.seed not in expert_crashes:
                    executed[e.seed] = [int(a) for a in np.asarray(e.actions).reshape(-1)]
        latest = decided_at(scenario, args.expert, executed, args.workers) if executed else {}
        gaps = {seed: crash_at[seed] - k for seed, k in latest.items()}
        near = [s for s, gap in gaps.items() if gap <= args.horizon]
        early = sorted(gaps[s] for s in gaps if s not in near)
        print(
            f"| {name} | {len(crash_at)} | {len(crash_at) - len(executed)} | {len(executed)} | {len(near)} | "
            f"{len(early)} | {', '.join(map(str, early))}{f' (median {statistics.median(early)})' if early else ''} |"
        )


if __name__ == "__main__":
    main()
