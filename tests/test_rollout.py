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
    good = dict(
        seed=0, observations=np.zeros((3, 2)), actions=np.zeros(3, dtype=np.int64), rewards=np.zeros(3),
        terminated=np.array([False, False, True]), truncated=np.zeros(3, dtype=bool),
        ego={"speed_mps": np.zeros(3), "crashed": np.array([False, False, True])},
    )
    episode = Episode(**good)
    assert len(episode) == 3 and episode.crashed
    with pytest.raises(ValueError, match="rows"):
        Episode(**{**good, "rewards": np.zeros(2)})
    with pytest.raises(ValueError, match="continues after it ended"):
        Episode(**{**good, "terminated": np.array([True, False, True])})
