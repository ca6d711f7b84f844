"""The fast core is exact: stock and fast highway-env give bitwise identical episodes."""

import numpy as np
import pytest

from drive.envs import SCENARIOS, ScenarioConfig, make_env
from drive.experts import make_expert


def _episode(scenario: ScenarioConfig, seed: int, driver: str) -> list:
    env = make_env(scenario)
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    expert = make_expert(driver, scenario, env, rng=rng) if driver != "random" else None
    # highway-env computes reset's info for `action_space.sample()`, drawn from an unseeded generator, so
    # its action and action-dependent rewards differ between any two envs, stock or not: compare the rest.
    steps = [(obs.tobytes(), info["speed"], info["crashed"])]
    done = False
    while not done:
        if expert is not None:
            action, _ = expert.predict(obs, deterministic=True)
        elif scenario.action == "discrete":
            action = int(rng.integers(env.action_space.n))
        else:
            action = rng.uniform(-1, 1, size=2).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        vehicles = [
            (
                v.position.tobytes(),
                np.float64(v.speed).tobytes(),
                np.float64(v.heading).tobytes(),
                v.lane_index,
                v.crashed,
            )
            for v in env.unwrapped.road.vehicles
        ]
        steps.append(
            (obs.tobytes(), np.float64(reward).tobytes(), terminated, truncated, repr(info), vehicles)
        )
        done = terminated or truncated
    env.close()
    return steps


CASES = [(name, "random") for name in SCENARIOS] + [
    (name, "rule") for name in ("highway-fast", "merge", "roundabout")
]


@pytest.mark.parametrize("name, driver", CASES)
def test_fast_and_stock_episodes_are_bitwise_identical(name, driver):
    for seed in (0, 7):
        scenario = ScenarioConfig(name=name, duration_s=15 if name == "highway" else None)
        stock = _episode(scenario.replace(sim="stock"), seed, driver)
        fast = _episode(scenario.replace(sim="fast"), seed, driver)
        assert len(stock) == len(fast)
        for t, (a, b) in enumerate(zip(stock, fast, strict=True)):
            assert a == b, f"{name}, seed {seed}, {driver}: step {t} differs"


def test_continuous_control_is_identical_too():
    scenario = ScenarioConfig(name="highway-fast", action="continuous", duration_s=10)
    assert _episode(scenario.replace(sim="stock"), 3, "pursuit") == _episode(
        scenario.replace(sim="fast"), 3, "pursuit"
    )


def test_sim_is_not_part_of_scenario_identity():
    assert ScenarioConfig(sim="fast") == ScenarioConfig(sim="stock")
    assert type(make_env(ScenarioConfig(sim="stock")).unwrapped).__name__ == "HighwayEnvFast"
    assert type(make_env(ScenarioConfig(sim="fast")).unwrapped).__name__ == "FastHighwayEnvFast"


def test_collect_gives_identical_frames_with_either_core(tmp_path):
    from conftest import TINY, frames_digest

    from drive.collect import CollectConfig, collect

    for sim in ("stock", "fast"):
        collect(
            CollectConfig(
                scenario=TINY.replace(sim=sim),
                expert="rule",
                n_episodes=3,
                out=tmp_path / sim,
                progress=False,
            )
        )
    assert frames_digest(tmp_path / "stock") == frames_digest(tmp_path / "fast")


def test_the_fast_classes_are_the_ones_simulating():
    from drive.sim.road import FastRoad
    from drive.sim.vehicles import FastIDMVehicle, FastMDPVehicle

    fast = make_env(ScenarioConfig(name="highway-fast", sim="fast")).unwrapped
    assert type(fast.road) is FastRoad and type(fast.vehicle) is FastMDPVehicle
    assert {type(v) for v in fast.road.vehicles if v is not fast.vehicle} == {FastIDMVehicle}
    stock = make_env(ScenarioConfig(name="highway-fast", sim="stock")).unwrapped
    assert not any(type(v).__module__.startswith("drive") for v in stock.road.vehicles)


def test_neighbour_search_breaks_ties_as_stock_does():
    from highway_env.road.road import Road

    env = make_env(ScenarioConfig(name="highway-fast", sim="fast")).unwrapped
    road = env.road
    # Line vehicles up in threes at identical positions: every search meets ties ahead and behind.
    for k, vehicle in enumerate(road.vehicles):
        lane = road.network.get_lane(("0", "1", k % 2))
        vehicle.position = lane.position(100.0 + 10.0 * (k // 3), 0.0)
        vehicle.lane_index, vehicle.lane = ("0", "1", k % 2), lane
    road._forget()
    for vehicle in road.vehicles:
        for lane_index in (("0", "1", 0), ("0", "1", 1), ("0", "1", 2)):
            assert road.neighbour_vehicles(vehicle, lane_index) == Road.neighbour_vehicles(
                road, vehicle, lane_index
            )


def test_collision_pruning_discards_only_pairs_stock_leaves_alone():
    from highway_env.vehicle.kinematics import Vehicle

    from drive.sim.road import surely_apart

    road = make_env(ScenarioConfig(name="highway-fast", sim="fast")).unwrapped.road
    rng = np.random.default_rng(0)
    dt = 1 / 5
    # Pairs a few metres apart, at any heading and speed: many touch, many nearly do, many are apart.
    pruned, stock = [], []
    for _ in range(20000):
        centre = rng.uniform(0.0, 2000.0, size=2)
        a, b = (
            Vehicle(road, centre + offset, heading=rng.uniform(-0.6, 0.6), speed=rng.uniform(-5.0, 40.0))
            for offset in (np.zeros(2), rng.normal(0.0, 3.0, size=2))
        )
        pruned.append(surely_apart(a, b, dt))
        stock.append(a._is_colliding(b, dt)[:2])
    pruned, stock = np.array(pruned), np.array(stock)
    assert not stock[pruned].any()
    assert 0.2 < pruned.mean() < 0.9
    assert stock[:, 0].any() and (stock[:, 1] & ~stock[:, 0]).any()
