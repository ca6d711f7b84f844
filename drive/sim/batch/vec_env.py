"""The batched core behind SB3's `VecEnv` interface, so `PPO("MlpPolicy", venv)` trains on it directly.

SB3's conventions: an env whose episode ends is reset in the same step; the last observation of the
ended episode is `infos[i]["terminal_observation"]` and `infos[i]["TimeLimit.truncated"]` says it was
cut by the time limit. `seed(s)` seeds env i with s + i at the next `reset()`, as DummyVecEnv does.

With a `CrashReplay`, an env whose episode crashed may start its next episodes on the same traffic again.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from drive.sim.batch.core import BatchCore


class CrashReplay:
    """Which traffic the next training episodes drive: a share of them replay an episode that crashed.

    Crashes are what RL fine-tuning must learn from, and on the training traffic they come about once in
    2,000 decisions. Replaying the traffic of the episodes that crashed, as prioritised level replay (Jiang et
    al. 2021) replays the levels with the most to learn, puts the learner back where it failed. Each crash is
    replayed at most `REPLAYS_PER_CRASH` times, so traffic where no action escapes cannot fill the runs; a
    replay that crashes again is not queued again. The other episodes are each env's fresh ones, the episodes
    it would drive without replays.

    With `rewind` > 0 a replay starts `rewind` decisions before the crash (at the episode's start if it had
    fewer), in the state the crashed episode was in there, as restarting from states along a trajectory
    (Salimans and Chen 2018) puts the learner at the decisions that matter, where a replay from the spawn
    spends most of its episode getting there, or drives elsewhere. Which decisions those are depends on the
    learner: docs/RESULTS.md ("Where the learners' crashes come from", "Crash replays that start five
    decisions before the crash") finds most of one PPO policy's crashes decided in their last five decisions
    and half of a later one's 6-27 decisions ahead."""

    REPLAYS_PER_CRASH = 3

    def __init__(self, share: float, seed: int, rewind: int = 0):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"crash replay share is {share}: use a share in [0, 1], e.g. 0.5")
        if rewind < 0:
            raise ValueError(f"crash rewind is {rewind}: use 0 (replay from the spawn) or more decisions")
        self.share = share
        self.rewind = rewind
        self.rng = np.random.default_rng(seed)
        # (a spawn state or {"part_way": state}, and the replays left), oldest first
        self.queue: list[tuple[dict[str, Any], int]] = []
        self.replaying: list[bool] = []  # per env: whether its current episode is a replay
        # With a rewind: each env's state before each of its last `rewind` decisions (history[d % rewind]
        # before global decision d), and the decisions its current episode has taken.
        self.history: dict[str, np.ndarray] = {}
        self.decisions = np.zeros(0, dtype=np.int64)
        self.steps = 0
        # Ended episodes so far, fresh and replayed, and how many of each crashed.
        self.counts = {"fresh": 0, "fresh_crashed": 0, "replayed": 0, "replayed_crashed": 0}

    def restart(self, num_envs: int) -> None:
        """Every env starts a fresh episode (a reset of all envs)."""
        self.replaying = [False] * num_envs
        self.decisions = np.zeros(num_envs, dtype=np.int64)

    def remember(self, core: BatchCore) -> None:
        """Before a step: keep the envs' states, for a rewound replay of a crash in the next `rewind` steps."""
        if not self.rewind:
            return
        arrays = core.state_arrays()
        if not self.history:
            self.history = {
                name: np.zeros((self.rewind, *rows.shape), rows.dtype) for name, rows in arrays.items()
            }
        for name, rows in arrays.items():
            self.history[name][self.steps % self.rewind] = rows
        self.steps += 1
        self.decisions += 1

    def _start_of(self, core: BatchCore, e: int) -> dict[str, Any] | None:
        """Where a replay of env e's crash (in the step just taken) starts: its spawn, or with a rewind
        `{"part_way": ...}`, the state `rewind` decisions before the crash or at the episode's start."""
        if not self.rewind:
            return core.spawn_states[e]
        back = min(self.rewind, int(self.decisions[e]))  # steps back to the state wanted, the last one 1
        slot = (self.steps - back) % self.rewind
        return {"part_way": {name: rows[slot, e].tolist() for name, rows in self.history.items()}}

    def choose(self, core: BatchCore, ended: np.ndarray, crashed: np.ndarray) -> list[dict[str, Any] | None]:
        """Queue the crashes among the `ended` episodes; where each ended env starts its next episode: the
        start of a replay (see `_start_of`), or None for a fresh one."""
        replays: list[dict[str, Any] | None] = [None] * core.num_envs
        for e in np.flatnonzero(ended).tolist():
            kind = "replayed" if self.replaying[e] else "fresh"
            self.counts[kind] += 1
            self.counts[f"{kind}_crashed"] += bool(crashed[e])
            state = self._start_of(core, e) if crashed[e] and not self.replaying[e] else None
            if state is not None:
                self.queue.append((state, self.REPLAYS_PER_CRASH))
            self.decisions[e] = 0
        for e in np.flatnonzero(ended).tolist():
            self.replaying[e] = bool(self.queue) and self.rng.random() < self.share
            if self.replaying[e]:
                state, left = self.queue.pop(0)
                if left > 1:
                    self.queue.append((state, left - 1))
                replays[e] = state
        return replays

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs to go on replaying: the queue and the generator (JSON-friendly)."""
        return {
            "queue": [[state, left] for state, left in self.queue],
            "rng": self.rng.bit_generator.state,
            "counts": dict(self.counts),
        }

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        self.queue = [(state, int(left)) for state, left in saved["queue"]]
        self.rng.bit_generator.state = saved["rng"]
        self.counts = dict(saved["counts"])


class BatchVecEnv(VecEnv):
    def __init__(
        self,
        core: BatchCore,
        observation_space: gym.Space,
        action_space: gym.Space,
        crash_replay: CrashReplay | None = None,
    ):
        self.core = core
        self.crash_replay = crash_replay
        self.record_trace = False
        """Whether each step keeps its simulation frames in `core.trace` (drive.rewards' TTC penalty reads them)."""
        self.render_mode = None
        super().__init__(core.num_envs, observation_space, action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        observations = self.core.reset(seeds=list(self._seeds))
        if self.crash_replay is not None:
            self.crash_replay.restart(self.num_envs)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        assert self._actions is not None, "step_async comes first"
        if self.crash_replay is not None:
            self.crash_replay.remember(self.core)
        result = self.core.step(self._actions, trace=self.record_trace)
        self._actions = None
        done = result.terminated | result.truncated
        infos: list[dict[str, Any]] = []
        for e in range(self.num_envs):
            info = self.core.ego_info(e, None, result.reward_terms[e])
            if done[e]:
                info["terminal_observation"] = result.observations[e].copy()
                info["TimeLimit.truncated"] = bool(result.truncated[e] and not result.terminated[e])
            infos.append(info)
        observations = result.observations
        if done.any():
            replays = (
                None
                if self.crash_replay is None
                else self.crash_replay.choose(self.core, done, self.core.crashed[:, 0])
            )
            observations = np.where(
                done.reshape(-1, *[1] * (observations.ndim - 1)),
                self.core.reset(done, replays=replays),
                observations,
            )
        return observations, result.rewards.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        raise AttributeError(f"the batched core's envs have no attribute {attr_name!r}")

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"the batched core's envs have no settable attribute {attr_name!r}")

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"the batched core's envs have no method {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
