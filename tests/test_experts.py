import json
from dataclasses import replace

import numpy as np
import pytest

from drive.envs import ScenarioConfig, make_env
from drive.experts import EXPERTS, check_expert_fits, expert_config, expert_settings, make_expert
from drive.experts.lane_choice import LaneChoiceConfig, lane_change_is_safe
from drive.experts.pursuit import ACCEL_RANGE_MPS2, STEER_RANGE_RAD
from drive.experts.rule import FAR_LANE_BEHIND_M, RuleConfig, RuleExpert
from drive.experts.scene import Neighbour, Scene, idm_acceleration, time_to_collision_s
from drive.experts.vi import DeterministicMDP, value_iteration
from drive.rollout import ExpertSource, run_episode, run_episodes


def test_rule_action_is_a_function_of_the_observation(tiny_scenario):
    env = make_env(tiny_scenario)
    expert = make_expert("rule", tiny_scenario, env, rng=np.random.default_rng(0))
    episode = run_episode(env, expert, seed=3)
    # A fresh expert that never saw the env reproduces every action from the recorded observations alone.
    fresh = RuleExpert(lanes_count=3, target_speeds_mps=tiny_scenario.target_speeds)
    relabelled = [fresh.act(obs) for obs in episode.observations]
    assert relabelled == episode.actions.tolist()


def test_rule_brakes_for_a_close_slow_leader():
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :5] = [1, 0.0, 4 / 20, 25 / 80, 0]  # ego in lane 1 at 25 m/s
    obs[0, 5] = 1
    obs[1, :5] = [1, 15 / 200, 0, -10 / 80, 0]  # 15 m ahead, 10 m/s slower, same lane
    obs[1, 5] = 1
    obs[2, :5] = [1, 3 / 200, 4 / 20, 0, 0]  # left and right lanes blocked alongside
    obs[3, :5] = [1, 3 / 200, -4 / 20, 0, 0]
    obs[2:4, 5] = 1
    expert = RuleExpert(lanes_count=3, target_speeds_mps=np.array([20.0, 25.0, 30.0]))
    assert expert.act(obs) == 4  # SLOWER


def test_rule_picks_its_thresholds_by_whether_it_can_slow_below_the_traffic():
    assert RuleExpert(3, np.array([20.0, 25.0, 30.0])).config == RuleConfig.brisk_floored()
    assert RuleExpert(3, np.array([10.0, 15.0, 20.0, 25.0, 30.0])).config == RuleConfig.brisk()
    assert RuleConfig.brisk().lane_choice.follower_check == "kinematic"


def _platoon_obs(beyond_dx_m: float | None, beyond_speed_mps: float = 15.0) -> np.ndarray:
    """Ego in lane 1 at 25 m/s, both lanes beside blocked alongside, a 23 m/s leader 30 m ahead (bumper to
    bumper) and, `beyond_dx_m` ahead of the ego (centres), a car ahead of that leader."""
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0.0, 4 / 20, 25 / 80, 0, 1]
    obs[1, :6] = [1, 35 / 200, 0, -2 / 80, 0, 1]
    obs[2, :6] = [1, 3 / 200, 4 / 20, 0, 0, 1]
    obs[3, :6] = [1, 3 / 200, -4 / 20, 0, 0, 1]
    if beyond_dx_m is not None:
        obs[4, :6] = [1, beyond_dx_m / 200, 0, (beyond_speed_mps - 25) / 80, 0, 1]
    return obs


def test_rule_below_the_traffic_brakes_for_a_leader_about_to_brake_for_its_platoon():
    set_points = np.array([10.0, 15.0, 20.0, 25.0, 30.0])
    expert = RuleExpert(3, set_points)
    # 13 m behind a car 8 m/s slower, highway-env's IDM brakes the leader at 6 m/s^2: read at the 17 m/s it
    # will drive a second from now, it is 3.75 s away. The ego slows now instead of speeding up.
    assert expert.act(_platoon_obs(35.0 + 13.0)) == 4  # SLOWER
    # The same leader 80 m behind a car at its own speed, or alone, or unseen by a rule that does not
    # anticipate, invites speed.
    assert expert.act(_platoon_obs(35.0 + 80.0, beyond_speed_mps=23.0)) == 3  # FASTER
    assert expert.act(_platoon_obs(None)) == 3
    blind = RuleExpert(3, set_points, replace(RuleConfig.brisk(), anticipation_s=0.0))
    assert blind.act(_platoon_obs(35.0 + 13.0)) == 3
    # At a floor above the traffic, early braking only adds time at the floor: that rule does not anticipate.
    assert RuleConfig.brisk_floored().anticipation_s == 0.0


def _dead_end_obs(side_dx_m: float, side_speed_mps: float) -> np.ndarray:
    """Ego in lane 2 at 25 m/s behind a 15 m/s leader 60 m ahead (TTC 6 s), one car in lane 1."""
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 8 / 20, 25 / 80, 0, 1]
    obs[1, :6] = [1, 65 / 200, 0, -10 / 80, 0, 1]
    obs[2, :6] = [1, side_dx_m / 200, -4 / 20, (side_speed_mps - 25) / 80, 0, 1]
    return obs


def test_floored_rule_slows_early_rather_than_draw_level_with_a_slower_car_beside_a_dead_end():
    expert = RuleExpert(lanes_count=3, target_speeds_mps=np.array([20.0, 25.0, 30.0]))
    # The car in lane 1 is 20 m ahead at 21 m/s, too close to merge behind at 25 m/s: the ego would
    # overtake it while braking, then sit beside it at 20 m/s. Slow now, and stay behind it.
    assert expert.act(_dead_end_obs(25.0, 21.0)) == 4  # SLOWER
    # Without that car, or with the leader no dead end (as fast as the floor), it keeps its set-point.
    assert expert.act(_dead_end_obs(-150.0, 21.0)) != 4
    obs = _dead_end_obs(25.0, 21.0)
    obs[1, 3] = -5 / 80  # leader at 20 m/s: TTC 12 s, no dead end
    assert expert.act(obs) != 4
    assert RuleExpert(3, np.array([20.0, 25.0, 30.0]), RuleConfig.brisk()).act(_dead_end_obs(25.0, 21.0)) != 4


def test_lane_change_check_sees_a_car_that_is_moving_into_the_target_lane():
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 0, 25 / 80, 0, 1]  # lane 0 at 25 m/s
    obs[1, :6] = [1, 20 / 200, 1 / 20, -8 / 80, 6.6 / 80, 1]  # 20 m ahead, y = 1 m, crossing right at 6.6 m/s
    scene = Scene.from_observation(obs, lanes_count=3)
    assert scene.leader(1) is None and scene.leader(1, horizon_s=1.0) is not None
    assert lane_change_is_safe(scene, 1, LaneChoiceConfig.brisk())
    assert not lane_change_is_safe(scene, 1, RuleConfig.brisk_floored().lane_choice)


def test_floored_rule_waits_while_a_car_beyond_the_target_lane_is_just_ahead():
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 0, 25 / 80, 0, 1]  # lane 0 at 25 m/s, lane 1 free
    obs[1, :6] = [1, 13 / 200, 8 / 20, -5 / 80, 0, 1]  # lane 2: 8 m ahead (bumper to bumper), 20 m/s
    scene = Scene.from_observation(obs, lanes_count=3)
    assert lane_change_is_safe(scene, 1, LaneChoiceConfig.brisk())
    assert not lane_change_is_safe(scene, 1, RuleConfig.brisk_floored().lane_choice)
    obs[1, 1] = 25 / 200  # 20 m ahead: far enough
    assert lane_change_is_safe(
        Scene.from_observation(obs, lanes_count=3), 1, RuleConfig.brisk_floored().lane_choice
    )


def test_rule_far_lane_waits_while_a_car_beyond_the_target_lane_is_alongside():
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 0, 25 / 80, 0, 1]  # lane 0 at 25 m/s behind a 15 m/s leader 40 m ahead; lane 1 free
    obs[1, :6] = [1, 45 / 200, 0, -10 / 80, 0, 1]
    obs[2, :6] = [1, -2 / 200, 8 / 20, 0, 0, 1]  # lane 2: alongside, 2 m behind centre to centre
    scenario = ScenarioConfig(name="highway-fast", target_speeds_mps=(10.0, 15.0, 20.0, 25.0, 30.0))
    rule, far_lane = (
        RuleExpert(3, scenario.target_speeds, expert_config(name, scenario))
        for name in ("rule", "rule-far-lane")
    )
    assert rule.act(obs) == 2  # LANE_RIGHT, heading for the lane beside that car
    assert far_lane.act(obs) != 2
    obs[2, 1] = -11 / 200  # 6 m behind, bumper to bumper: past the window
    assert far_lane.act(obs) == 2


def test_rule_settings_record_the_far_lane_check_only_where_it_acts():
    # Datasets recorded before the check existed compare equal to new `rule` ones, so they resume.
    scenario = ScenarioConfig(
        name="highway-fast", policy_frequency_hz=5, target_speeds_mps=(10.0, 20.0, 30.0)
    )
    rule, far_lane = expert_settings("rule", scenario), expert_settings("rule-far-lane", scenario)
    assert "far_lane_behind_m" not in rule["lane_choice"] and "far_lane_behind_m" not in json.dumps(rule)
    assert far_lane["lane_choice"]["far_lane_behind_m"] == FAR_LANE_BEHIND_M
    assert {k: v for k, v in far_lane["lane_choice"].items() if k != "far_lane_behind_m"} == rule[
        "lane_choice"
    ]
    assert far_lane["hold_lane_changes"] is True


@pytest.mark.parametrize("name", sorted(EXPERTS))
def test_every_listed_expert_is_built(name):
    scenario = ScenarioConfig(name="highway-fast", action=EXPERTS[name].actions[0], duration_s=2, sim="fast")
    env = make_env(scenario)
    expert = make_expert(name, scenario, env, rng=np.random.default_rng(0))
    assert (type(expert).__name__ == "RandomPolicy") == (name == "random")
    env.close()


def test_stuck_at_the_floor_the_rule_merges_behind_a_car_that_pulls_away():
    # Lane 0 at 20 m/s, leader 8 m ahead at 17 m/s (TTC 2.7 s); lane 1's car 2 m ahead at 22 m/s, pulling away.
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 0, 20 / 80, 0, 1]
    obs[1, :6] = [1, 13 / 200, 0, -3 / 80, 0, 1]
    obs[2, :6] = [1, 7 / 200, 4 / 20, 2 / 80, 0, 1]
    ts = np.array([20.0, 25.0, 30.0])
    assert RuleExpert(3, ts).act(obs) == 2  # LANE_RIGHT
    assert RuleExpert(3, ts, RuleConfig.brisk()).act(obs) == 4  # the 5 m floor of the usual margins: SLOWER


def test_deciding_faster_than_a_lane_change_the_rule_waits_for_it_to_settle():
    # The case above, the ego 0.8 m into its change towards lane 1 and heading 0.05 rad to the right.
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :7] = [1, 0, 0.8 / 20, 20 / 80, 0, np.cos(0.05), np.sin(0.05)]
    obs[1, :6] = [1, 13 / 200, -0.8 / 20, -3 / 80, 0, 1]
    obs[2, :6] = [1, 7 / 200, 3.2 / 20, 2 / 80, 0, 1]
    ts = np.array([20.0, 25.0, 30.0])
    assert RuleExpert(3, ts).act(obs) == 2  # at 1 Hz: LANE_RIGHT again, which highway-env reads as lane 2
    assert RuleExpert(3, ts, decision_period_s=0.2).act(obs) == 1  # at 5 Hz: IDLE until the change settles
    settled = obs.copy()
    settled[0, 2], settled[0, 5], settled[0, 6] = 0, 1, 0
    settled[1, 2], settled[2, 2] = 0, 4 / 20
    assert RuleExpert(3, ts, decision_period_s=0.2).act(settled) == 2
    # Datasets and pipeline stages record it where it acts, and only there.
    assert expert_settings("rule", ScenarioConfig(policy_frequency_hz=5))["hold_lane_changes"] is True
    assert "hold_lane_changes" not in expert_settings("rule", ScenarioConfig())


def test_kinematic_follower_check_accepts_a_follower_that_can_brake_in_time():
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 0, 20 / 80, 0, 1]  # lane 0 at 20 m/s
    obs[1, :6] = [1, -22 / 200, 4 / 20, 0.7 / 80, 0, 1]  # lane 1: 17 m gap behind, 0.7 m/s faster
    scene = Scene.from_observation(obs, lanes_count=3)
    assert not lane_change_is_safe(scene, 1, LaneChoiceConfig())  # IDM would brake harder than 2 m/s^2
    assert lane_change_is_safe(scene, 1, LaneChoiceConfig(follower_check="kinematic"))
    obs[1, 3] = 12 / 80  # 12 m/s faster: 17 m is too short to stop closing in
    assert not lane_change_is_safe(
        Scene.from_observation(obs, lanes_count=3), 1, LaneChoiceConfig(follower_check="kinematic")
    )


def test_scene_decodes_gaps_and_lanes():
    obs = np.zeros((15, 9), dtype=np.float32)
    obs[0, :6] = [1, 0, 8 / 20, 20 / 80, 0, 1]  # lane 2 at 20 m/s
    obs[1, :6] = [1, 30 / 200, 0, 5 / 80, 0, 1]  # 30 m ahead, 25 m/s
    obs[2, :6] = [1, -20 / 200, -4 / 20, 0, 0, 1]  # behind, lane 1
    scene = Scene.from_observation(obs, lanes_count=3)
    assert scene.lane == 2 and scene.speed_mps == pytest.approx(20)
    assert scene.leader(2).gap_m == pytest.approx(25) and scene.leader(2).speed_mps == pytest.approx(25)
    assert scene.follower(1).gap_m == pytest.approx(15) and scene.leader(1) is None


def test_idm_and_ttc_known_values():
    assert idm_acceleration(30.0, None, 30.0) == pytest.approx(0.0)
    assert idm_acceleration(0.0, None, 30.0) == pytest.approx(3.0)
    assert idm_acceleration(20.0, Neighbour(10.0, 10.0), 30.0) < -5.0
    assert time_to_collision_s(20.0, Neighbour(30.0, 10.0)) == pytest.approx(3.0)
    assert time_to_collision_s(10.0, Neighbour(30.0, 20.0)) == np.inf


def test_rule_drives_a_handful_of_seeds_safely():
    scenario = ScenarioConfig(name="highway-fast")
    episodes = list(run_episodes(scenario, ExpertSource("rule"), range(500, 506), n_workers=1))
    assert sum(e.crashed for e in episodes) <= 1
    assert np.mean([e.ego["speed_mps"].mean() for e in episodes]) > 20.0


def test_idle_crashes_far_more_often_than_rule():
    scenario = ScenarioConfig(name="highway-fast")
    idle = sum(e.crashed for e in run_episodes(scenario, ExpertSource("idle"), range(500, 506)))
    rule = sum(e.crashed for e in run_episodes(scenario, ExpertSource("rule"), range(500, 506)))
    assert idle >= 3 and rule <= 1 and idle >= rule + 3, (idle, rule)


def test_pursuit_is_smooth_and_stays_on_the_road():
    scenario = ScenarioConfig(name="highway-fast", action="continuous", duration_s=15)
    episodes = list(run_episodes(scenario, ExpertSource("pursuit"), range(600, 603)))
    dt = scenario.policy_dt_s
    for episode in episodes:
        assert episode.ego["on_road"].all()
        steer = episode.actions[:, 1] * STEER_RANGE_RAD[1]
        assert np.abs(np.diff(steer)).max() <= 0.3 * dt + 1e-5
        accel = episode.actions[:, 0] * ACCEL_RANGE_MPS2[1]
        assert np.abs(accel).max() <= 5.0 + 1e-6


@pytest.mark.parametrize("name", ["planner", "vi", "random"])
def test_other_experts_produce_valid_actions(name):
    scenario = ScenarioConfig(name="highway-fast", duration_s=3, sim="fast")  # planner and vi read it
    env = make_env(scenario)
    episode = run_episode(env, make_expert(name, scenario, env, rng=np.random.default_rng(0)), seed=11)
    assert all(env.action_space.contains(int(a)) for a in episode.actions)


def test_value_iteration_prefers_the_safe_branch():
    # state 0: action 0 -> crash state 1 (terminal, -1), action 1 -> state 2 (terminal, +1)
    mdp = DeterministicMDP(
        transition=np.array([[1, 2], [1, 1], [2, 2]]),
        reward=np.array([[0.0, 0.0], [-1.0, -1.0], [1.0, 1.0]]),
        terminal=np.array([False, True, True]),
    )
    q = value_iteration(mdp, discount=0.9, tolerance=1e-8)
    assert q[0].argmax() == 1 and q[0, 1] == pytest.approx(0.9)


@pytest.mark.parametrize(
    "expert, scenario, message",
    [
        ("pilot", ScenarioConfig(), "unknown expert"),
        ("pursuit", ScenarioConfig(action="discrete"), "--action continuous"),
        ("rule", ScenarioConfig(action="continuous"), "--action discrete"),
        ("planner", ScenarioConfig(observation="image"), "rule, rule-far-lane, vi, idle, random for image"),
    ],
)
def test_expert_must_fit_the_scenario(expert, scenario, message):
    with pytest.raises(ValueError, match=message):
        check_expert_fits(expert, scenario)


@pytest.mark.parametrize("name, action", [("rule", "discrete"), ("pursuit", "continuous")])
def test_an_observation_expert_drives_images_as_it_drives_kinematics(name, action):
    # On an image scenario the expert reads the kinematics observation computed from the simulator: same
    # seed, same decisions as on the kinematics scenario (the observation kind does not change the traffic).
    decisions, seen = {}, {}
    for observation in ("kinematics", "image"):
        scenario = ScenarioConfig(name="highway-fast", observation=observation, action=action, duration_s=4)
        env = make_env(scenario)
        expert = make_expert(name, scenario, env, rng=np.random.default_rng(0))
        obs, _ = env.reset(seed=5)
        state, taken, views = None, [], []
        for _ in range(8 if action == "continuous" else 4):
            views.append(obs if observation == "kinematics" else expert.observation.observe())
            act, state = expert.predict(obs, state)
            taken.append(np.asarray(act).tolist())
            obs, _, terminated, truncated, _ = env.step(act)
            if terminated or truncated:
                break
        decisions[observation], seen[observation] = taken, np.stack(views)
        env.close()
    assert seen["image"].shape == seen["kinematics"].shape and np.array_equal(
        seen["image"], seen["kinematics"]
    )
    assert decisions["image"] == decisions["kinematics"]


def test_planner_skips_meta_actions_that_would_change_nothing():
    scenario = ScenarioConfig(name="highway-fast", duration_s=3, sim="fast")
    env = make_env(scenario)
    env.reset(seed=2)
    planner = make_expert("planner", scenario, env, rng=np.random.default_rng(0))
    vehicle = env.unwrapped.vehicle
    lane = vehicle.target_lane_index[2]
    candidates = planner._distinct_actions()
    assert (0 in candidates) == (lane > 0) and (2 in candidates) == (lane < 2)
    assert 1 in candidates


def test_planner_sees_a_dead_end_at_the_floor_in_time():
    # Validation seed 8,000,051, default set-points: the ego runs at 30 m/s toward a 17 m/s car with a
    # 21 m/s car beside it. With 6 steps of look-ahead the planner sees the dead end when even braking
    # to the 20 m/s floor is too late; the horizon for floored set-points sees it while it can still act.
    from drive.experts.planner import PlannerConfig, PlannerExpert

    scenario = ScenarioConfig(name="highway-fast", sim="fast")
    env = make_env(scenario)
    crashed = {}
    for horizon in (6, PlannerConfig.for_set_points(scenario.target_speeds).horizon_steps):
        rule = RuleExpert(lanes_count=3, target_speeds_mps=scenario.target_speeds)
        planner = PlannerExpert(env, rule, PlannerConfig(horizon_steps=horizon))
        crashed[horizon] = run_episode(env, planner, seed=8_000_051, record_frames=False).crashed
    assert crashed == {6: True, 10: False}


@pytest.mark.slow
def test_rule_quality_on_100_held_out_seeds():
    from drive.seeding import scenario_seeds

    scenario = ScenarioConfig(name="highway-fast", target_speeds_mps=(10, 15, 20, 25, 30))
    episodes = list(run_episodes(scenario, ExpertSource("rule"), scenario_seeds("eval", 0, 100), n_workers=2))
    assert sum(e.crashed for e in episodes) <= 3
    assert np.mean(np.concatenate([e.ego["speed_mps"] for e in episodes])) > 23.5


@pytest.mark.slow
def test_pursuit_quality_on_100_held_out_seeds():
    from drive.seeding import scenario_seeds

    scenario = ScenarioConfig(name="highway-fast", action="continuous")
    episodes = list(
        run_episodes(scenario, ExpertSource("pursuit"), scenario_seeds("eval", 0, 100), n_workers=2)
    )
    assert sum(e.crashed for e in episodes) <= 2
    assert all(e.ego["on_road"].all() for e in episodes)
    assert np.mean(np.concatenate([e.ego["speed_mps"] for e in episodes])) > 23.5
