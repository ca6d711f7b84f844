"""drive's score reward (drive.rewards) against hand-worked values, and live envs against recorded demonstrations."""

import numpy as np
import pytest

from drive.collect import CollectConfig, collect
from drive.dataset import load_demonstrations
from drive.envs import KINEMATICS_FEATURES, KINEMATICS_RANGES, ScenarioConfig, make_sb3_vec_env
from drive.finetune import FinetuneConfig
from drive.metrics import MetricsConfig, time_to_collision
from drive.rewards import (
    ScoreReward,
    check_reward_fits,
    paid_rewards_of,
    reward_vec_env,
    score_reward_vec_env,
    score_rewards_of,
    step_time_to_collision_s,
)
from drive.rollout import ExpertSource, run_episodes

SCENARIO = ScenarioConfig(name="highway-fast")  # 3 lanes, discrete, 1 decision/s
CONTINUOUS = SCENARIO.replace(action="continuous")  # 5 decisions/s
COLUMN = {name: i for i, name in enumerate(KINEMATICS_FEATURES)}


def _encode(value: float, feature: str) -> float:
    low, high = KINEMATICS_RANGES[feature]
    return 2 * (value - low) / (high - low) - 1


def observation(speed: float, y: float = 4.0, heading: float = 0.0, others=()) -> np.ndarray:
    """A kinematics observation: the ego at `speed` m/s and lateral position `y`, and `others` as (dx, dy, dvx)
    relative to it."""
    obs = np.zeros((15, len(KINEMATICS_FEATURES)), dtype=np.float32)
    obs[0, COLUMN["presence"]] = 1
    obs[0, COLUMN["y"]] = _encode(y, "y")
    obs[0, COLUMN["vx"]] = _encode(speed * np.cos(heading), "vx")
    obs[0, COLUMN["vy"]] = _encode(speed * np.sin(heading), "vy")
    obs[0, COLUMN["cos_h"]], obs[0, COLUMN["sin_h"]] = np.cos(heading), np.sin(heading)
    for row, (dx, dy, dvx) in enumerate(others, start=1):
        obs[row, COLUMN["presence"]] = 1
        obs[row, COLUMN["x"]] = _encode(dx, "x")
        obs[row, COLUMN["y"]] = _encode(dy, "y")
        obs[row, COLUMN["vx"]] = _encode(dvx, "vx")
    return obs


def reward_of(scenario: ScenarioConfig, start: np.ndarray, then: np.ndarray, crashed: bool = False) -> float:
    score = ScoreReward(scenario, 1)
    score.begin(np.array([0]), start[None])
    return float(score.step(then[None], np.array([crashed]))[0])


def test_a_free_road_pays_forward_speed_over_thirty():
    assert reward_of(SCENARIO, observation(24), observation(24)) == pytest.approx(0.8, abs=1e-5)
    # A faster leader, a slower one far ahead and a slower one in the next lane charge nothing.
    others = [(20, 0, 5), (150, 0, -10), (12, 4, -14)]
    assert reward_of(SCENARIO, observation(24), observation(24, others=others)) == pytest.approx(
        0.8, abs=1e-5
    )


def test_a_leader_closer_than_the_scores_ttc_takes_five_sixteenths():
    # Centres 15 m apart: a 10 m gap, closed at 14 m/s in 0.71 s.
    close = observation(24, others=[(15, 0, -14)])
    assert reward_of(SCENARIO, observation(24), close) == pytest.approx(0.8 * 11 / 16, abs=1e-5)
    # Half-way into the next lane, its leader counts too.
    changing = observation(24, y=6.0, others=[(15, 2, -14)])
    assert reward_of(SCENARIO, observation(24, y=6.0), changing) == pytest.approx(0.8 * 11 / 16, abs=1e-5)


def test_speeding_collisions_and_leaving_the_road():
    # 1.115 m/s over the 30 m/s limit: half of nuPlan's 2.23 m/s tolerance; progress is capped at 1.
    assert reward_of(SCENARIO, observation(31.115), observation(31.115)) == pytest.approx(
        1 - 0.5 * 4 / 16, abs=1e-4
    )
    assert reward_of(SCENARIO, observation(24), observation(24), crashed=True) == 0.0
    assert reward_of(SCENARIO, observation(24), observation(24, y=-2.5)) == 0.0
    assert reward_of(SCENARIO, observation(24), observation(24, y=10.5)) == 0.0
    assert reward_of(SCENARIO, observation(24), observation(24, y=9.5)) == pytest.approx(0.8, abs=1e-5)


def test_discomfort_is_charged_on_the_continuous_track_only():
    # 25 -> 23 m/s in one decision: -10 m/s^2 at 5 Hz (beyond nuPlan's -4.05), -2 m/s^2 at 1 Hz.
    braking = reward_of(CONTINUOUS, observation(25), observation(23))
    assert braking == pytest.approx(23 / 30 * 14 / 16, abs=1e-5)
    assert reward_of(SCENARIO, observation(25), observation(23)) == pytest.approx(23 / 30, abs=1e-5)
    # A gentle change is comfortable; so is the first decision, with no speed before it to differ from.
    assert reward_of(CONTINUOUS, observation(25), observation(24.8)) == pytest.approx(24.8 / 30, abs=1e-5)
    first = ScoreReward(CONTINUOUS, 1)
    assert first.step(observation(23)[None], np.array([False]))[0] == pytest.approx(23 / 30, abs=1e-5)
    # A jerk: braking at -1 m/s^2, then at -3.5 within 0.2 s, is 12.5 m/s^3 (bound 4.13).
    score = ScoreReward(CONTINUOUS, 1)
    score.begin(np.array([0]), observation(25)[None])
    score.step(observation(24.8)[None], np.array([False]))
    assert score.step(observation(24.1)[None], np.array([False]))[0] == pytest.approx(
        24.1 / 30 * 14 / 16, abs=1e-5
    )


def test_the_score_reward_refuses_what_it_cannot_read():
    with pytest.raises(ValueError, match="use --observation kinematics"):
        check_reward_fits("score", SCENARIO.replace(observation="image", sim="fast"))
    with pytest.raises(ValueError, match="straight highway roads, not merge"):
        check_reward_fits("score", ScenarioConfig(name="merge"))
    with pytest.raises(ValueError, match="choose one of highway, score"):
        check_reward_fits("progress", SCENARIO)
    check_reward_fits("highway", ScenarioConfig(name="merge"))


@pytest.mark.parametrize("action,expert", [("discrete", "rule"), ("continuous", "pursuit")])
def test_a_live_env_pays_what_the_recorded_demonstrations_are_paid(action, expert, tmp_path):
    scenario = SCENARIO.replace(action=action, duration_s=8, sim="batch")
    collect(CollectConfig(scenario=scenario, expert=expert, n_episodes=3, out=tmp_path / "d", progress=False))
    demos = load_demonstrations(tmp_path / "d")
    relabelled = score_rewards_of(demos, scenario)
    for episode in np.unique(demos.episode_index):
        rows = np.flatnonzero(demos.episode_index == episode)
        venv = score_reward_vec_env(make_sb3_vec_env(scenario, 1), scenario)
        venv.seed(int(demos.seeds[rows[0]]))
        first = venv.reset()
        np.testing.assert_array_equal(first[0], demos.observations[rows[0]])
        live = []
        for row in rows:
            action_taken = demos.executed_actions[row]
            _, reward, _, _ = venv.step(np.asarray([action_taken]))
            live.append(float(reward[0]))
        # Every frame but a truncated episode's last (no observation follows it in the dataset).
        kept = len(rows) if demos.crashed[rows[-1]] else len(rows) - 1
        np.testing.assert_allclose(live[:kept], relabelled[rows[:kept]], atol=1e-6)
        assert all(0.0 <= r <= 1.0 for r in live) and max(live) > 0.5


@pytest.mark.parametrize("reward", ["highway", "score"])
def test_a_collision_penalty_charges_the_crashing_decision_live_and_in_the_replay(reward, tmp_path):
    scenario = SCENARIO.replace(duration_s=10, sim="batch", vehicles_density=2.0)
    collect(
        CollectConfig(scenario=scenario, expert="random", n_episodes=4, out=tmp_path / "d", progress=False)
    )
    demos = load_demonstrations(tmp_path / "d")
    # The random driver crashes in dense traffic: the penalty has something to charge.
    assert demos.crashed.any()
    unpenalised = paid_rewards_of(demos, scenario, reward, 0.0)
    paid = paid_rewards_of(demos, scenario, reward, 50.0)
    np.testing.assert_allclose(paid, unpenalised - 50.0 * demos.crashed, atol=1e-6)
    for episode in np.unique(demos.episode_index):
        rows = np.flatnonzero(demos.episode_index == episode)
        venv = reward_vec_env(make_sb3_vec_env(scenario, 1), scenario, reward, 50.0)
        venv.seed(int(demos.seeds[rows[0]]))
        venv.reset()
        live = [float(venv.step(np.asarray([demos.executed_actions[row]]))[1][0]) for row in rows]
        kept = len(rows) if demos.crashed[rows[-1]] else len(rows) - 1
        np.testing.assert_allclose(live[:kept], paid[rows[:kept]], atol=1e-6)


def test_a_negative_collision_penalty_is_refused():
    with pytest.raises(ValueError, match="collision penalty is -1"):
        FinetuneConfig(scenario=SCENARIO, collision_penalty=-1.0)


def test_a_steps_ttc_is_the_scores_box_ttc_over_the_frames_it_spans():
    scenario = SCENARIO.replace(duration_s=10, sim="batch", vehicles_density=2.0)
    config = MetricsConfig()
    failing = 0
    for episode in run_episodes(scenario, ExpertSource("random"), [3, 4, 5]):
        recorded = time_to_collision(episode.frames, config)  # one frame at reset, then each step's
        venv = make_sb3_vec_env(scenario, 1)
        venv.record_trace = True
        venv.seed(episode.seed)
        venv.reset()
        frames = venv.core.frames
        for k, action in enumerate(episode.actions):
            venv.step(np.asarray([action]))
            if episode.ego["crashed"][k]:
                break  # the recording stops at the crash's frame
            expected = recorded[1 + k * frames : 1 + (k + 1) * frames].min()
            assert step_time_to_collision_s(venv.core.trace, config)[0] == expected
            failing += expected < config.ttc_pass_s
    assert failing  # the random driver comes within the threshold in dense traffic


@pytest.mark.parametrize("reward", ["highway", "score"])
def test_a_ttc_penalty_charges_each_decision_whose_frames_fail_the_scores_ttc(reward):
    scenario = SCENARIO.replace(duration_s=10, sim="batch", vehicles_density=2.0)
    config = MetricsConfig()
    charged = 0
    for seed in (3, 4, 5):
        actions = np.random.default_rng(seed).integers(0, 5, 10)
        plain = reward_vec_env(make_sb3_vec_env(scenario, 1), scenario, reward, 50.0)
        penalised = reward_vec_env(make_sb3_vec_env(scenario, 1), scenario, reward, 50.0, ttc_penalty=2.0)
        for venv in (plain, penalised):
            venv.seed(seed)
            venv.reset()
        for action in actions:
            _, paid, done, info = plain.step(np.asarray([action]))
            _, penalty_paid, _, _ = penalised.step(np.asarray([action]))
            ttc = step_time_to_collision_s(penalised.unwrapped.core.trace, config)[0]
            closing = ttc < config.ttc_pass_s and not info[0]["crashed"]
            np.testing.assert_allclose(paid - penalty_paid, 2.0 * closing, atol=1e-6)
            charged += closing
            if done[0]:
                break
    assert charged


def test_a_ttc_penalty_needs_the_batched_core_and_no_demonstrations():
    with pytest.raises(ValueError, match="TTC penalty is -1"):
        FinetuneConfig(scenario=SCENARIO, ttc_penalty=-1.0)
    with pytest.raises(ValueError, match="--ttc-penalty reads the batched core's simulation frames"):
        FinetuneConfig(scenario=SCENARIO.replace(sim="fast"), ttc_penalty=1.0)
    with pytest.raises(ValueError, match="use --demo-ratio 0"):
        FinetuneConfig(algorithm="sac", scenario=CONTINUOUS, ttc_penalty=1.0, demo_ratio=0.5)
    FinetuneConfig(algorithm="sac", scenario=CONTINUOUS, ttc_penalty=1.0, demo_ratio=0.0)
