"""PPO fine-tuning on hundreds of batched envs: environment steps per second, and where the time goes.

    python tools/bench/ppo_scale.py --timesteps 1000000 --envs 256 --n-steps 32 --batch-size 1024

Runs `drive finetune ppo` from the reference DAgger policy on the batched core, as `drive finetune` runs it
(KL pull toward the pretrained policy, value warm-up, validation evaluations at the start and the end),
and times its parts: simulation (the vector env's steps), the policy's forward passes and the rollout's
bookkeeping (the rest of the rollouts), the update (PPO's epochs, backward passes included), the KL
pull's own steps, and the evaluations. Appends a dated section to docs/RESULTS.md (--no-write to print).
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


def _time_the_kl_pull() -> None:
    build = finetune_module._callbacks

    def callbacks(*args, **kwargs):
        guard = build(*args, **kwargs)
        _timed(guard, "_on_rollout_start", "kl pull")
        return guard

    finetune_module._callbacks = callbacks


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--timesteps", type=int, default=1_000_000)
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--n-steps", type=int, default=32)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    from stable_baselines3 import PPO

    from drive.sim.batch.vec_env import BatchVecEnv

    _timed(BatchVecEnv, "step_wait", "simulation")
    _timed(PPO, "collect_rollouts", "rollouts")
    _timed(PPO, "train", "update")
    _timed(finetune_module, "_evaluate_now", "evaluations")
    _time_the_kl_pull()
    with tempfile.TemporaryDirectory() as tmp:
        config = FinetuneConfig(
            algorithm="ppo",
            scenario=ScenarioConfig(sim="batch"),
            init=Path(POLICY),
            out=Path(tmp) / "ppo",
            total_timesteps=args.timesteps,
            n_envs=args.envs,
            n_steps=args.n_steps,
            batch_size=args.batch_size,
            eval_every=args.timesteps,
            n_eval_episodes=args.eval_episodes,
            progress=False,
        )
        start = time.perf_counter()
        result = finetune(config)
        total = time.perf_counter() - start
    forward = seconds["rollouts"] - seconds["simulation"] - seconds["kl pull"]
    steps_per_s = args.timesteps / (total - seconds["evaluations"])
    first, last = result.curve[0], result.curve[-1]
    lines = [
        heading("PPO fine-tuning on the batched core"),
        "",
        f"`python tools/bench/ppo_scale.py --timesteps {args.timesteps} --envs {args.envs} --n-steps "
        f"{args.n_steps} --batch-size {args.batch_size} --eval-episodes {args.eval_episodes}` "
        f"(drive {drive.__version__}, from {POLICY})",
        "",
        f"- {args.timesteps:,} environment steps in {total / 60:.1f} min wall clock (target <= 45 min), "
        f"{steps_per_s:,.0f} steps/s outside the evaluations",
        f"- simulation {seconds['simulation']:.0f} s, policy forward passes and rollout bookkeeping "
        f"{forward:.0f} s, PPO update {seconds['update']:.0f} s, KL pull {seconds['kl pull']:.0f} s, "
        f"evaluations {seconds['evaluations']:.0f} s ({args.eval_episodes} validation episodes at the start "
        "and the end)",
        f"- validation at step 0: return {first['return_mean']:.2f}, collisions "
        f"{100 * first['collision_rate']:.1f}%; at step {last['step']:,}: return {last['return_mean']:.2f}, "
        f"collisions {100 * last['collision_rate']:.1f}% (a throughput run, not a tuned one)",
    ]
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
