"""Fine-tuning on many batched envs: environment steps per second, and where the time goes.

    python tools/bench/finetune_scale.py --timesteps 1000000  # PPO from the DAgger policy
    python tools/bench/finetune_scale.py --algorithm sac --init DIR --timesteps 50000  # SAC from a BC actor
    python tools/bench/finetune_scale.py --algorithm dqn --init DIR --demo-dataset D --timesteps 50000  # DQfD

Runs `drive finetune` on the batched core as it runs for a user, with its defaults unless overridden
(pull toward the pretrained policy, value warm-up, validation evaluations at the start and the end), and
times its parts: simulation (the vector env's steps), the policy's forward passes and the rollout's
bookkeeping (the rest of the rollouts), the update (PPO's epochs or the off-policy gradient steps, backward
passes included), the pull's own steps, DQfD's pretraining, and the evaluations. Appends a dated section to docs/RESULTS.md
(--no-write to print).
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from results_file import append, heading

import drive
from drive import finetune as finetune_module
from drive.envs import ScenarioConfig
from drive.finetune import FinetuneConfig, finetune
from drive.policies import ALGORITHMS

POLICY = "policies/highway-fast-dagger"
seconds: dict[str, float] = defaultdict(float)


def _timed(owner: object, name: str, part: str) -> None:
    inner = getattr(owner, name)

    @functools.wraps(inner)
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            seconds[part] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def _time_the_pull() -> None:
    build = finetune_module._callbacks

    def callbacks(*args, **kwargs):
        guard = build(*args, **kwargs)
        _timed(guard, "_on_rollout_start", "pull")  # PPO's KL steps
        _timed(guard, "_pull_actor_actions", "pull")  # SAC's BC steps
        return guard

    finetune_module._callbacks = callbacks


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algorithm", choices=tuple(ALGORITHMS), default="ppo")
    parser.add_argument("--init", default=POLICY, help="pretrained policy of the algorithm's own kind")
    parser.add_argument("--demo-dataset", help="off-policy: demonstrations (default: the init card's)")
    parser.add_argument("--timesteps", type=int, default=1_000_000)
    parser.add_argument("--envs", type=int, help="default: drive finetune's")
    parser.add_argument("--n-steps", type=int, help="PPO; default: drive finetune's")
    parser.add_argument("--batch-size", type=int, help="default: drive finetune's")
    parser.add_argument("--utd-ratio", type=float, help="off-policy; default: drive finetune's")
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    from drive.demo_replay import TRAINING_CLASSES
    from drive.policies import sb3_class
    from drive.sim.batch.vec_env import BatchVecEnv

    spec = ALGORITHMS[args.algorithm]
    trained = (
        TRAINING_CLASSES[args.algorithm]()
        if args.algorithm in TRAINING_CLASSES
        else sb3_class(spec.sb3_class)
    )
    _timed(BatchVecEnv, "step_wait", "simulation")
    _timed(trained, "collect_rollouts", "rollouts")
    _timed(trained, "train", "update")
    _timed(finetune_module, "_evaluate_now", "evaluations")
    _timed(finetune_module, "_pretrain", "pretraining")
    _time_the_pull()
    with tempfile.TemporaryDirectory() as tmp:
        config = FinetuneConfig(
            algorithm=args.algorithm,
            scenario=ScenarioConfig(sim="batch", action=spec.actions[0]),
            init=Path(args.init),
            demo_dataset=Path(args.demo_dataset) if args.demo_dataset else None,
            out=Path(tmp) / args.algorithm,
            total_timesteps=args.timesteps,
            n_envs=args.envs,
            n_steps=args.n_steps,
            batch_size=args.batch_size,
            utd_ratio=args.utd_ratio,
            eval_every=args.timesteps,
            n_eval_episodes=args.eval_episodes,
            progress=False,
        )
        start = time.perf_counter()
        result = finetune(config)
        total = time.perf_counter() - start
    forward = seconds["rollouts"] - seconds["simulation"] - seconds["pull"]
    # The pretraining's gradient steps are timed by themselves; its own train() calls are not the update's.
    seconds["update"] -= seconds["pretraining"]
    steps_per_s = args.timesteps / (total - seconds["evaluations"] - seconds["pretraining"])
    first, last = result.curve[0], result.curve[-1]
    sizes = f"{config.n_envs} envs, batch {config.batch_size}, " + (
        f"{config.n_steps} steps per rollout"
        if not spec.off_policy
        else f"update-to-data ratio {config.utd_ratio:g} ({config.train_schedule[1]} gradient steps every "
        f"{config.train_schedule[0]} steps of all envs)"
    )
    update = "PPO update" if not spec.off_policy else f"{spec.sb3_class} gradient steps"
    pull = {"kl": "KL pull", "action_distance": "BC pull"}.get(
        spec.pull, "demonstration terms (in the update)"
    )
    lines = [
        heading(f"{args.algorithm.upper()} fine-tuning on the batched core"),
        "",
        "`python tools/bench/finetune_scale.py "
        + " ".join(
            f"--{name.replace('_', '-')} {value}"
            for name, value in vars(args).items()
            if value is not None and name != "no_write"
        )
        + f"` (drive {drive.__version__}; {sizes})",
        "",
        f"- {args.timesteps:,} environment steps in {total / 60:.1f} min wall clock, "
        f"{steps_per_s:,.0f} steps/s outside the evaluations and the pretraining",
        f"- simulation {seconds['simulation']:.0f} s, policy forward passes and rollout bookkeeping "
        f"{forward:.0f} s, {update} {seconds['update']:.0f} s, {pull} {seconds['pull']:.0f} s, "
        f"evaluations {seconds['evaluations']:.0f} s ({args.eval_episodes} validation episodes at the start "
        f"and the end), DQfD pretraining {seconds['pretraining']:.0f} s ({config.pretrain_steps:,} gradient steps)",
        f"- validation at step 0: return {first['return_mean']:.2f}, collisions "
        f"{100 * first['collision_rate']:.1f}%; at step {last['step']:,}: return {last['return_mean']:.2f}, "
        f"collisions {100 * last['collision_rate']:.1f}% (a throughput run, not a tuned one)",
    ]
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
