"""`drive collect`: record an expert's demonstrations as a LeRobot dataset, crash-safe and resumable.

With `action_noise`, the executed actions are disturbed and the expert's own actions recorded as labels
(DART, Laskey et al. 2017): the demonstrations then show how the expert recovers from the small drifts a
cloned policy makes, without querying the expert on the learner's states as DAgger does.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

import drive
from drive.dataset import DatasetError, DatasetSpec, read_metadata, recover, write_episodes
from drive.envs import ScenarioConfig, make_env
from drive.experts import check_expert_fits, expert_settings
from drive.rollout import Backend, Episode, ExpertSource, labelled, run_episodes
from drive.seeding import scenario_seeds

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CollectConfig:
    """Which expert drives which scenario, how many episodes, and where the dataset goes."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    expert: str = "rule"
    """Who drives: rule, pursuit, planner, vi, idle or random."""
    n_episodes: int = 200
    """Episodes in the finished dataset (with --resume: the total, counting those already recorded)."""
    seed: int = 0
    """First training seed; episode i uses training seed `seed + i`."""
    action_noise: float = 0.0
    """Disturb the executed actions (DART), recording the expert's as labels: the std of Gaussian noise on
    continuous actions in [-1, 1], or the probability of a random meta-action on discrete ones (0: off)."""
    out: Path = Path("datasets/highway-fast-rule")
    """Dataset directory (a LeRobot v3 dataset)."""
    n_workers: int = 1
    """Worker processes running episodes; the dataset is the same for any count."""
    backend: Backend = "local"
    """Where episodes run: local (worker processes here) or ray (Ray tasks, local or on a cluster)."""
    ray_address: str | None = None
    """Ray cluster to join with --backend ray (e.g. auto or ray://HEAD:10001); unset starts a local Ray."""
    resume: bool = False
    """Add the missing episodes to an existing dataset, skipping seeds already recorded."""
    overwrite: bool = False
    """Delete an existing dataset at `out` first."""
    commit_every: int = 25
    """Episodes per crash-safe commit: a killed run loses at most the episodes since the last one."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        check_expert_fits(self.expert, self.scenario)
        for name in ("n_episodes", "n_workers", "commit_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.replace('n_', '')} is {getattr(self, name)}: use at least 1")
        if self.seed < 0:
            raise ValueError(f"seed is {self.seed}: use a seed >= 0")
        if not 0.0 <= self.action_noise <= (1.0 if self.scenario.action == "discrete" else 0.5):
            limit = "a probability in [0, 1]" if self.scenario.action == "discrete" else "a std in [0, 0.5]"
            raise ValueError(f"action noise is {self.action_noise}: use {limit} (0: off)")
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
    env = make_env(config.scenario)
    try:
        obs_shape = tuple(env.observation_space.shape)
        discrete = config.scenario.action == "discrete"
        return DatasetSpec(
            fps=int(config.scenario.resolved()["policy_frequency"]),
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
                "first_seed": config.seed,
            },
        )
    finally:
        env.close()


def _prepare_output(config: CollectConfig) -> list[int]:
    """Check the output directory and return the seeds still to record."""
    out = Path(config.out)
    recover(out)
    wanted = scenario_seeds("train", config.seed, config.n_episodes)
    if out.exists() and any(out.iterdir()):
        if config.overwrite:
            shutil.rmtree(out)
            return wanted
        if not config.resume:
            raise DatasetError(f"{out} already holds a dataset: pass --resume to add to it or --overwrite to replace it")
        meta = read_metadata(out)
        settings = expert_settings(config.expert, config.scenario)
        # Datasets recorded before the settings or the noise were kept have neither: they resume as before.
        if (ScenarioConfig.from_dict(meta["scenario"]) != config.scenario or meta["expert"] != config.expert
                or meta.get("expert_settings", settings) != settings
                or meta.get("action_noise", 0.0) != config.action_noise):
            raise DatasetError(
                f"{out} was recorded with expert {meta['expert']!r} on {meta['scenario']['name']!r} with other "
                "settings: resume with the same options, or use --overwrite or another --out"
            )
        done = set(meta["seeds"])
        return [s for s in wanted if s not in done]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.parent / f".{out.name}.probe"
        probe.touch()
        probe.unlink()
    except OSError as error:
        raise DatasetError(f"cannot write to {out.parent} ({error.strerror}): choose another --out") from error
    if out.exists():
        out.rmdir()  # an empty directory: the dataset is created fresh
    return wanted


class DisturbedExpert:
    """Executes the expert's action disturbed by noise, and reports the expert's own as each step's label."""

    def __init__(self, expert: Any, noise: float, n_actions: int | None, rng: np.random.Generator) -> None:
        self.expert, self.noise, self.n_actions, self.rng = expert, noise, n_actions, rng
        self.labels: list[np.ndarray] = []
        self._expert_state = None

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True) -> tuple[Any, Any]:
        label, self._expert_state = self.expert.predict(obs, state=self._expert_state, deterministic=True)
        label = np.asarray(label)
        self.labels.append(label.copy())
        if self.n_actions is not None:  # discrete: a random meta-action with probability `noise`
            action = self.rng.integers(self.n_actions) if self.rng.random() < self.noise else label
            return np.asarray(action, dtype=np.int64), state
        action = np.clip(label + self.rng.normal(0.0, self.noise, size=label.shape), -1.0, 1.0)
        return action.astype(np.float32), state

    def episode_extras(self) -> dict[str, Any]:
        # The expert drove every step, disturbed: no learner acted, and the episode is a plain demonstration.
        return {"labels": np.asarray(self.labels), "learner_acted": np.zeros(len(self.labels), dtype=bool), "round": 0}


@dataclass(frozen=True)
class DisturbedExpertSource:
    """Picklable recipe for one episode of a disturbed expert, with noise tied to the episode seed."""

    expert: str
    noise: float

    def build(self, scenario: ScenarioConfig, env: Any, seed: int) -> DisturbedExpert:
        n_actions = int(env.action_space.n) if scenario.action == "discrete" else None
        expert = ExpertSource(self.expert).build(scenario, env, seed)
        return DisturbedExpert(expert, self.noise, n_actions, np.random.default_rng([seed, 0xDA27]))


def collect(config: CollectConfig) -> CollectResult:
    """Record `config.expert` on `config.scenario` into the LeRobot dataset at `config.out`."""
    seeds = _prepare_output(config)
    spec = _dataset_spec(config)
    task = f"drive {config.scenario.name}: {config.expert} expert"
    disturbed = config.action_noise > 0
    if disturbed:
        task += f", actions disturbed (noise {config.action_noise:g})"
    source = DisturbedExpertSource(config.expert, config.action_noise) if disturbed else ExpertSource(config.expert)
    start = time.perf_counter()
    pending: list[Episode] = []
    frames = 0
    bar = tqdm(total=len(seeds), unit="ep", desc=f"collect {config.expert}", disable=not config.progress)
    for episode in run_episodes(config.scenario, source, seeds, n_workers=config.n_workers, record_frames=False,
                                backend=config.backend, ray_address=config.ray_address):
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
    logger.info("recorded %d episodes (%d frames) in %.1f s into %s", len(seeds), frames, seconds, config.out)
    return CollectResult(Path(config.out), len(seeds), n_total, frames, seconds)
