"""`drive collect`: record an expert's demonstrations as a LeRobot dataset, crash-safe and resumable.

With `action_noise`, the executed actions are disturbed and the expert's own actions recorded as labels
(DART, Laskey et al. 2017): the demonstrations then show how the expert recovers from the small drifts a
cloned policy makes, without querying the expert on the learner's states as DAgger does.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import drive
from drive.dataset import DRIVE_META, DatasetError, DatasetSpec, read_metadata, recover, write_episodes
from drive.envs import META_ACTIONS, ScenarioConfig, make_env
from drive.experts import check_expert_fits, expert_settings
from drive.rollout import (
    LOCKSTEP_ENVS,
    Backend,
    Episode,
    ExpertSource,
    LabellingPolicy,
    labelled,
    run_episodes,
)
from drive.runs import EPISODES_TELL_AT, Progress, Run, open_run
from drive.seeding import scenario_seeds

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CollectConfig:
    """Which expert drives which scenario, how many episodes, and where the dataset goes."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    expert: str = "rule"
    """Who drives: rule, rule-far-lane, pursuit, planner, vi, idle or random."""
    n_episodes: int = 200
    """Episodes in the finished dataset (with --resume: the total, counting those already recorded)."""
    seed: int = 0
    """First training seed; episode i uses training seed `seed + i`."""
    action_noise: float = 0.0
    """Disturb the executed actions (DART), recording the expert's as labels: the std of Gaussian noise on
    continuous actions in [-1, 1], or the probability of a random meta-action on discrete ones (0: off)."""
    noise_actions: tuple[str, ...] | None = None
    """Discrete actions: the meta-actions a disturbance draws from (default: all five). IDLE,FASTER,SLOWER
    disturbs the speed alone: random lane changes crash the disturbed rule itself (docs/RESULTS.md)."""
    out: Path = Path("datasets/highway-fast-rule")
    """Dataset directory (a LeRobot v3 dataset)."""
    n_workers: int = 1
    """Worker processes running episodes; the dataset is the same for any count."""
    n_envs: int = LOCKSTEP_ENVS
    """Envs each worker steps in lockstep on the batched core; results do not depend on the count."""
    backend: Backend = "local"
    """Where episodes run: local (worker processes here) or ray (Ray tasks, local or on a cluster)."""
    ray_address: str | None = None
    """Ray cluster to join with --backend ray (e.g. auto or ray://HEAD:10001); unset starts a local Ray."""
    resume: bool = False
    """Add the missing episodes to an existing dataset, skipping seeds already recorded."""
    overwrite: bool = False
    """Delete an existing dataset at `out` first."""
    commit_every: int = 100
    """Episodes per crash-safe commit: a killed run loses at most the episodes since the last one."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        check_expert_fits(self.expert, self.scenario)
        for name in ("n_episodes", "n_workers", "n_envs", "commit_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.replace('n_', '')} is {getattr(self, name)}: use at least 1")
        if self.seed < 0:
            raise ValueError(f"seed is {self.seed}: use a seed >= 0")
        if not 0.0 <= self.action_noise <= (1.0 if self.scenario.action == "discrete" else 0.5):
            limit = "a probability in [0, 1]" if self.scenario.action == "discrete" else "a std in [0, 0.5]"
            raise ValueError(f"action noise is {self.action_noise}: use {limit} (0: off)")
        if self.noise_actions is not None:
            if self.scenario.action != "discrete" or not self.action_noise:
                raise ValueError(
                    "--noise-actions picks the meta-actions of discrete noise: add --action-noise P, on discrete actions"
                )
            unknown = [name for name in self.noise_actions if name not in META_ACTIONS]
            if unknown or not self.noise_actions or len(set(self.noise_actions)) < len(self.noise_actions):
                raise ValueError(
                    f"noise actions {','.join(self.noise_actions)!r}: use distinct names of {','.join(META_ACTIONS)}"
                )
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite contradict each other: pick one")


@dataclass(frozen=True)
class CollectResult:
    path: Path
    n_added: int
    n_episodes: int
    n_frames_added: int
    seconds: float


def _dataset_spec(config: CollectConfig) -> DatasetSpec:
    env: Any = make_env(config.scenario)
    try:
        obs_shape = tuple(env.observation_space.shape)
        discrete = config.scenario.action == "discrete"
        return DatasetSpec(
            fps=config.scenario.effective_policy_frequency_hz,
            observation_shape=obs_shape,
            image_shape=(obs_shape[2], obs_shape[1]) if config.scenario.observation == "image" else None,
            action_kind=config.scenario.action,
            action_dim=1 if discrete else int(env.action_space.shape[0]),
            n_actions=int(env.action_space.n) if discrete else None,
            metadata={
                "drive_version": drive.__version__,
                "scenario": config.scenario.to_dict(),
                "highway_env_config": config.scenario.resolved(),
                "expert": config.expert,
                "expert_settings": expert_settings(config.expert, config.scenario),
                "action_noise": config.action_noise,
                "noise_actions": _noise_actions(config),
                "first_seed": config.seed,
            },
        )
    finally:
        env.close()


def _dataset_identity(config: CollectConfig) -> dict[str, Any]:
    """What a resumed collection must share with the dataset it adds to (the simulation core aside)."""
    scenario = {k: v for k, v in config.scenario.to_dict().items() if k != "sim"}
    return {
        "scenario": scenario,
        "expert": config.expert,
        "expert_settings": expert_settings(config.expert, config.scenario),
        "action_noise": config.action_noise,
        "noise_actions": _noise_actions(config),
    }


def _noise_actions(config: CollectConfig) -> list[str] | None:
    """The meta-actions discrete noise draws from, as the dataset records them (None: all, or no such noise)."""
    return None if config.noise_actions is None else list(config.noise_actions)


def _recorded_identity(config: CollectConfig) -> Any:
    """The identity a dataset's metadata records, for `open_run`."""

    def read(path: Path) -> dict[str, Any] | None:
        if not (path / "meta" / "info.json").exists() and not (path / DRIVE_META).exists():
            return None  # files, but no dataset: open_run names them
        meta = read_metadata(path)
        current = _dataset_identity(config)
        # As JSON holds it (lists, not tuples), like the identity it is compared with.
        scenario = json.loads(
            json.dumps(
                {k: v for k, v in ScenarioConfig.from_dict(meta["scenario"]).to_dict().items() if k != "sim"}
            )
        )
        # Datasets recorded before the settings or the noise were kept have neither: they resume as before.
        return {
            "scenario": scenario,
            "expert": meta["expert"],
            "expert_settings": meta.get("expert_settings", current["expert_settings"]),
            "action_noise": meta.get("action_noise", 0.0),
            "noise_actions": meta.get("noise_actions"),
        }

    return read


def _prepare_output(config: CollectConfig) -> tuple[Run, list[int]]:
    """Open (and lock) the dataset folder; returns the run and the seeds still to record."""
    out = Path(config.out)
    run = open_run(
        out,
        "dataset",
        _dataset_identity(config),
        overwrite=config.overwrite,
        resume=config.resume,
        saved_identity=_recorded_identity(config),
        before=recover,  # a commit that a killed writer left is finished or discarded first
        marker=DRIVE_META,
        what="a dataset",
        error=DatasetError,
    )
    wanted = scenario_seeds("train", config.seed, config.n_episodes)
    if not run.resumed:
        return run, wanted
    done = set(read_metadata(out)["seeds"])
    return run, [s for s in wanted if s not in done]


class DisturbedExpert(LabellingPolicy):
    """Executes the expert's action disturbed by noise, and reports the expert's own as each step's label.
    The expert drove every step, disturbed: no learner acted, and the episode is a plain demonstration."""

    def __init__(
        self, expert: Any, noise: float, choices: tuple[int, ...] | None, rng: np.random.Generator
    ) -> None:
        super().__init__(expert, round_number=0)
        self.noise, self.choices, self.rng = noise, choices, rng

    def choose(self, obs: Any, label: Any) -> tuple[Any, bool]:
        label = np.asarray(label)
        if self.choices is not None:  # discrete: one of `choices` at random with probability `noise`
            action = (
                self.choices[self.rng.integers(len(self.choices))]
                if self.rng.random() < self.noise
                else label
            )
            return np.asarray(action, dtype=np.int64), False
        return np.clip(label + self.rng.normal(0.0, self.noise, size=label.shape), -1.0, 1.0).astype(
            np.float32
        ), False


@dataclass(frozen=True)
class DisturbedExpertSource:
    """Picklable recipe for one episode of a disturbed expert, with noise tied to the episode seed."""

    expert: str
    noise: float
    noise_actions: tuple[str, ...] | None = None

    def build(self, scenario: ScenarioConfig, env: Any, seed: int) -> DisturbedExpert:
        choices = None
        if scenario.action == "discrete":
            names = self.noise_actions or META_ACTIONS
            choices = tuple(META_ACTIONS.index(name) for name in names)
        expert = ExpertSource(self.expert).build(scenario, env, seed)
        return DisturbedExpert(expert, self.noise, choices, np.random.default_rng([seed, 0xDA27]))


def collect(config: CollectConfig) -> CollectResult:
    """Record `config.expert` on `config.scenario` into the LeRobot dataset at `config.out`."""
    run, seeds = _prepare_output(config)
    spec = _dataset_spec(config)
    task = f"drive {config.scenario.name}: {config.expert} expert"
    disturbed = config.action_noise > 0
    if disturbed:
        task += f", actions disturbed (noise {config.action_noise:g})"
    source = (
        DisturbedExpertSource(config.expert, config.action_noise, config.noise_actions)
        if disturbed
        else ExpertSource(config.expert)
    )
    start = time.perf_counter()
    pending: list[Episode] = []
    frames = 0
    bar = Progress(
        total=len(seeds),
        unit="ep",
        desc=f"collect {config.expert}",
        disable=not config.progress,
        tell_at=EPISODES_TELL_AT,
    )
    for episode in run_episodes(
        config.scenario,
        source,
        seeds,
        n_workers=config.n_workers,
        num_envs=config.n_envs,
        record_frames=False,
        backend=config.backend,
        ray_address=config.ray_address,
    ):
        pending.append(labelled(episode, config.scenario.action == "discrete") if disturbed else episode)
        frames += len(episode)
        elapsed = max(time.perf_counter() - start, 1e-9)
        bar.set_postfix_str(f"{frames / elapsed:.0f} frames/s")
        bar.update(1)
        if len(pending) >= config.commit_every:
            write_episodes(config.out, spec, pending, task)
            pending = []
    write_episodes(config.out, spec, pending, task)
    bar.close()
    seconds = time.perf_counter() - start
    n_total = len(read_metadata(config.out)["seeds"]) if Path(config.out).exists() else 0
    run.release()
    logger.info("recorded %d episodes (%d frames) in %.1f s into %s", len(seeds), frames, seconds, config.out)
    return CollectResult(Path(config.out), len(seeds), n_total, frames, seconds)
