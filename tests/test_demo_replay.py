"""The losses and transitions of off-policy RL from demonstrations (drive.demo_replay), against hand-worked values."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import TINY

from drive.collect import CollectConfig, collect
from drive.dataset import DatasetError, load_demonstrations
from drive.demo_replay import MARGIN, _n_step_returns, demo_transitions, margin_loss


def test_the_margin_loss_is_zero_only_once_the_experts_action_leads_by_the_margin():
    q = torch.tensor([[1.0, 2.0, 0.0], [1.0, 2.0, 0.0], [3.0, 0.0, 0.0]])
    expert = torch.tensor([1, 0, 0])
    # Row 0: the expert's action leads by 1 > margin. Row 1: 2 + margin - 1. Row 2: leads by 3.
    assert torch.allclose(margin_loss(q, expert), torch.tensor([0.0, 1.0 + MARGIN, 0.0]))
    close = torch.tensor([[1.0, 1.5]])  # leads by 0.5 < margin: the loss is what it lacks
    assert torch.allclose(margin_loss(close, torch.tensor([[1]])), torch.tensor([MARGIN - 0.5]))


def test_n_step_returns_stop_at_a_crash_and_at_the_last_known_observation():
    # Episode 0: 4 frames, crashed on the last; episode 1: 3 frames, ended by the time limit.
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0])
    episode = np.array([0, 0, 0, 0, 1, 1, 1])
    terminal = np.array([False, False, False, True, False, False, False])
    rows = np.array([0, 2, 3, 4, 5])  # the transitions demo_transitions keeps, in any order
    got = _n_step_returns(rewards, episode, terminal, rows, gamma=0.5, n_step=2)
    assert np.allclose(got["nstep_returns"], [1 + 0.5 * 2, 3 + 0.5 * 4, 4, 10 + 0.5 * 20, 20])
    # Frame 2's two steps reach the crash: no bootstrap. Frame 5 has one step left before frame 6, whose
    # next observation is unknown, so it bootstraps from frame 6 after one step.
    assert got["nstep_dones"].tolist() == [0, 1, 1, 0, 0]
    assert np.allclose(got["nstep_discounts"], [0.25, 0.25, 0.5, 0.25, 0.5])
    assert got["bootstrap_rows"][[0, 3, 4]].tolist() == [2, 6, 6]


@pytest.fixture(scope="module")
def rule_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "rule"
    collect(CollectConfig(scenario=TINY, expert="rule", n_episodes=3, out=out, progress=False))
    return out


def test_demo_transitions_follow_each_executed_action_to_the_next_frame(rule_dataset):
    demos = load_demonstrations(rule_dataset)
    transitions, record = demo_transitions(rule_dataset, "dqn", gym.spaces.Discrete(5), 0.8, n_step=3)
    assert record["frames"] == len(demos.actions) and record["episodes"] == 3
    n = len(transitions["actions"])
    assert transitions["actions"].shape == (n, 1) and transitions["actions"].dtype == np.int64
    # Every transition's next observation is the frame after its own, within one episode.
    for key in ("observations", "next_observations", "nstep_observations", "nstep_returns"):
        assert len(transitions[key]) == n, key
    first = demos.observations[0]
    assert np.array_equal(transitions["observations"][0], first)
    assert np.array_equal(transitions["next_observations"][0], demos.observations[1])
    expected = demos.rewards[0] + 0.8 * demos.rewards[1] + 0.64 * demos.rewards[2]
    assert np.isclose(transitions["nstep_returns"][0], expected)
    assert np.array_equal(transitions["nstep_observations"][0], demos.observations[3])


def test_demonstrations_of_the_other_action_kind_are_refused_naming_both(rule_dataset):
    box = gym.spaces.Box(-1, 1, (2,), np.float32)
    with pytest.raises(DatasetError, match=r"holds discrete \(meta-action\) actions but TD3 acts on Box"):
        demo_transitions(rule_dataset, "td3", box, 0.8)
