import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from drive.rollout import Episode, ExpertSource, run_episodes


def _digest(episodes):
    return [(e.seed, e.observations.tobytes(), e.actions.tobytes(), e.rewards.tobytes()) for e in episodes]


def test_two_workers_give_the_same_episodes_in_seed_order(tiny_scenario):
    seeds = [5, 3, 9, 4]
    one = list(run_episodes(tiny_scenario, ExpertSource("random"), seeds, n_workers=1))
    two = list(run_episodes(tiny_scenario, ExpertSource("random"), seeds, n_workers=2))
    assert [e.seed for e in two] == seeds
    assert _digest(one) == _digest(two)


def test_episode_record_is_validated():
    good = {
        "seed": 0,
        "observations": np.zeros((3, 2)),
        "actions": np.zeros(3, dtype=np.int64),
        "rewards": np.zeros(3),
        "terminated": np.array([False, False, True]),
        "truncated": np.zeros(3, dtype=bool),
        "ego": {"speed_mps": np.zeros(3), "crashed": np.array([False, False, True])},
        "fallback_acted": np.zeros(3, dtype=bool),
        "frames": {"t_s": np.zeros(4), "x_m": np.zeros(4)},
        "frame_dt_s": 0.2,
    }
    episode = Episode(**good)
    assert len(episode) == 3 and episode.crashed
    with pytest.raises(ValueError, match="rows"):
        Episode(**{**good, "rewards": np.zeros(2)})
    with pytest.raises(ValueError, match="frame signals have different lengths"):
        Episode(**{**good, "frames": {"t_s": np.zeros(4), "x_m": np.zeros(5)}})
    with pytest.raises(ValueError, match="continues after it ended"):
        Episode(**{**good, "terminated": np.array([True, False, True])})


def test_recording_frames_does_not_change_a_look_ahead_expert():
    # The planner steps deep copies of the simulator; the recorder must neither record nor drive them.
    from drive.envs import ScenarioConfig, make_env
    from drive.experts import make_expert
    from drive.rollout import run_episode

    scenario = ScenarioConfig(name="highway-fast", duration_s=4, sim="fast")
    env = make_env(scenario)
    bare = run_episode(
        env, make_expert("planner", scenario, env, rng=np.random.default_rng(0)), 5, record_frames=False
    )
    recorded = run_episode(
        env, make_expert("planner", scenario, env, rng=np.random.default_rng(0)), 5, record_frames=True
    )
    assert np.array_equal(bare.actions, recorded.actions)
    assert np.array_equal(bare.ego["x_m"], recorded.ego["x_m"])
    frames_per_step = 5  # highway-fast: 5 Hz simulation, 1 Hz decisions
    assert len(recorded.frames["t_s"]) == len(recorded) * frames_per_step + 1 or recorded.crashed


def test_the_ray_backend_returns_what_the_local_one_does(tiny_scenario):
    ray = pytest.importorskip("ray", reason="install drive[ray] to test the Ray backend")
    seeds = [40, 41, 42]
    local = list(run_episodes(tiny_scenario, ExpertSource("random"), seeds, n_workers=1))
    try:
        remote = list(run_episodes(tiny_scenario, ExpertSource("random"), seeds, n_workers=2, backend="ray"))
    finally:
        ray.shutdown()
    assert [e.seed for e in remote] == seeds
    assert _digest(local) == _digest(remote)
    for a, b in zip(local, remote, strict=True):
        assert all(np.array_equal(a.frames[k], b.frames[k], equal_nan=True) for k in a.frames)


def test_a_process_that_rendered_images_still_dies_on_sigterm():
    """A pool's terminate sends SIGTERM; SDL's own handler would swallow it and leave the parent waiting."""
    script = (
        "import os, signal, time\n"
        "from drive.envs import ScenarioConfig, make_env\n"
        "env = make_env(ScenarioConfig(name='highway-fast', observation='image', duration_s=2))\n"
        "env.reset(seed=0)\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(10)\n"
        "print('still alive')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env
    )
    assert result.returncode == -signal.SIGTERM and "still alive" not in result.stdout
