"""The one episode loop, and the engine that runs whole episodes in worker processes.

`run_episode` drives any SB3-style predictor (expert or learned policy) through one seeded episode and
returns a validated `Episode`. `run_episodes` runs many seeds on N processes, one whole episode per task
(no per-step messaging), and yields them in seed order, so results do not depend on the worker count.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal, Protocol, TypedDict

import gymnasium as gym
import numpy as np

from drive.envs import ScenarioConfig, make_env
from drive.sim.frames import FrameRecorder, ego_state, step_periods

logger = logging.getLogger(__name__)

Backend = Literal["local", "ray"]

# Ego signals recorded at every policy step, with their units.
EGO_SIGNALS: dict[str, str] = {
    "speed_mps": "m/s",
    "accel_mps2": "m/s^2",
    "heading_rad": "rad",
    "x_m": "m",
    "y_m": "m",
    "lane": "lane index, 0 = leftmost",
    "on_road": "bool, every corner of the ego on some lane (drive.sim.frames.on_road)",
    "crashed": "bool, after the step",
}


class StepExtras(TypedDict, total=False):
    """What a predictor reports of its episode through `episode_extras()` (`LabellingPolicy`), and what a
    labelled episode keeps for its dataset (`labelled`). Arrays have one row per policy step."""

    labels: np.ndarray
    """(T,) int64 or (T, A) float32: the expert's action at each step, whoever acted."""
    learner_acted: np.ndarray
    """(T,) bool: the learner's action was executed, not the expert's (always False for a demonstration)."""
    round: int
    """DAgger round that recorded the episode; 0 for demonstrations."""
    executed_action: np.ndarray
    """(T,) or (T, A): the action executed, where the episode's actions hold the labels."""


@dataclass(frozen=True)
class Episode:
    """One recorded episode: equal-length arrays, one row per policy step.

    Attributes:
        seed: the scenario seed passed to `reset`.
        observations: (T, *obs_shape) observation before each action (float32, or uint8 for images).
        actions: (T,) int64 meta-actions or (T, 2) float32 [accel, steer] in [-1, 1].
        rewards: (T,) float32 reward after each action.
        terminated, truncated: (T,) bool flags after each action (only the last row can be True).
        ego: name -> (T,) array of the ego's signals (see EGO_SIGNALS); the state seen by the action,
            except `crashed`, which is after it.
        fallback_acted: (T,) bool, True where a supervisor's fallback driver acted instead of the policy.
        frames: name -> array with one row per simulation frame (see `drive.sim.frames`); empty when the
            episode was run without frame recording.
        frame_dt_s: seconds between recorded frames.
        images: (H, W, 3) uint8 rendered image of every simulation frame, when the episode was rendered.
        extras: per-step arrays a predictor reported through `episode_extras()` (DAgger's labels), plus scalars.
    """

    seed: int
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    ego: dict[str, np.ndarray]
    fallback_acted: np.ndarray
    frames: dict[str, np.ndarray]
    frame_dt_s: float
    extras: StepExtras = field(default_factory=dict)  # type: ignore[assignment]
    images: tuple[np.ndarray, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.actions)
        if n == 0:
            raise ValueError(f"episode {self.seed} has no steps")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and len(value) != n:
                raise ValueError(f"episode {self.seed}: {f.name} has {len(value)} rows, actions have {n}")
        for name, values in self.ego.items():
            if len(values) != n:
                raise ValueError(
                    f"episode {self.seed}: ego signal {name} has {len(values)} rows, actions have {n}"
                )
        n_frames = {len(values) for values in self.frames.values()}
        if len(n_frames) > 1:
            raise ValueError(f"episode {self.seed}: frame signals have different lengths {sorted(n_frames)}")
        done = self.terminated | self.truncated
        if done[:-1].any():
            raise ValueError(f"episode {self.seed} continues after it ended")

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def crashed(self) -> bool:
        return bool(self.ego["crashed"][-1])

    @property
    def episode_return(self) -> float:
        return float(self.rewards.sum())


class Supervisor(Protocol):
    """Takes over from the policy, as a safety driver does: `fallback` drives for `hold_s` after a trigger."""

    fallback: Any
    hold_s: float

    def triggered(self, frames: dict[str, np.ndarray], dt_s: float, since_frame: int) -> bool:
        """Whether a trigger fired at or after frame `since_frame` of the recording so far."""
        ...


def run_episode(
    env: gym.Env,
    policy: Any,
    seed: int,
    *,
    deterministic: bool = True,
    record_frames: bool = True,
    supervisor: Supervisor | None = None,
    render: bool = False,
) -> Episode:
    """Drive `policy` through the episode that `env.reset(seed=seed)` starts, until it ends.

    With a `supervisor`, its fallback driver acts for `hold_s` seconds after each trigger, then hands back.
    A predictor with an `episode_extras()` method reports per-step arrays that land in `Episode.extras`.
    With `render` (an env made with render_mode="rgb_array"), every simulation frame's image lands in
    `Episode.images`; rendering changes nothing in the simulation.
    """
    obs, _ = env.reset(seed=seed)
    recorder = FrameRecorder(render=render)
    if record_frames or supervisor is not None or render:
        recorder.start(env)
    observations: list[Any] = []
    actions: list[Any] = []
    rewards: list[float] = []
    terminated: list[bool] = []
    truncated: list[bool] = []
    fallback_acted: list[bool] = []
    ego: dict[str, list] = {name: [] for name in EGO_SIGNALS}
    state, episode_start = None, np.ones((1,), dtype=bool)
    fallback_state = None
    hand_back_s, checked_frames = -math.inf, 0
    policy_dt_s, frame_dt_s = step_periods(env)
    done = False
    while not done:
        t_s = len(actions) * policy_dt_s
        if supervisor is not None and t_s >= hand_back_s:
            frames = recorder.arrays()
            if supervisor.triggered(frames, recorder.dt_s, checked_frames):
                hand_back_s = t_s + supervisor.hold_s
            checked_frames = len(frames["t_s"])
        use_fallback = t_s < hand_back_s
        if use_fallback:
            assert supervisor is not None
            action, fallback_state = supervisor.fallback.predict(
                obs, state=fallback_state, deterministic=True
            )
        else:
            action, state = policy.predict(
                obs, state=state, episode_start=episode_start, deterministic=deterministic
            )
            episode_start = np.zeros((1,), dtype=bool)
        for name, value in ego_state(env).items():
            ego[name].append(value)
        next_obs, reward, term, trunc, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terminated.append(term)
        truncated.append(trunc)
        fallback_acted.append(use_fallback)
        ego["crashed"].append(bool(info["crashed"]))
        obs, done = next_obs, term or trunc
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    return Episode(
        seed=seed,
        observations=np.asarray(observations, dtype=env.observation_space.dtype),
        actions=np.asarray(actions, dtype=np.int64 if discrete else np.float32).reshape(
            (len(actions),) if discrete else (len(actions), -1)
        ),
        rewards=np.asarray(rewards, dtype=np.float32),
        terminated=np.asarray(terminated, dtype=bool),
        truncated=np.asarray(truncated, dtype=bool),
        ego={
            name: np.asarray(
                values,
                dtype=bool if name in ("crashed", "on_road") else np.int64 if name == "lane" else np.float64,
            )
            for name, values in ego.items()
        },
        fallback_acted=np.asarray(fallback_acted, dtype=bool),
        frames=recorder.arrays() if record_frames else {},
        frame_dt_s=frame_dt_s,
        extras=policy.episode_extras() if hasattr(policy, "episode_extras") else {},
        images=tuple(recorder.images),
    )


class LabellingPolicy:
    """Asks the expert for its label at every step and executes what `choose` makes of it: the wrapper behind
    DAgger's beta-mixture and DART's disturbed demonstrations. It reports `labels`, `learner_acted` and
    `round` through `episode_extras()`, which `labelled` turns into a dataset's episode."""

    def __init__(self, expert: Any, round_number: int) -> None:
        self.expert, self.round = expert, round_number
        self.labels: list[np.ndarray] = []
        self.learner_acted: list[bool] = []
        self._expert_state = None

    def choose(self, obs: Any, label: Any) -> tuple[Any, bool]:
        """The action to execute given the expert's label, and whether it is the learner's."""
        raise NotImplementedError

    def predict(
        self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        label, self._expert_state = self.expert.predict(obs, state=self._expert_state, deterministic=True)
        self.labels.append(np.asarray(label).copy())
        action, learner_acts = self.choose(obs, label)
        self.learner_acted.append(learner_acts)
        return action, state

    def episode_extras(self) -> StepExtras:
        return {
            "labels": np.asarray(self.labels),
            "learner_acted": np.asarray(self.learner_acted, dtype=bool),
            "round": self.round,
        }


def labelled(episode: Episode, discrete: bool) -> Episode:
    """The episode as a dataset wants it: the expert's labels as actions, what was executed kept beside them.

    For episodes whose predictor was a `LabellingPolicy` (DAgger's mixture, collection with disturbed actions)."""
    extras = episode.extras
    labels = (
        extras["labels"].reshape(len(episode)) if discrete else extras["labels"].reshape(len(episode), -1)
    )
    return Episode(
        seed=episode.seed,
        observations=episode.observations,
        actions=labels.astype(np.int64 if discrete else np.float32),
        rewards=episode.rewards,
        terminated=episode.terminated,
        truncated=episode.truncated,
        ego=episode.ego,
        fallback_acted=episode.fallback_acted,
        frames={},
        frame_dt_s=episode.frame_dt_s,
        extras={
            "executed_action": episode.actions,
            "learner_acted": extras["learner_acted"],
            "round": extras["round"],
        },
    )


@dataclass(frozen=True)
class ExpertSource:
    """Picklable description of who drives: a scripted expert or reference policy by name."""

    name: str

    def build(self, scenario: ScenarioConfig, env: gym.Env, seed: int) -> Any:
        from drive.experts import make_expert

        # The random policy draws from a generator tied to the episode seed, so the same seed gives
        # the same actions whichever worker runs it.
        return make_expert(self.name, scenario, env, rng=np.random.default_rng([seed, 0x5EED]))


_worker_env: dict[str, Any] = {}


def _make_env(scenario: ScenarioConfig, render: bool) -> gym.Env:
    return make_env(scenario, render_mode="rgb_array" if render else None)


def _init_worker(scenario: ScenarioConfig, render: bool) -> None:
    # One thread per worker: N workers on N cores, and no oversubscription when a worker runs torch.
    os.environ["OMP_NUM_THREADS"] = "1"
    import drive  # noqa: F401  (registers the gymnasium ids in a spawned process)

    _worker_env["scenario"] = scenario
    _worker_env["env"] = _make_env(scenario, render)


def _run_one(env: gym.Env, scenario: ScenarioConfig, task: tuple[Any, Any, bool, int]) -> Episode:
    source, supervisor, record_frames, seed = task
    return run_episode(
        env,
        source.build(scenario, env, seed),
        seed,
        record_frames=record_frames,
        supervisor=supervisor.build(scenario, env, seed) if supervisor is not None else None,
        render=env.render_mode is not None,
    )


def _run_in_worker(task: tuple[Any, Any, bool, int]) -> Episode:
    return _run_one(_worker_env["env"], _worker_env["scenario"], task)


class _RayWorker:
    """One Ray actor: an environment kept across episodes, like a local worker process."""

    def __init__(self, scenario: ScenarioConfig, render: bool) -> None:
        _init_worker(scenario, render)

    def run(self, task: tuple[Any, Any, bool, int]) -> Episode:
        return _run_in_worker(task)


def _ray_episodes(
    scenario: ScenarioConfig, tasks: list, n_workers: int, address: str | None, render: bool
) -> Iterator[Episode]:
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise ValueError(
            "the Ray backend needs Ray: pip install 'drive[ray]' (or use --backend local)"
        ) from None
    if not ray.is_initialized():
        # A cluster address joins it; without one, Ray starts a local instance with one CPU per worker.
        ray.init(
            address=address,
            num_cpus=None if address else n_workers,
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.WARNING,
        )
    actors = [ray.remote(num_cpus=1)(_RayWorker).remote(scenario, render) for _ in range(n_workers)]
    try:
        yield from ActorPool(actors).map(lambda actor, task: actor.run.remote(task), tasks)  # in task order
    finally:
        for actor in actors:
            ray.kill(actor)  # type: ignore[arg-type]  # Ray's stubs miss remote classes


def run_episodes(
    scenario: ScenarioConfig,
    source: Any,
    seeds: Sequence[int],
    *,
    n_workers: int = 1,
    record_frames: bool = True,
    supervisor: Any = None,
    on_episode: Callable[[Episode], None] | None = None,
    backend: Backend = "local",
    ray_address: str | None = None,
    render: bool = False,
) -> Iterator[Episode]:
    """Run one episode per seed and yield them in seed order.

    Args:
        scenario: the scenario every episode uses.
        source: picklable object whose `build(scenario, env, seed)` returns the predictor for one episode.
        seeds: scenario seeds, in the order episodes are yielded.
        n_workers: worker processes; 1 runs in this process.
        record_frames: keep the per-simulation-frame recording that the metrics read.
        supervisor: picklable object whose `build(scenario, env, seed)` returns a `Supervisor`, or None.
        on_episode: called with each episode as it is yielded (progress bars).
        backend: "local" (processes on this machine) or "ray" (Ray tasks, local or on a cluster).
        ray_address: Ray cluster to join (e.g. "ray://head:10001" or "auto"); None starts a local instance.
        render: keep every simulation frame's image in `Episode.images` (for videos).
    """
    if n_workers < 1:
        raise ValueError(f"n_workers is {n_workers}: use at least 1")
    tasks = [(source, supervisor, record_frames, seed) for seed in seeds]
    if backend == "ray":
        for episode in _ray_episodes(scenario, tasks, n_workers, ray_address, render):
            if on_episode:
                on_episode(episode)
            yield episode
        return
    if n_workers == 1 or len(seeds) <= 1:
        env = _make_env(scenario, render)
        try:
            for task in tasks:
                episode = _run_one(env, scenario, task)
                if on_episode:
                    on_episode(episode)
                yield episode
        finally:
            env.close()
        return
    context = mp.get_context("spawn")  # no inherited torch/threads state; identical in every worker
    with context.Pool(n_workers, initializer=_init_worker, initargs=(scenario, render)) as pool:
        for episode in pool.imap(_run_in_worker, tasks, chunksize=1):
            if on_episode:
                on_episode(episode)
            yield episode
