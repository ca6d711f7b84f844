"""Scripted experts and reference policies, all behind SB3's `predict(obs, state, episode_start, deterministic)`.

| name          | actions    | reads               | what it is                                           |
|---------------|------------|---------------------|------------------------------------------------------|
| rule          | discrete   | observation (*)     | IDM + MOBIL + gap/TTC check, mapped to meta-actions  |
| rule-far-lane | discrete   | observation (*)     | rule; waits while a car is alongside, a lane further |
| pursuit       | continuous | observation (*)     | IDM + MOBIL + Stanley lateral control, rate-limited  |
| planner       | discrete   | simulator (copies)  | look-ahead over meta-actions, rule driver as rollout |
| vi            | discrete   | simulator (TTC MDP) | value iteration on highway-env's finite MDP          |
| idle          | both       | nothing             | keeps lane and speed                                 |
| random        | both       | nothing             | uniform random actions                               |

(*) The kinematics observation. On an image scenario they read it through `KinematicsView`, which
computes it from the simulator: there they are privileged, since the learner sees only images.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from drive.envs import ActionKind, ObservationKind, ScenarioConfig


@dataclass(frozen=True)
class ExpertSpec:
    actions: tuple[ActionKind, ...]
    observations: tuple[ObservationKind, ...]
    privileged: bool
    summary: str


EXPERTS: dict[str, ExpertSpec] = {
    "rule": ExpertSpec(
        ("discrete",), ("kinematics", "image"), False, "IDM + MOBIL + gap/TTC check (meta-actions)"
    ),
    "rule-far-lane": ExpertSpec(
        ("discrete",),
        ("kinematics", "image"),
        False,
        "rule that waits while a car is alongside beyond the target lane",
    ),
    "pursuit": ExpertSpec(("continuous",), ("kinematics", "image"), False, "IDM + MOBIL + Stanley steering"),
    "planner": ExpertSpec(("discrete",), ("kinematics",), True, "look-ahead on simulator copies"),
    "vi": ExpertSpec(("discrete",), ("kinematics", "image"), True, "value iteration on the TTC MDP"),
    "idle": ExpertSpec(("discrete", "continuous"), ("kinematics", "image"), False, "keeps lane and speed"),
    "random": ExpertSpec(
        ("discrete", "continuous"), ("kinematics", "image"), False, "uniform random actions"
    ),
}


RULE_EXPERTS = ("rule", "rule-far-lane")
"""The experts built from `RuleConfig` and driven by `RuleExpert`."""


def check_expert_fits(name: str, scenario: ScenarioConfig) -> None:
    """Raise ValueError with what to do when `name` cannot drive `scenario`."""
    if name not in EXPERTS:
        raise ValueError(f"unknown expert {name!r}: choose one of {', '.join(EXPERTS)}")
    spec = EXPERTS[name]
    if scenario.action not in spec.actions:
        fitting = [n for n, s in EXPERTS.items() if scenario.action in s.actions]
        raise ValueError(
            f"expert {name!r} drives {'/'.join(spec.actions)} actions, but the scenario uses {scenario.action} "
            f"actions: pick --action {spec.actions[0]} or one of the experts {', '.join(fitting)}"
        )
    if scenario.observation not in spec.observations:
        fitting = [
            n
            for n, s in EXPERTS.items()
            if scenario.observation in s.observations and scenario.action in s.actions
        ]
        raise ValueError(
            f"expert {name!r} decides from the kinematics observation of simulator copies, not from images: "
            f"use one of the experts {', '.join(fitting)} for {scenario.observation} observations"
        )
    if spec.privileged and scenario.sim == "batch":
        raise ValueError(
            f"expert {name!r} reads highway-env's simulator, which the batched core replaces: use --sim fast"
            ' (sim = "fast" in a pipeline config)'
        )


def expert_config(name: str, scenario: ScenarioConfig) -> Any:
    """The thresholds expert `name` drives `scenario` with, or None for the experts without any. `make_expert`
    builds from these, so what a dataset records (`expert_settings`) is what drove."""
    if name in RULE_EXPERTS:
        from drive.experts.rule import RuleConfig

        config = RuleConfig.for_set_points(scenario.target_speeds)
        return config.watching_far_lane() if name == "rule-far-lane" else config
    if name == "pursuit":
        from drive.experts.pursuit import PursuitConfig

        return PursuitConfig()
    if name == "planner":
        from drive.experts.planner import PlannerConfig

        return PlannerConfig.for_set_points(scenario.target_speeds)
    return None


def expert_settings(name: str, scenario: ScenarioConfig) -> dict[str, Any] | None:
    """`expert_config` as JSON data; the planner's includes the `rule` its look-ahead rolls out."""
    config = expert_config(name, scenario)
    if config is None:
        return None
    settings = _drop_unused_checks(asdict(config))
    if name in RULE_EXPERTS:
        from drive.experts.rule import holds_lane_changes

        if holds_lane_changes(
            scenario.policy_dt_s
        ):  # recorded only where it acts, so 1 Hz records stay as they were
            settings["hold_lane_changes"] = True
    if name == "planner":
        settings["rollout"] = expert_settings("rule", scenario)
    return json.loads(json.dumps(settings))


def _drop_unused_checks(settings: dict[str, Any]) -> dict[str, Any]:
    """`settings` without the lane-change checks added after datasets recorded settings, where they are off, so
    those datasets resume and compare as before."""
    out = {}
    anticipating = settings.get("anticipation_s", 0.0) != 0.0
    for key, value in settings.items():
        if isinstance(value, dict):
            value = _drop_unused_checks(value)
        if key == "far_lane_behind_m" and value == 0.0:
            continue
        if key in ("anticipation_s", "anticipated_brake_mps2") and not anticipating:
            continue
        out[key] = value
    return out


def make_expert(name: str, scenario: ScenarioConfig, env: gym.Env, *, rng: np.random.Generator) -> Any:
    """Build expert `name` for `scenario`; privileged experts keep a reference to `env`'s simulator."""
    check_expert_fits(name, scenario)
    lanes = scenario.effective_lanes_count
    if name in (*RULE_EXPERTS, "pursuit"):
        from drive.experts.pursuit import PursuitExpert
        from drive.experts.rule import RuleExpert
        from drive.experts.view import KinematicsView

        config = expert_config(name, scenario)
        expert = (
            RuleExpert(lanes, scenario.target_speeds, config, scenario.policy_dt_s)
            if name != "pursuit"
            else PursuitExpert(lanes, scenario.policy_dt_s, config)
        )
        return KinematicsView(expert, env, scenario) if scenario.observation == "image" else expert
    if name == "planner":
        from drive.experts.planner import PlannerExpert
        from drive.experts.rule import RuleExpert

        return PlannerExpert(
            env,
            RuleExpert(lanes, scenario.target_speeds, expert_config("rule", scenario), scenario.policy_dt_s),
            expert_config(name, scenario),
        )
    if name == "vi":
        from drive.experts.vi import ValueIterationExpert

        return ValueIterationExpert(env)
    from drive.experts.reference import IdlePolicy, RandomPolicy

    if name == "idle":
        return IdlePolicy(env.action_space)
    if name == "random":
        return RandomPolicy(env.action_space, rng=rng)
    raise ValueError(f"expert {name!r} is listed in EXPERTS but make_expert does not build it")
