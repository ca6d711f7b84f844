"""The batched core is exact: the same seed and actions give the exact core's episodes bit for bit; envs in
lockstep do not see each other; its vector interfaces follow gymnasium's and SB3's conventions."""

import json
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from drive.envs import ScenarioConfig, make_env, make_sb3_vec_env, make_vector_env, register_envs
from drive.experts import make_expert

register_envs()


def _vehicles(env: gym.Env) -> list:
    base = env.unwrapped
    if hasattr(base, "core"):  # the batched core: row 0 of its arrays
        core = base.core
        return [
            (
                core.x[0, i],
                core.y[0, i],
                core.speed[0, i],
                core.heading[0, i],
                int(core.lane[0, i]),
                bool(core.crashed[0, i]),
            )
            for i in range(int(core.count[0]))
        ]
    return [
        (v.position[0], v.position[1], v.speed, v.heading, int(v.lane_index[2]), bool(v.crashed))
        for v in base.road.vehicles
    ]


def _episode(scenario: ScenarioConfig, seed: int, driver: Any) -> list:
    """Every step of one episode: observation bytes, reward bits, flags, info and every vehicle's state.
    `driver`: an expert's name, "random" (seeded uniform actions) or a predictor (a loaded policy)."""
    env = make_env(scenario)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    if isinstance(driver, str):
        expert = make_expert(driver, scenario, env, rng=rng) if driver != "random" else None
    else:
        expert = driver
    steps = [(obs.tobytes(), _vehicles(env))]
    done = False
    while not done:
        if expert is not None:
            action, _ = expert.predict(obs, deterministic=True)
        elif scenario.action == "discrete":
            action = int(rng.integers(env.action_space.n))
        else:
            action = rng.uniform(-1, 1, size=2).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        terms = [float(v) for v in info["rewards"].values()]
        info_values = (float(info["speed"]), bool(info["crashed"]), terms)
        steps.append(
            (obs.tobytes(), np.float64(reward).tobytes(), terminated, truncated, info_values, _vehicles(env))
        )
        done = terminated or truncated
    return steps


CASES = [
    ("highway-fast", "discrete", "random", {}),
    ("highway-fast", "discrete", "rule", {}),
    ("highway-fast", "continuous", "random", {}),
    ("highway-fast", "continuous", "pursuit", {}),
    ("highway", "discrete", "random", {"duration_s": 8}),
    ("highway", "discrete", "rule", {"duration_s": 8}),
    (
        "highway-fast",
        "discrete",
        "random",
        {
            "lanes_count": 5,
            "vehicles_count": 30,
            "vehicles_density": 1.6,
            "target_speeds_mps": (10, 15, 20, 25, 30),
        },
    ),
    ("highway", "continuous", "random", {"lanes_count": 2, "vehicles_count": 12, "duration_s": 8}),
    # Sparse traffic spawns past the road's 10 km end, where highway-env finds no next road.
    ("highway-fast", "discrete", "rule", {"vehicles_count": 30, "vehicles_density": 0.04, "duration_s": 10}),
]


@pytest.mark.parametrize("name, action, driver, knobs", CASES)
def test_batched_and_exact_episodes_are_bitwise_identical(name, action, driver, knobs):
    scenario = ScenarioConfig(name=name, action=action, **knobs)
    for seed in (0, 11):
        exact = _episode(scenario, seed, driver)
        batched = _episode(scenario.replace(sim="batch"), seed, driver)
        assert len(exact) == len(batched), f"seed {seed}: {len(exact)} vs {len(batched)} steps"
        for t, (a, b) in enumerate(zip(exact, batched, strict=True)):
            assert a == b, f"{name} {action} {driver} {knobs}, seed {seed}: step {t} differs"


def _run_lockstep(venv: gym.vector.VectorEnv, seeds: list[int], steps: int, actions: np.ndarray) -> list:
    obs, _ = venv.reset(seed=seeds)
    trace = [obs.copy()]
    for t in range(steps):
        obs, reward, terminated, truncated, _ = venv.step(actions[t, : venv.num_envs])
        trace.append((obs.copy(), reward.copy(), terminated.copy(), truncated.copy()))
    return trace


def test_envs_in_lockstep_match_separate_runs_whatever_their_number():
    """Seven envs stepped together (through crashes and autoresets) give what each gives alone, and the
    first three give the same whether three or seven run."""
    scenario = ScenarioConfig(name="highway-fast", duration_s=6, sim="batch")
    seeds = [5, 6, 7, 8, 9, 10, 11]
    rng = np.random.default_rng(0)
    steps = 70  # several episodes each: 6 s episodes, and random actions crash some earlier
    actions = rng.integers(0, 5, size=(steps, len(seeds)))
    together = _run_lockstep(make_vector_env(scenario, len(seeds)), seeds, steps, actions)
    fewer = _run_lockstep(make_vector_env(scenario, 3), seeds[:3], steps, actions)
    ended = 0
    for e, seed in enumerate(seeds):
        alone = _run_lockstep(make_vector_env(scenario, 1), [seed], steps, actions[:, e : e + 1])
        assert np.array_equal(alone[0][0], together[0][e])
        for t in range(1, steps + 1):
            for k in range(4):
                assert np.array_equal(alone[t][k][0], together[t][k][e]), f"env {e}, step {t}"
            ended += bool(together[t][2][e] or together[t][3][e])
        if e < 3:
            for t in range(1, steps + 1):
                for k in range(4):
                    assert np.array_equal(fewer[t][k][e], together[t][k][e])
    assert ended >= 2 * len(seeds), "the run should cross several autoresets per env"


def test_the_vector_env_autoresets_on_the_next_step_and_continues_the_generator():
    """gymnasium's NEXT_STEP: the step after an episode's end returns the next episode's first observation,
    reward 0 and no flags; that episode is what a single env gives on its second reset without a seed."""
    scenario = ScenarioConfig(name="highway-fast", duration_s=2, sim="batch")
    venv = gym.make_vec(scenario.env_id, num_envs=2, duration_s=2)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    obs, _ = venv.reset(seed=[3, 4])
    for _ in range(2):  # 2 s at 1 Hz: the second step truncates
        obs, reward, terminated, truncated, _ = venv.step(np.array([1, 1]))
    assert truncated.all()
    obs, reward, terminated, truncated, _ = venv.step(np.array([1, 1]))
    assert np.array_equal(reward, [0.0, 0.0]) and not terminated.any() and not truncated.any()
    single = make_env(scenario)
    single.reset(seed=3)
    second, _ = single.reset()
    assert np.array_equal(obs[0], second)


def test_the_sb3_vec_env_resets_in_the_same_step_and_keeps_the_terminal_observation():
    scenario = ScenarioConfig(name="highway-fast", duration_s=2, sim="batch")
    venv = make_sb3_vec_env(scenario, 2)
    venv.seed(3)
    first = venv.reset()
    single = make_env(scenario)
    assert np.array_equal(first[1], single.reset(seed=4)[0])
    for _ in range(2):
        obs, rewards, dones, infos = venv.step(np.array([1, 1]))
        last, _, _, truncated, _ = single.step(1)
    assert dones.all() and truncated
    assert np.array_equal(infos[1]["terminal_observation"], last)
    assert infos[1]["TimeLimit.truncated"]
    assert np.array_equal(obs[1], single.reset()[0])


def test_crash_replay_drives_a_crashed_episodes_traffic_again_then_the_fresh_ones():
    """Always FASTER in dense traffic crashes: with every ended episode replaying when it can, each crash's
    traffic comes back REPLAYS_PER_CRASH times (crashing again, as the actions are the same), and the fresh
    episodes between are those the env drives without replays."""
    from drive.sim.batch.vec_env import CrashReplay

    scenario = ScenarioConfig(name="highway-fast", duration_s=8, vehicles_density=2.0, sim="batch")

    def episodes(venv: Any, n_steps: int) -> list[tuple[bytes, bool]]:
        venv.seed(5)
        obs, started, found = venv.reset(), 0, []
        for step in range(1, n_steps + 1):
            first = obs[0].tobytes() if step - 1 == started else None
            obs, _, dones, infos = venv.step(np.array([3]))  # FASTER
            if first is not None:
                found.append([first, None])
            if dones[0]:
                found[-1][1] = bool(infos[0]["crashed"])
                started = step
        return [(first, crashed) for first, crashed in found if crashed is not None]

    plain = episodes(make_sb3_vec_env(scenario, 1), 120)
    replaying = make_sb3_vec_env(scenario, 1, crash_replay=1.0)
    replayed = episodes(replaying, 120)
    replay = replaying.crash_replay
    assert any(crashed for _, crashed in plain) and not all(crashed for _, crashed in plain)
    expected = [e for episode in plain for e in [episode] * (1 + CrashReplay.REPLAYS_PER_CRASH * episode[1])]
    assert len(replayed) >= len(plain) // 2
    assert replayed == expected[: len(replayed)]
    restored = CrashReplay(1.0, seed=1)
    restored.load_state_dict(json.loads(json.dumps(replay.state_dict())))
    assert restored.queue == replay.queue and restored.rng.random() == replay.rng.random()


def test_a_rewound_crash_replay_starts_where_the_crashed_episode_was_that_many_decisions_before():
    """Always FASTER in dense traffic: a replay rewound 2 decisions starts in the crashed episode's state 2
    decisions before its crash (the same observation) and, the actions being the same, crashes after 2; its
    queue entry survives a JSON round trip."""
    from drive.sim.batch.vec_env import CrashReplay

    scenario = ScenarioConfig(name="highway-fast", duration_s=8, vehicles_density=2.0, sim="batch")
    venv = make_sb3_vec_env(scenario, 1, crash_replay=1.0, crash_rewind=2)
    venv.seed(5)
    obs, episode, episodes = venv.reset(), [], []
    for _ in range(60):
        episode.append(obs[0].copy())
        obs, _, dones, infos = venv.step(np.array([3]))  # FASTER
        if dones[0]:
            episodes.append((episode, bool(infos[0]["crashed"])))
            episode = []
    crashed_at = next(i for i, (frames, crashed) in enumerate(episodes) if crashed and len(frames) > 2)
    frames = episodes[crashed_at][0]
    replays = episodes[crashed_at + 1 : crashed_at + 1 + CrashReplay.REPLAYS_PER_CRASH]
    assert len(replays) == CrashReplay.REPLAYS_PER_CRASH
    for replay_frames, crashed in replays:
        assert crashed and len(replay_frames) == 2
        assert np.array_equal(replay_frames[0], frames[-2])
    restored = CrashReplay(1.0, seed=1, rewind=2)
    restored.load_state_dict(json.loads(json.dumps(venv.crash_replay.state_dict())))
    assert restored.queue == venv.crash_replay.queue


def test_train_densities_split_the_envs_and_a_crash_replays_at_the_density_it_spawned_at():
    """Envs 0 and 1 of a core split over densities 1 and 2 spawn what one-density cores spawn from the same
    seeds; env 1's spawn, replayed on env 0, brings back its density-2 traffic."""
    from drive.envs import make_batch_core

    scenario = ScenarioConfig(name="highway-fast", duration_s=8, sim="batch")
    mixed = make_batch_core(scenario, 2, densities=(1.0, 2.0))
    mixed.reset(seeds=[3, 4])
    for e, density in enumerate((1.0, 2.0)):
        alone = make_batch_core(scenario.replace(vehicles_density=density), 2)
        alone.reset(seeds=[3, 4])
        assert np.array_equal(mixed.x[e], alone.x[e]) and np.array_equal(mixed.speed[e], alone.speed[e])
    sparse_x, dense_x = mixed.x[0].copy(), mixed.x[1].copy()
    assert not np.array_equal(sparse_x, dense_x)
    replay = json.loads(json.dumps(mixed.spawn_states[1]))
    mixed.reset(replays=[replay, None])
    assert np.array_equal(mixed.x[0], dense_x)
    with pytest.raises(ValueError, match="traffic densities \\[1.0, 0.0\\]"):
        make_batch_core(scenario, 2, densities=(1.0, 0.0))


def test_ppo_trains_on_the_sb3_vec_env():
    from stable_baselines3 import PPO

    venv = make_sb3_vec_env(ScenarioConfig(name="highway-fast", sim="batch"), 4)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0)
    model.learn(64)
    assert model.num_timesteps == 64


def test_make_vec_gives_the_batched_core_and_the_exact_one_on_request():
    assert type(gym.make_vec("drive/highway-fast-v0", num_envs=2)).__name__ == "BatchVectorEnv"
    assert isinstance(gym.make_vec("drive/highway-fast-v0", num_envs=2, sim="fast"), gym.vector.SyncVectorEnv)
    assert isinstance(gym.make_vec("drive/merge-v0", num_envs=2), gym.vector.SyncVectorEnv)


@pytest.mark.parametrize(
    "fields, unsupported",
    [
        ({"name": "merge"}, "not merge"),
        ({"name": "roundabout"}, "not roundabout"),
    ],
)
def test_what_the_batched_core_does_not_model_is_refused_with_the_way_out(fields, unsupported):
    with pytest.raises(ValueError, match=f"{unsupported}.*--sim fast runs it"):
        ScenarioConfig(sim="batch", **fields)


@pytest.mark.parametrize(
    "key, value, named",
    [
        ("other_vehicles_type", "highway_env.vehicle.behavior.LinearVehicle", "other_vehicles_type"),
        ("controlled_vehicles", 2, "controlled_vehicles"),
        ("offroad_terminal", True, "offroad_terminal"),
        ("observation", {"type": "OccupancyGrid"}, "OccupancyGrid"),
        ("action", {"type": "DiscreteAction"}, "DiscreteAction"),
    ],
)
def test_a_highway_env_setting_the_batched_core_does_not_model_is_named(key, value, named):
    from drive.sim.batch.core import BatchCore, unsupported_reason

    config = ScenarioConfig().resolved() | {key: value}
    assert named in unsupported_reason("highway-fast", config)
    with pytest.raises(ValueError, match=f"{named}.*--sim fast runs it"):
        BatchCore("highway-fast", config, 1, np.array([20.0, 25.0, 30.0]))


@pytest.mark.parametrize("action, driver", [("discrete", "rule"), ("continuous", "pursuit")])
def test_the_frame_source_records_the_same_frames_from_either_core(action, driver):
    """drive's episode record (per-frame ego and neighbour signals, per-step ego state) is the same from the
    batched core's views as from highway-env's objects, so metrics, datasets and reports work unchanged."""
    from drive.rollout import run_episode

    scenario = ScenarioConfig(action=action)
    episodes = []
    for sim in ("fast", "batch"):
        env = make_env(scenario.replace(sim=sim))
        expert = make_expert(driver, scenario, env, rng=np.random.default_rng(3))
        episodes.append(run_episode(env, expert, seed=3))
    exact, batched = episodes
    assert exact.frames.keys() == batched.frames.keys() and len(exact.frames["t_s"]) > 30
    for name in exact.frames:
        assert np.array_equal(exact.frames[name], batched.frames[name], equal_nan=True), name
    for name in exact.ego:
        assert np.array_equal(exact.ego[name], batched.ego[name]), name
    assert np.array_equal(exact.observations, batched.observations)


def _image_frames(scenario: ScenarioConfig, seed: int, driver: str) -> tuple[list, list]:
    env = make_env(scenario)
    obs, _ = env.reset(seed=seed)
    expert = make_expert(driver, scenario, env, rng=np.random.default_rng(seed))
    frames, vehicles = [obs], [_vehicles(env)]
    done = False
    while not done:
        action, _ = expert.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
        frames.append(obs)
        vehicles.append(_vehicles(env))
        done = terminated or truncated
    return frames, vehicles


@pytest.mark.parametrize(
    "action, driver, camera",
    [
        ("discrete", "rule", {}),
        ("continuous", "pursuit", {}),
        (
            "discrete",
            "rule",
            {"image_size_px": (160, 72), "image_ego_x": 0.2, "image_px_per_m": 1.5, "image_stack": 2},
        ),
    ],
)
def test_the_batched_image_observation_agrees_with_highway_envs(action, driver, camera):
    """The rasterised stacks match highway-env's pygame frames, whatever the camera; the simulation behind
    them is the same."""
    scenario = ScenarioConfig(observation="image", action=action, duration_s=12, **camera)
    exact, exact_vehicles = _image_frames(scenario, 2, driver)
    batched, batched_vehicles = _image_frames(scenario.replace(sim="batch"), 2, driver)
    assert exact_vehicles == batched_vehicles
    shape = (scenario.image_stack, *scenario.image_size_px)
    assert all(a.shape == b.shape == shape and a.dtype == b.dtype == np.uint8 for a, b in zip(exact, batched))
    agreement = np.mean([np.mean(a == b) for a, b in zip(exact, batched, strict=True)])
    assert agreement > 0.9999, agreement
    assert np.array_equal(exact[0], batched[0])  # the first stack: three empty frames and the first view


@pytest.mark.parametrize("observation", ["kinematics", "image"])
@pytest.mark.parametrize("action", ["discrete", "continuous"])
def test_gymnasiums_env_checker_passes_the_batched_env(observation, action):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("drive/highway-fast-v0", observation=observation, action=action, sim="batch").unwrapped
    check_env(env, skip_render_check=True)
    exact = make_env(ScenarioConfig(observation=observation, action=action))
    assert env.observation_space == exact.observation_space and env.action_space == exact.action_space


def _same_episodes(a: list, b: list) -> None:
    """Every field of every episode equal, bit for bit (NaN padding of the frames equal to itself)."""
    import dataclasses

    assert [e.seed for e in a] == [e.seed for e in b]
    for x, y in zip(a, b, strict=True):
        for field in dataclasses.fields(x):
            u, v = getattr(x, field.name), getattr(y, field.name)
            if isinstance(u, dict):
                assert u.keys() == v.keys(), field.name
                for name in u:
                    values = np.asarray(u[name])
                    assert values.dtype == np.asarray(v[name]).dtype, name
                    assert np.array_equal(values, v[name], equal_nan=values.dtype.kind == "f"), (x.seed, name)
            elif isinstance(u, np.ndarray):
                assert u.dtype == v.dtype and np.array_equal(u, v), (x.seed, field.name)
            else:
                assert len(u) == len(v) if isinstance(u, tuple) else u == v, (x.seed, field.name)


REFERENCE_POLICY = "policies/highway-fast-dagger"


@pytest.mark.parametrize(
    "action, source, supervised",
    [
        ("discrete", "rule", False),
        ("discrete", REFERENCE_POLICY, False),
        ("discrete", REFERENCE_POLICY, True),
        ("continuous", "pursuit", False),
    ],
)
def test_batched_rollouts_record_the_exact_cores_episodes(action, source, supervised):
    """Episodes driven in lockstep (one forward pass for every env, the core's own frame source, a takeover
    supervisor per env) are those `run_episode` records one at a time on the exact core, bit for bit."""
    from drive.evaluate import TakeoverSource
    from drive.metrics import MetricsConfig
    from drive.policies import PolicySource
    from drive.rollout import run_episodes

    scenario = ScenarioConfig(action=action)
    seeds = list(range(9_000_000, 9_000_006))
    supervisor = TakeoverSource("rule", MetricsConfig()) if supervised else None
    policy = PolicySource(source)
    exact = list(run_episodes(scenario.replace(sim="fast"), policy, seeds, supervisor=supervisor))
    batched = list(
        run_episodes(scenario.replace(sim="batch"), policy, seeds, num_envs=4, supervisor=supervisor)
    )
    _same_episodes(exact, batched)
    assert len(exact[0].frames["t_s"]) > 30


def test_batched_rollouts_do_not_depend_on_the_env_or_worker_count():
    """Same seeds, same episodes: one env at a time, a batch of 3 or of 10, in one process or two workers."""
    from drive.policies import PolicySource
    from drive.rollout import run_episodes

    scenario = ScenarioConfig(sim="batch")
    seeds = list(range(500, 510))
    runs = [
        list(run_episodes(scenario, PolicySource(REFERENCE_POLICY), seeds, num_envs=envs, n_workers=workers))
        for envs, workers in ((1, 1), (3, 1), (10, 1), (3, 2))
    ]
    for run in runs[1:]:
        _same_episodes(runs[0], run)


def test_a_policy_acts_alike_alone_and_in_a_batch():
    """drive's forward pass gives an observation the same action bit for bit whatever shares its batch; a
    plain forward pass of one row differs from a batch's in the last bits, which would make results depend
    on the env count."""
    from pathlib import Path

    from drive.policies import BlockPredictor, load_model, predict_rows

    model = load_model(Path(REFERENCE_POLICY))
    venv = make_vector_env(ScenarioConfig(sim="batch"), 70)
    observations = [venv.reset(seed=0)[0]]
    for _ in range(2):
        observations.append(venv.step(np.random.default_rng(0).integers(0, 5, 70))[0])
    rows = np.concatenate(observations)  # 210 rows: full blocks and a padded one
    together = predict_rows(model, rows)
    alone = np.array([BlockPredictor(model).predict(row)[0] for row in rows])
    shuffled = np.random.default_rng(1).permutation(len(rows))
    assert np.array_equal(together, alone)
    assert np.array_equal(predict_rows(model, rows[shuffled]), together[shuffled])


def test_a_hooked_recorder_sees_every_frame_even_when_nothing_reads_the_env_between_steps():
    """A `FrameRecorder` on the batched env records each replayed frame, not the step's last one, however
    the driver reads (here: not at all) between steps."""
    from drive.sim.frames import FrameRecorder

    records = []
    for sim in ("fast", "batch"):
        env = make_env(ScenarioConfig(sim=sim))
        env.reset(seed=4)
        recorder = FrameRecorder()
        recorder.start(env)
        for action in (3, 3, 0, 1, 2, 4):
            env.step(action)
        records.append(recorder.arrays())
    exact, batched = records
    assert len(exact["t_s"]) == 31
    for name in exact:
        assert np.array_equal(exact[name], batched[name], equal_nan=True), name
