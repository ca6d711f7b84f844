import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from drive.envs import SCENARIOS, ScenarioConfig, make_env, offered_combinations


def _trajectory(scenario: ScenarioConfig, seed: int, n_steps: int = 6):
    env = make_env(scenario)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs.copy()]
    for _ in range(n_steps):
        obs, reward, terminated, truncated, info = env.step(_action(env, rng))
        vehicles = [(v.position.copy(), v.speed, v.heading) for v in env.unwrapped.road.vehicles]
        out.append((obs.copy(), reward, terminated, truncated, info["crashed"], vehicles))
        if terminated or truncated:
            break
    env.close()
    return out


def _action(env, rng):
    if isinstance(env.action_space, gym.spaces.Discrete):
        return int(rng.integers(env.action_space.n))
    return rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)


def _equal(a, b) -> bool:
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


@pytest.mark.parametrize("name", SCENARIOS)
def test_same_seed_same_actions_gives_identical_trajectory(name):
    scenario = ScenarioConfig(name=name)
    first, second = _trajectory(scenario, seed=7), _trajectory(scenario, seed=7)
    assert _equal(first, second)
    assert not _equal(first, _trajectory(scenario, seed=8))


@pytest.mark.parametrize("name, observation, action", offered_combinations())
def test_gymnasium_env_checker_passes(name, observation, action):
    env = gym.make(f"drive/{name}-v0", observation=observation, action=action).unwrapped
    check_env(env, skip_render_check=True)
    env.close()


def test_registered_ids_take_scenario_options():
    env = gym.make("drive/highway-fast-v0", lanes_count=2, vehicles_count=5, target_speeds_mps=(10, 20, 30))
    config = env.unwrapped.config
    assert config["lanes_count"] == 2 and config["vehicles_count"] == 5
    assert list(config["action"]["target_speeds"]) == [10.0, 20.0, 30.0]
    obs, _ = env.reset(seed=0)
    assert obs.shape == (15, 9)


def test_defaults_are_highway_envs_own():
    highway = ScenarioConfig(name="highway").resolved()
    assert (highway["lanes_count"], highway["vehicles_count"], highway["duration"]) == (4, 50, 40)
    fast = ScenarioConfig(name="highway-fast").resolved()
    assert (fast["lanes_count"], fast["simulation_frequency"], fast["policy_frequency"]) == (3, 5, 1)
    assert list(ScenarioConfig(name="highway").target_speeds) == [20.0, 25.0, 30.0]
    # roundabout keeps its own meta-action speeds
    assert list(ScenarioConfig(name="roundabout").target_speeds) == [0.0, 8.0, 16.0]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"name": "motorway"}, "unknown scenario"),
        ({"observed_vehicles": 5}, "at least 10"),
        ({"name": "merge", "lanes_count": 3}, "applies only to"),
        ({"lanes_count": 0}, "at least 1"),
        ({"target_speeds_mps": (30, 20)}, "increasing"),
        ({"action": "continuous", "target_speeds_mps": (10, 20)}, "discrete"),
        ({"name": "roundabout", "action": "continuous"}, "discrete actions only"),
        ({"image_ego_x": 0.2}, "apply to --observation image only"),
        ({"observation": "image", "image_size_px": (128, 32)}, "at least 64x64"),
        ({"observation": "image", "image_ego_x": 1.5}, "fraction of the width"),
        ({"observation": "image", "image_px_per_m": 8.0}, "0.5 to 6.6"),
        ({"observation": "image", "image_stack": 0}, "at least 1 frame"),
    ],
)
def test_bad_scenario_options_say_what_to_do(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ScenarioConfig(**kwargs)


@pytest.mark.parametrize("driver", ["dummy", "offscreen"])
def test_image_observation_shows_the_road(driver, monkeypatch):
    # Under SDL's dummy driver highway-env draws all-black frames; drive must still see the road.
    monkeypatch.setenv("SDL_VIDEODRIVER", driver)
    env = make_env(ScenarioConfig(name="highway-fast", observation="image"))
    obs, _ = env.reset(seed=2)
    obs, *_ = env.step(1)
    env.close()
    assert obs.dtype == np.uint8 and obs.std() > 10, "image observation is blank"


def test_the_camera_settings_place_the_ego_in_the_frame():
    """The image's size, scale and the ego's place across it are highway-env's observation settings."""
    scenario = ScenarioConfig(observation="image", image_size_px=(192, 64), image_ego_x=0.25, image_stack=3)
    env = make_env(scenario)
    obs, _ = env.reset(seed=2)
    env.close()
    assert obs.shape == (3, 192, 64)
    ego_grey = 132  # highway-env's EGO_COLOR through the grayscale weights
    columns = np.flatnonzero((obs[-1] == ego_grey).any(axis=1))
    assert abs(columns.mean() - 0.25 * 192) <= 2, columns  # the body; its headlights are white
    # Twice the pixels per metre: the ego is drawn twice as long.
    doubled = make_env(scenario.replace(image_px_per_m=3.5))
    wide, _ = doubled.reset(seed=2)
    doubled.close()
    assert np.ptp(np.flatnonzero((wide[-1] == ego_grey).any(axis=1))) >= 2 * np.ptp(columns)


def test_scenarios_recorded_before_the_camera_settings_keep_their_camera():
    recorded = ScenarioConfig(observation="image").to_dict()
    for key in ("image_size_px", "image_px_per_m", "image_ego_x", "image_stack"):
        recorded.pop(key)
    legacy = ScenarioConfig.from_dict(recorded)
    assert (legacy.image_size_px, legacy.image_px_per_m, legacy.image_ego_x, legacy.image_stack) == (
        (128, 64),
        1.75,
        0.3,
        4,
    )
    assert (
        ScenarioConfig.from_dict(ScenarioConfig(observation="image", image_ego_x=0.2).to_dict()).image_ego_x
        == 0.2
    )


def test_the_default_core_is_the_batched_one_where_it_is_exact():
    """`sim="auto"` settles on the batched core for the highway scenarios' kinematics observation and on
    the exact core elsewhere (merge, images, which the batched core approximates); asking names either."""
    assert ScenarioConfig().sim == "batch"
    assert ScenarioConfig(name="highway", action="continuous").sim == "batch"
    assert ScenarioConfig(name="merge").sim == "fast"
    assert ScenarioConfig(observation="image").sim == "fast"
    assert ScenarioConfig(observation="image", sim="batch").sim == "batch"
    assert ScenarioConfig(sim="fast").sim == "fast"
    assert ScenarioConfig() == ScenarioConfig(sim="fast")  # the cores simulate the same world


def test_gym_make_imports_drive_itself():
    """`gym.make("drive:drive/...")` works in a process that never imported drive (gymnasium's module:id
    form), as rl-zoo3's `--gym-packages drive` does."""
    import subprocess
    import sys

    code = "import gymnasium as gym; print(gym.make('drive:drive/highway-fast-v0').reset(seed=0)[0].shape)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "(15, 9)", result.stderr
