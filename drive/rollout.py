"""The one episode loop, batched rollouts, and the engine that runs whole episodes in worker processes.

`run_episode` drives any SB3-style predictor (expert or learned policy) through one seeded episode and
returns a validated `Episode`. On the batched core, `run_episodes` steps many episodes in lockstep (the same
loop, one per env, and one policy forward pass per step for all); elsewhere one at a time. It runs many seeds
on N processes, whole episodes per task (no per-step messaging), and yields them in seed order, so results
do not depend on the worker or env count.
"""

from __future__ import annotations

import ctypes
import logging
import math
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, Protocol, TypedDict

import gymnasium as gym
import numpy as np

from drive.envs import ScenarioConfig, make_env
from drive.sim.frames import ego_state, frame_recorder, step_periods

logger = logging.getLogger(__name__)

Backend = Literal["local", "ray"]
Summarize = Callable[["Episode"], dict[str, Any]]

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
        summary: what `run_episodes`' `summarize` made of the episode, in the process that ran it.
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
    summary: dict[str, Any] = field(default_factory=dict)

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


class _EpisodeRun:
    """One episode while it is driven: who acts at each step (the policy, or a supervisor's fallback) and
    what is recorded. Start it right after the env's reset; call `act` before each step and `record` after
    it, then `episode`. `run_episode` drives one env with it; a batched rollout drives one per env."""

    def __init__(
        self,
        env: Any,
        policy: Any,
        seed: int,
        *,
        deterministic: bool,
        record_frames: bool,
        supervisor: Supervisor | None,
        render: bool,
    ) -> None:
        self.env, self.policy, self.seed = env, policy, seed
        self.deterministic, self.record_frames, self.supervisor = deterministic, record_frames, supervisor
        self.recorder = frame_recorder(env, render)
        if record_frames or supervisor is not None or render:
            self.recorder.start(env)
        self.observations: list[Any] = []
        self.actions: list[Any] = []
        self.rewards: list[float] = []
        self.terminated: list[bool] = []
        self.truncated: list[bool] = []
        self.fallback_acted: list[bool] = []
        self.ego: dict[str, list] = {name: [] for name in EGO_SIGNALS}
        self.state, self.episode_start = None, np.ones((1,), dtype=bool)
        self.fallback_state = None
        self.hand_back_s, self.checked_frames = -math.inf, 0
        self.policy_dt_s, self.frame_dt_s = step_periods(env)
        self.use_fallback = False

    def act(self, obs: Any) -> Any:
        """The action for observation `obs` of the current step; records the ego's state before it."""
        supervisor = self.supervisor
        t_s = len(self.actions) * self.policy_dt_s
        if supervisor is not None and t_s >= self.hand_back_s:
            frames = self.recorder.arrays()
            if supervisor.triggered(frames, self.recorder.dt_s, self.checked_frames):
                self.hand_back_s = t_s + supervisor.hold_s
            self.checked_frames = len(frames["t_s"])
        self.use_fallback = t_s < self.hand_back_s
        if self.use_fallback:
            assert supervisor is not None
            action, self.fallback_state = supervisor.fallback.predict(
                obs, state=self.fallback_state, deterministic=True
            )
        else:
            action, self.state = self.policy.predict(
                obs, state=self.state, episode_start=self.episode_start, deterministic=self.deterministic
            )
            self.episode_start = np.zeros((1,), dtype=bool)
        for name, value in ego_state(self.env).items():
            self.ego[name].append(value)
        return action

    def record(
        self, obs: Any, action: Any, reward: float, terminated: bool, truncated: bool, info: dict
    ) -> None:
        """What the step that `act` chose for `obs` returned."""
        self.observations.append(obs)
        self.actions.append(action)
        self.rewards.append(float(reward))
        self.terminated.append(terminated)
        self.truncated.append(truncated)
        self.fallback_acted.append(self.use_fallback)
        self.ego["crashed"].append(bool(info["crashed"]))

    def episode(self) -> Episode:
        env = self.env
        discrete = isinstance(env.action_space, gym.spaces.Discrete)
        n = len(self.actions)
        return Episode(
            seed=self.seed,
            observations=np.asarray(self.observations, dtype=env.observation_space.dtype),
            actions=np.asarray(self.actions, dtype=np.int64 if discrete else np.float32).reshape(
                (n,) if discrete else (n, -1)
            ),
            rewards=np.asarray(self.rewards, dtype=np.float32),
            terminated=np.asarray(self.terminated, dtype=bool),
            truncated=np.asarray(self.truncated, dtype=bool),
            ego={
                name: np.asarray(
                    values,
                    dtype=bool
                    if name in ("crashed", "on_road")
                    else np.int64
                    if name == "lane"
                    else np.float64,
                )
                for name, values in self.ego.items()
            },
            fallback_acted=np.asarray(self.fallback_acted, dtype=bool),
            frames=self.recorder.arrays() if self.record_frames else {},
            frame_dt_s=self.frame_dt_s,
            extras=self.policy.episode_extras() if hasattr(self.policy, "episode_extras") else {},
            images=tuple(self.recorder.images),
        )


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
    run = _EpisodeRun(
        env,
        policy,
        seed,
        deterministic=deterministic,
        record_frames=record_frames,
        supervisor=supervisor,
        render=render,
    )
    done = False
    while not done:
        action = run.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        run.record(obs, action, float(reward), terminated, truncated, info)
        obs, done = next_obs, terminated or truncated
    return run.episode()


class Lockstep:
    """What the envs of one batched rollout share: each saved policy's forward pass, once per step for all
    of them. A policy built for one of its envs (`PolicySource.build`) answers through `predictor`."""

    def __init__(self, num_envs: int) -> None:
        self._rows: list[Any] = [None] * num_envs
        self._actions: dict[int, dict[int, np.ndarray]] = {}

    def begin_step(self, rows: list[Any]) -> None:
        """This step's observation of each env (None where no episode runs)."""
        self._rows, self._actions = rows, {}

    def predictor(self, model: Any, env: Any, predict_rows: Callable) -> LockstepPredictor:
        """`model` driving `env` (one of the rollout's `EnvView`s); `predict_rows(model, observations)` gives
        the actions of a batch of observations."""
        return LockstepPredictor(self, model, env.e, predict_rows)

    def action(self, model: Any, e: int, observation: Any, predict_rows: Callable) -> np.ndarray:
        if self._rows[e] is not observation:
            raise ValueError("in a batched rollout a policy acts on its env's observation of the step only")
        actions = self._actions.get(id(model))
        if actions is None:
            active = [i for i, row in enumerate(self._rows) if row is not None]
            rows = predict_rows(model, np.stack([self._rows[i] for i in active]))
            actions = self._actions[id(model)] = dict(zip(active, rows, strict=True))
        return actions[e]


class LockstepPredictor:
    """A saved policy driving env `e` of a batched rollout: SB3's `predict`, answered from the step's one
    forward pass over every env (deterministic actions; drive evaluates and labels with those)."""

    def __init__(self, lockstep: Lockstep, model: Any, e: int, predict_rows: Callable) -> None:
        self.lockstep, self.model, self.e, self.predict_rows = lockstep, model, e, predict_rows

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        if not deterministic:
            raise ValueError("a batched rollout drives saved policies deterministically")
        return self.lockstep.action(self.model, self.e, observation, self.predict_rows), state


def _run_lockstep(
    scenario: ScenarioConfig, tasks: Sequence[tuple[Any, Any, bool, int]], num_envs: int
) -> Iterator[Episode]:
    """Run `tasks` on a batched core of `num_envs` envs in lockstep, each env taking the next task when its
    episode ends; yield the episodes in task order. Each episode is the one `run_episode` records on an
    exact core: it depends on its seed alone, not on the envs beside it."""
    from drive.envs import make_batch_core
    from drive.sim.batch.env import EnvView, straight_road

    num_envs = max(1, min(num_envs, len(tasks)))
    core = make_batch_core(scenario, num_envs)
    config, network, lockstep = scenario.resolved(), straight_road(core.lanes), Lockstep(num_envs)
    views = [EnvView(core, e, config, network) for e in range(num_envs)]
    for view in views:
        view.lockstep = lockstep
    runs: list[_EpisodeRun | None] = [None] * num_envs
    task_of = [-1] * num_envs
    rows: list[Any] = [None] * num_envs
    done: dict[int, Episode] = {}
    next_task = next_out = 0
    while next_out < len(tasks):
        free = [e for e in range(num_envs) if runs[e] is None][: len(tasks) - next_task]
        if free:
            mask = np.zeros(num_envs, dtype=bool)
            mask[free] = True
            seeds: list[int | None] = [None] * num_envs
            for e in free:
                task_of[e], seeds[e] = next_task, tasks[next_task][3]
                next_task += 1
            observations = core.reset(mask, seeds)
            for e in free:
                source, supervisor, record_frames, seed = tasks[task_of[e]]
                view = views[e]
                view.begin()
                rows[e] = observations[e]
                runs[e] = _EpisodeRun(
                    view,
                    source.build(scenario, view, seed),
                    seed,
                    deterministic=True,
                    record_frames=record_frames,
                    supervisor=supervisor.build(scenario, view, seed) if supervisor is not None else None,
                    render=False,
                )
        active = np.array([run is not None for run in runs])
        lockstep.begin_step(rows)
        chosen: list[Any] = [None] * num_envs
        for e, run in enumerate(runs):
            if run is not None:
                chosen[e] = run.act(rows[e])
        if core.continuous:
            actions: Any = [np.zeros(2) if a is None else np.asarray(a) for a in chosen]
        else:
            actions = np.array([0 if a is None else int(a) for a in chosen], dtype=np.int64)
        result = core.step(actions, active, trace=any(view.wants_trace for view in views))
        for e, run in enumerate(runs):
            if run is None:
                continue
            views[e].after_step()
            terminated, truncated = bool(result.terminated[e]), bool(result.truncated[e])
            info = core.ego_info(e, chosen[e], result.reward_terms[e])
            run.record(rows[e], chosen[e], float(result.rewards[e]), terminated, truncated, info)
            rows[e] = result.observations[e]
            if terminated or truncated:
                done[task_of[e]] = run.episode()
                runs[e], rows[e] = None, None
        while next_out in done:
            yield done.pop(next_out)
            next_out += 1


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


LOCKSTEP_ENVS = 64
"""Envs a batched rollout steps at once by default: past a few dozen, the per-step cost of Python is
spread thin and the policy's forward pass is a few blocks."""

_worker_env: dict[str, Any] = {}


def _make_env(scenario: ScenarioConfig, render: bool) -> gym.Env:
    return make_env(scenario, render_mode="rgb_array" if render else None)


def _lockstep(scenario: ScenarioConfig, render: bool) -> bool:
    """Whether episodes run batched: on the batched core, unless frames are rendered (the exact core
    renders; its episodes are the same)."""
    return scenario.sim == "batch" and not render


def _renderable(scenario: ScenarioConfig, render: bool) -> ScenarioConfig:
    return scenario.replace(sim="fast") if render and scenario.sim == "batch" else scenario


def _init_worker(scenario: ScenarioConfig, render: bool, num_envs: int, summarize: Summarize | None) -> None:
    # One thread per worker: N workers on N cores, and no oversubscription when a worker runs torch.
    os.environ["OMP_NUM_THREADS"] = "1"
    import drive  # noqa: F401  (registers the gymnasium ids in a spawned process)

    _worker_env["scenario"] = scenario
    _worker_env["num_envs"] = num_envs
    _worker_env["summarize"] = summarize
    if not _lockstep(scenario, render):
        _worker_env["env"] = _make_env(_renderable(scenario, render), render)


def _run_one(env: gym.Env, scenario: ScenarioConfig, task: tuple[Any, Any, bool, int]) -> Episode:
    source, supervisor, record_frames, seed = task
    episode = run_episode(
        env,
        source.build(scenario, env, seed),
        seed,
        record_frames=record_frames,
        supervisor=supervisor.build(scenario, env, seed) if supervisor is not None else None,
        render=env.render_mode is not None,
    )
    _release_freed_memory()
    return episode


try:
    _LIBC: Any = ctypes.CDLL(None)  # the C library this process runs on
except (OSError, TypeError):  # no C library to open by name (a static build, Windows): nothing to trim
    _LIBC = None


def _release_freed_memory() -> None:
    """Hand the heap pages freed during an episode back to the system, where the C library is glibc.

    A policy's tensors of one decision are megabytes each. Once glibc's adaptive mmap threshold has risen past
    them they come from the heap, which fragments and does not shrink: an image policy's evaluation grew each
    worker to 11-12 GB over 500 episodes. With a trim after each episode a process stays at its first episode's
    size, at the same speed (tools/bench/eval_memory.py, docs/RESULTS.md)."""
    trim = getattr(_LIBC, "malloc_trim", None)
    if trim is not None:
        trim(0)


def _summarized(episode: Episode, summarize: Summarize | None) -> Episode:
    return replace(episode, summary=summarize(episode)) if summarize else episode


def _run_chunk(
    scenario: ScenarioConfig, env: gym.Env | None, num_envs: int, chunk: list, summarize: Summarize | None
) -> list[Episode]:
    episodes = (
        list(_run_lockstep(scenario, chunk, num_envs))
        if env is None
        else [_run_one(env, scenario, task) for task in chunk]
    )
    return [_summarized(episode, summarize) for episode in episodes]


def _run_in_worker(chunk: list) -> list[Episode]:
    w = _worker_env
    return _run_chunk(w["scenario"], w.get("env"), w["num_envs"], chunk, w["summarize"])


class _RayWorker:
    """One Ray actor: an environment (or a batch of them) kept across tasks, like a local worker process."""

    def __init__(
        self, scenario: ScenarioConfig, render: bool, num_envs: int, summarize: Summarize | None
    ) -> None:
        _init_worker(scenario, render, num_envs, summarize)

    def run(self, chunk: list) -> list[Episode]:
        return _run_in_worker(chunk)


def _ray_chunks(
    scenario: ScenarioConfig,
    chunks: list[list],
    n_workers: int,
    address: str | None,
    render: bool,
    num_envs: int,
    summarize: Summarize | None,
) -> Iterator[list[Episode]]:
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
    actors = [
        ray.remote(num_cpus=1)(_RayWorker).remote(scenario, render, num_envs, summarize)
        for _ in range(n_workers)
    ]
    try:
        yield from ActorPool(actors).map(lambda actor, chunk: actor.run.remote(chunk), chunks)  # in order
    finally:
        for actor in actors:
            ray.kill(actor)  # type: ignore[arg-type]  # Ray's stubs miss remote classes


def run_episodes(
    scenario: ScenarioConfig,
    source: Any,
    seeds: Sequence[int],
    *,
    n_workers: int = 1,
    num_envs: int = LOCKSTEP_ENVS,
    record_frames: bool = True,
    supervisor: Any = None,
    on_episode: Callable[[Episode], None] | None = None,
    backend: Backend = "local",
    ray_address: str | None = None,
    render: bool = False,
    summarize: Summarize | None = None,
) -> Iterator[Episode]:
    """Run one episode per seed and yield them in seed order.

    On the batched core (`sim="batch"`) each worker steps `num_envs` episodes in lockstep, with one policy
    forward pass per step for all of them; experts decide per env, in a loop. Elsewhere each worker runs
    one episode at a time. An episode depends on its seed alone: the same seeds give the same episodes
    whatever the worker count, the env count and the backend.

    Args:
        scenario: the scenario every episode uses.
        source: picklable object whose `build(scenario, env, seed)` returns the predictor for one episode.
        seeds: scenario seeds, in the order episodes are yielded.
        n_workers: worker processes; 1 runs in this process.
        num_envs: envs each worker steps in lockstep on the batched core.
        record_frames: keep the per-simulation-frame recording that the metrics read.
        supervisor: picklable object whose `build(scenario, env, seed)` returns a `Supervisor`, or None.
        on_episode: called with each episode as it is yielded (progress bars).
        backend: "local" (processes on this machine) or "ray" (Ray tasks, local or on a cluster).
        ray_address: Ray cluster to join (e.g. "ray://head:10001" or "auto"); None starts a local instance.
        render: keep every simulation frame's image in `Episode.images` (for videos); the batched core
            does not render, so these episodes run on the exact core, which gives the same ones.
        summarize: picklable function of an episode, run where the episode ran (in the workers, beside
            the simulation); its result lands in `Episode.summary`.
    """
    if n_workers < 1 or num_envs < 1:
        raise ValueError(f"{n_workers} workers of {num_envs} envs: use at least 1 of each")
    tasks = [(source, supervisor, record_frames, seed) for seed in seeds]
    lockstep = _lockstep(scenario, render)
    scenario = _renderable(scenario, render)
    # Workers take chunks of consecutive seeds: a batch worth of episodes each, one at a time otherwise.
    size = 2 * num_envs if lockstep else 1
    chunks = [tasks[i : i + size] for i in range(0, len(tasks), size)]
    if backend == "ray":
        results: Iterator[list[Episode]] = _ray_chunks(
            scenario, chunks, n_workers, ray_address, render, num_envs, summarize
        )
    elif n_workers == 1 or len(chunks) <= 1:
        results = _local_chunks(scenario, tasks, lockstep, render, num_envs, summarize)
    else:
        results = _pool_chunks(scenario, chunks, n_workers, render, num_envs, summarize)
    for chunk in results:
        for episode in chunk:
            if on_episode:
                on_episode(episode)
            yield episode


def _local_chunks(
    scenario: ScenarioConfig,
    tasks: list,
    lockstep: bool,
    render: bool,
    num_envs: int,
    summarize: Summarize | None,
) -> Iterator[list[Episode]]:
    if lockstep:
        for episode in _run_lockstep(scenario, tasks, num_envs):
            yield [_summarized(episode, summarize)]
        return
    env = _make_env(scenario, render)
    try:
        for task in tasks:
            yield [_summarized(_run_one(env, scenario, task), summarize)]
    finally:
        env.close()


def _pool_chunks(
    scenario: ScenarioConfig,
    chunks: list[list],
    n_workers: int,
    render: bool,
    num_envs: int,
    summarize: Summarize | None,
) -> Iterator[list[Episode]]:
    context = mp.get_context("spawn")  # no inherited torch/threads state; identical in every worker
    initargs = (scenario, render, num_envs, summarize)
    with context.Pool(n_workers, initializer=_init_worker, initargs=initargs) as pool:
        yield from pool.imap(_run_in_worker, chunks, chunksize=1)
