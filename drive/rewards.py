"""What RL optimises: highway-env's own reward, or drive's score made per decision.

`highway` (the default) keeps highway-env's reward, so returns compare with published ones. `score` is drive's
highway score (docs/METRICS.md) turned into a reward the way CaRL (Jaeger et al., 2025) builds one: progress,
scaled down multiplicatively by each infraction, with the episode ending on a collision. CaRL found that PPO
stalls on additive shaped rewards at large batch sizes and learns with this form. Per decision:

    reward = on_road * progress * (1 - 5/16 * ttc_fail) * (1 - 4/16 * speeding) * (1 - 2/16 * discomfort)

- on_road: 0 when the ego's centre has left the road, as in highway-env's reward.
- progress: forward speed over the top of highway-env's rewarded speed range (30 m/s), in [0, 1].
- ttc_fail: 1 when the nearest vehicle ahead in the lanes the ego spans, at constant speeds, is less than the
  score's 0.95 s away.
- speeding: how far above the road's 30 m/s limit, over 2.23 m/s and capped at 1 (nuPlan's speed compliance).
- discomfort (continuous actions only): 1 when the ego's acceleration, longitudinal jerk or lateral acceleration
  between decisions leaves nuPlan's bounds. Meta-actions break those bounds at almost every lane change by
  design (docs/METRICS.md), so they are left out there.
- A collision earns 0 and ends the episode, which loses every later decision's progress.

The weights are the score's own (5 progress, 5 TTC, 4 speed compliance, 2 comfort, out of 16). Every term is
read from the kinematics observations and the crash flag alone, so a live env and a recorded demonstration get
the same reward for the same decision.

Either reward can charge a crashing decision a collision penalty on top (`--collision-penalty`): at gamma 0.8
both charge a crash about 4 (the decisions it cuts off), which 80 decisions 2 m/s faster earn back.

Either can also charge a TTC penalty (`--ttc-penalty`) for each decision that does not crash but, in any
simulation frame it spans, leaves the ego less than the score's 0.95 s from another vehicle by the score's own
box TTC. The score fails an episode's TTC term at its first such frame, 5/16 of the episode's score, which
neither reward charges: the score reward's TTC term reads the observation at each decision, which sees one failing
episode in 35 to 70 (docs/RESULTS.md), and highway-env's reward has none. A policy paid either closes up to go
faster. The frames come from the batched core, so demonstrations, which record decisions only, cannot be charged.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np

from drive.envs import LANE_WIDTH_M, ScenarioConfig, traced_core_of
from drive.experts.scene import OCCUPANCY_M, Scene, time_to_collision_s
from drive.metrics import MetricsConfig, time_to_collision
from drive.sim.batch import dynamics
from drive.sim.batch.frames import neighbours_of

if TYPE_CHECKING:
    from drive.dataset import Demonstrations

RewardName = Literal["highway", "score"]
REWARDS: tuple[str, ...] = get_args(RewardName)

# highway-env's straight roads (highway-v0, highway-fast-v0) limit every lane to 30 m/s.
HIGHWAY_SPEED_LIMIT_MPS = 30.0
SPEEDING_TOLERANCE_MPS = 2.23  # nuPlan's speed compliance: excess speed that zeroes the term
WEIGHTS = {"ttc": 5 / 16, "speed": 4 / 16, "comfort": 2 / 16}


def check_reward_fits(reward: str, scenario: ScenarioConfig) -> None:
    """Raise ValueError, in one line, when `reward` cannot be computed for `scenario`."""
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}: choose one of {', '.join(REWARDS)}")
    if reward == "score" and scenario.observation != "kinematics":
        raise ValueError("--reward score reads the kinematics observation: use --observation kinematics")
    if reward == "score" and scenario.name not in ("highway", "highway-fast"):
        raise ValueError(f"--reward score models the straight highway roads, not {scenario.name}")


def check_ttc_penalty_fits(penalty: float, scenario: ScenarioConfig) -> None:
    """Raise ValueError, in one line, when a TTC penalty of `penalty` cannot be charged on `scenario`."""
    if not (penalty >= 0 and math.isfinite(penalty)):
        raise ValueError(f"TTC penalty is {penalty}: use a value >= 0, e.g. 1")
    if penalty and scenario.sim != "batch":
        raise ValueError("--ttc-penalty reads the batched core's simulation frames: add --sim batch")


class ScoreReward:
    """drive's per-decision score reward for a batch of envs, with the history its comfort terms need."""

    def __init__(self, scenario: ScenarioConfig, num_envs: int):
        check_reward_fits("score", scenario)
        self.lanes = scenario.effective_lanes_count
        self.dt = scenario.policy_dt_s
        self.top_speed = float(max(scenario.resolved()["reward_speed_range"]))
        self.comfort = scenario.action == "continuous"
        self.bounds = MetricsConfig()  # the score's TTC threshold and nuPlan's comfort bounds
        # Speed (m/s), acceleration (m/s^2) and heading (rad) at each env's last decision; NaN: unknown.
        self._speed = np.full(num_envs, np.nan)
        self._accel = np.full(num_envs, np.nan)
        self._heading = np.full(num_envs, np.nan)

    def begin(self, envs: np.ndarray, observations: np.ndarray) -> None:
        """Episodes of `envs` (indices) begin at `observations` (one per env in `envs`)."""
        for e, observation in zip(envs, observations, strict=True):
            scene = Scene.from_observation(observation, self.lanes)
            self._speed[e], self._accel[e], self._heading[e] = scene.speed_mps, np.nan, scene.heading_rad

    def step(self, observations: np.ndarray, crashed: np.ndarray) -> np.ndarray:
        """The reward of each env's decision, from the observation it led to and whether it crashed."""
        return np.array(
            [self._reward(e, obs, bool(hit)) for e, (obs, hit) in enumerate(zip(observations, crashed))],
            dtype=np.float32,
        )

    def _reward(self, e: int, observation: np.ndarray, crashed: bool) -> float:
        scene = Scene.from_observation(observation, self.lanes)
        accel = (scene.speed_mps - self._speed[e]) / self.dt
        jerk = (accel - self._accel[e]) / self.dt
        yaw_rate = _wrap(scene.heading_rad - self._heading[e]) / self.dt
        self._speed[e], self._accel[e], self._heading[e] = scene.speed_mps, accel, scene.heading_rad
        if crashed:
            return 0.0
        half_lane = 0.5 * LANE_WIDTH_M
        on_road = float(-half_lane <= scene.y_m <= (self.lanes - 1) * LANE_WIDTH_M + half_lane)
        progress = float(np.clip(scene.speed_mps * np.cos(scene.heading_rad) / self.top_speed, 0.0, 1.0))
        ttc_fail = float(time_to_leader_s(scene, self.lanes) < self.bounds.ttc_pass_s)
        speeding = min(max(scene.speed_mps - HIGHWAY_SPEED_LIMIT_MPS, 0.0) / SPEEDING_TOLERANCE_MPS, 1.0)
        discomfort = 0.0
        if self.comfort:
            low, high = self.bounds.lon_accel_bounds_mps2
            # NaN (no history yet) fails every comparison: a first decision is never charged for discomfort.
            out_of_bounds = (
                accel < low
                or accel > high
                or abs(jerk) > self.bounds.max_lon_jerk_mps3
                or abs(scene.speed_mps * yaw_rate) > self.bounds.max_lat_accel_mps2
            )
            discomfort = float(out_of_bounds)
        return (
            on_road
            * progress
            * (1 - WEIGHTS["ttc"] * ttc_fail)
            * (1 - WEIGHTS["speed"] * speeding)
            * (1 - WEIGHTS["comfort"] * discomfort)
        )


def time_to_leader_s(scene: Scene, lanes: int) -> float:
    """Seconds until the ego reaches the nearest vehicle ahead, at constant speeds, in the lanes it spans."""
    # The lanes the ego's body overlaps, as the experts' scene counts a vehicle in a lane.
    spanned = [k for k in range(lanes) if abs(scene.y_m - k * LANE_WIDTH_M) < OCCUPANCY_M] or [scene.lane]
    leaders = [leader for lane in spanned if (leader := scene.leader(lane)) is not None]
    if any(leader.gap_m <= 0.0 for leader in leaders):  # touching counts as a collision now, closing or not
        return 0.0
    return min((time_to_collision_s(scene.speed_mps, leader) for leader in leaders), default=math.inf)


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def score_rewards_of(demos: Demonstrations, scenario: ScenarioConfig) -> np.ndarray:
    """`demos.rewards` as `--reward score` would have paid them: each frame's action earns the reward of the next
    frame's observation (0 where it crashed; a truncated episode's last frame keeps its recorded reward, as no
    observation follows it)."""
    rewards = demos.rewards.astype(np.float32).copy()
    score = ScoreReward(scenario, 1)
    one = np.zeros(1, dtype=np.int64)
    for t in range(len(rewards)):
        if t == 0 or demos.episode_index[t] != demos.episode_index[t - 1]:
            score.begin(one, demos.observations[t : t + 1])
        if demos.crashed[t]:
            rewards[t] = 0.0
        elif t + 1 < len(rewards) and demos.episode_index[t + 1] == demos.episode_index[t]:
            rewards[t] = score.step(demos.observations[t + 1 : t + 2], np.zeros(1, dtype=bool))[0]
    return rewards


def paid_rewards_of(
    demos: Demonstrations, scenario: ScenarioConfig, reward: str, collision_penalty: float
) -> np.ndarray:
    """`demos.rewards` as a fine-tuning run with `reward` and `collision_penalty` pays them."""
    rewards = score_rewards_of(demos, scenario) if reward == "score" else demos.rewards.astype(np.float32)
    return rewards - np.float32(collision_penalty) * demos.crashed.astype(np.float32)


def reward_vec_env(
    venv: Any, scenario: ScenarioConfig, reward: str, collision_penalty: float, ttc_penalty: float = 0.0
) -> Any:
    """`venv` paying `reward` (highway: its own), less `collision_penalty` for each decision that crashes and
    `ttc_penalty` for each that does not but comes closer than the score's TTC threshold in one of its frames
    (`venv` on the batched core)."""
    if reward == "score":
        venv = score_reward_vec_env(venv, scenario)
    if collision_penalty:
        venv = _collision_penalty_vec_env(venv, collision_penalty)
    if ttc_penalty:
        venv = _ttc_penalty_vec_env(venv, ttc_penalty)
    return venv


def _collision_penalty_vec_env(venv: Any, penalty: float) -> Any:
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class CollisionPenaltyVecEnv(VecEnvWrapper):
        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            observations, rewards, dones, infos = self.venv.step_wait()
            crashed = np.array([bool(info.get("crashed", False)) for info in infos])
            return observations, rewards - np.float32(penalty) * crashed, dones, infos

    return CollisionPenaltyVecEnv(venv)


def _ttc_penalty_vec_env(venv: Any, penalty: float) -> Any:
    from stable_baselines3.common.vec_env import VecEnvWrapper

    core = traced_core_of(venv)
    if core is None:
        raise ValueError("--ttc-penalty reads the batched core's simulation frames: add --sim batch")
    threshold = MetricsConfig().ttc_pass_s
    # Only whether a TTC is below the threshold matters: projected no further, the boxes meet at the same
    # times below it, and far fewer pairs are close enough to be projected.
    up_to_threshold = dataclasses.replace(MetricsConfig(), ttc_horizon_s=threshold)

    class TTCPenaltyVecEnv(VecEnvWrapper):
        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            observations, rewards, dones, infos = self.venv.step_wait()
            crashed = np.array([bool(info.get("crashed", False)) for info in infos])
            closing = (step_time_to_collision_s(core.trace, up_to_threshold) < threshold) & ~crashed
            return observations, rewards - np.float32(penalty) * closing, dones, infos

    return TTCPenaltyVecEnv(venv)


def step_time_to_collision_s(trace: np.ndarray, config: MetricsConfig | None = None) -> np.ndarray:
    """(envs,) the lowest box TTC (`drive.metrics.time_to_collision`, s) over the frames of each env's last step
    on the batched core, from its trace (envs, frames, vehicles, 6: x, y, heading, speed, lane, crashed), with
    the neighbours a frame recording keeps: the score's TTC, frame by frame."""
    envs, frames = trace.shape[:2]
    states = trace.reshape(envs * frames, *trace.shape[2:])
    ego = states[:, 0]
    record = {
        "x_m": ego[:, 0],
        "y_m": ego[:, 1],
        "heading_rad": ego[:, 2],
        "speed_mps": ego[:, 3],
        "length_m": np.full(len(ego), dynamics.LENGTH),
        "width_m": np.full(len(ego), dynamics.WIDTH),
        **neighbours_of(states)[0],
    }
    ttc = time_to_collision(record, config or MetricsConfig())
    return ttc.reshape(envs, frames).min(axis=1) if frames else np.full(envs, np.inf)


def score_reward_vec_env(venv: Any, scenario: ScenarioConfig) -> Any:
    """`venv` (an SB3 VecEnv of `scenario`) paying `ScoreReward`'s rewards instead of highway-env's."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ScoreRewardVecEnv(VecEnvWrapper):
        def __init__(self, venv: Any):
            super().__init__(venv)
            self.score_reward = ScoreReward(scenario, venv.num_envs)

        def reset(self) -> np.ndarray:
            observations = np.asarray(self.venv.reset())
            self.score_reward.begin(np.arange(self.num_envs), observations)
            return observations

        def step_wait(self) -> Any:
            observations, _, dones, infos = self.venv.step_wait()
            observations = np.asarray(observations)
            # An ended episode's last observation is in its info; `observations` already starts the next one.
            ended = [info.get("terminal_observation", obs) for info, obs in zip(infos, observations)]
            crashed = np.array([bool(info.get("crashed", False)) for info in infos])
            rewards = self.score_reward.step(np.asarray(ended), crashed)
            if dones.any():
                self.score_reward.begin(np.flatnonzero(dones), observations[dones])
            return observations, rewards, dones, infos

    return ScoreRewardVecEnv(venv)
