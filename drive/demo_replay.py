"""Off-policy RL with the demonstrations kept in the replay: the mixing buffer, DQfD for DQN, TD3+BC for TD3.

- Every batch draws a fixed share of its rows from the demonstrations (RLPD, Ball et al. 2023), first in the
  batch, and the rest from the agent's own transitions.
- DQfD (Hester et al., AAAI 2018): DQN's 1-step TD loss on every row and, on the demonstration rows, an n-step
  TD loss and the large-margin loss max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), which holds the expert's action
  above the others by the margin l. Its pretraining takes these steps on the demonstrations alone.
- TD3+BC (Fujimoto & Gu, NeurIPS 2021): TD3's actor maximises lambda Q(s, pi(s)), lambda = alpha / mean |Q|,
  less the squared distance to the demonstrated action on the demonstration rows.
The two subclasses change only `train`; the zips they save are SB3's own, which `DQN.load` / `TD3.load` open.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from drive.dataset import DatasetError, Demonstrations, load_demonstrations, provenance_of

if TYPE_CHECKING:
    import torch

MARGIN = 0.8
"""DQfD's margin l(a_E, a) for every action a other than the expert's (the paper's value)."""
N_STEP = 10
"""DQfD's n-step return on the demonstrations (the paper's value)."""
TD3_BC_ALPHA = 2.5
"""TD3+BC's alpha, the weight of the normalised Q term against the BC term (the paper's value)."""


def demo_transitions(
    path: Path,
    algorithm: str,
    action_space: gym.Space,
    gamma: float,
    n_step: int = 1,
    relabel: Callable[[Demonstrations], np.ndarray] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(obs, action, reward, next_obs, done) of every demonstration step whose next observation is known, and
    with `n_step` > 1 each step's n-step return, the observation it bootstraps from, its done flag and discount;
    and what a model card records of the demonstrations. `relabel` gives each frame's reward in place of the
    recorded one (the reward RL optimises, when it is not highway-env's).

    The action is the one executed, which the reward and next observation followed; a DAgger or DART dataset's
    label (what the expert would have done) can differ from it. Actions are (N, 1) int64 for discrete action
    spaces, as SB3's replay buffer holds them, else (N, A) float32."""
    demos = load_demonstrations(path)
    discrete = isinstance(action_space, gym.spaces.Discrete)
    if (demos.actions.ndim == 1) != discrete:
        held = "discrete (meta-action)" if demos.actions.ndim == 1 else "continuous"
        advice = (
            "collect them with a discrete expert (--expert rule)"
            if discrete
            else "collect them with a continuous expert (--expert pursuit --action continuous)"
        )
        raise DatasetError(
            f"{path} holds {held} actions but {algorithm.upper()} acts on {action_space}: {advice}"
        )
    rewards = demos.rewards if relabel is None else relabel(demos)
    episode = demos.episode_index
    # Steps followed by another step of their episode, then the terminal steps of crashed episodes (no bootstrap).
    keep = np.flatnonzero(episode[1:] == episode[:-1])
    terminal = np.flatnonzero(demos.crashed & demos.dones)
    rows = np.concatenate([keep, terminal])
    next_rows = np.concatenate([keep + 1, terminal])
    actions = demos.executed_actions[rows]
    out = {
        "observations": demos.observations[rows],
        "next_observations": demos.observations[next_rows],
        "actions": actions.reshape(-1, 1).astype(np.int64) if discrete else actions.astype(np.float32),
        "rewards": rewards[rows].astype(np.float32),
        "dones": np.concatenate([np.zeros(len(keep)), np.ones(len(terminal))]).astype(np.float32),
    }
    if n_step > 1:
        out.update(_n_step_returns(rewards, episode, demos.crashed & demos.dones, rows, gamma, n_step))
        out["nstep_observations"] = demos.observations[out.pop("bootstrap_rows")]
    return out, provenance_of(demos, path)


def _n_step_returns(
    rewards: np.ndarray,
    episode: np.ndarray,
    terminal: np.ndarray,
    rows: np.ndarray,
    gamma: float,
    n_step: int,
) -> dict[str, np.ndarray]:
    """For each frame in `rows`: the discounted sum of the next m <= n_step rewards of its episode, the frame
    it bootstraps from, whether those m steps end in a crash (no bootstrap), and gamma**m.

    An episode that ended by its time limit has no known next observation after its last frame, so its steps
    count only up to that frame; a crashed episode's last step counts and ends the return."""
    last = np.searchsorted(episode, episode, side="right") - 1  # frames are in episode order
    # Steps available from each frame: to the episode's last frame, and the last step itself if it crashed.
    available = last[rows] - rows + terminal[last[rows]].astype(int)
    steps = np.minimum(n_step, available)
    returns = np.zeros(len(rows))
    for k in range(n_step):
        counted = k < steps
        returns[counted] += gamma**k * rewards[np.minimum(rows + k, len(rewards) - 1)][counted]
    done = (rows + steps - 1 == last[rows]) & terminal[last[rows]]
    bootstrap = np.where(done, rows, rows + steps)  # a done row's bootstrap observation is never used
    return {
        "nstep_returns": returns.astype(np.float32),
        "nstep_dones": done.astype(np.float32),
        "nstep_discounts": (gamma**steps).astype(np.float32),
        "bootstrap_rows": bootstrap,
    }


@functools.cache
def demo_mix_replay_buffer_class() -> type:
    """SB3's replay buffer, with a fixed share of every batch drawn from demonstrations (RLPD); built on first
    use, so that importing this module does not import torch and SB3."""
    import torch
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    class DemoMixReplayBuffer(ReplayBuffer):
        demos: dict[str, np.ndarray] | None = None
        demo_ratio: float = 0.0
        demo_index: np.ndarray | None = None
        """The demonstration rows of the last batch (they come first in it), None when it had none."""

        def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
            online_size = self.buffer_size if self.full else self.pos
            self.demo_index = None
            if self.demos is None or self.demo_ratio == 0.0:
                return super().sample(batch_size, env)
            n_demo = batch_size if online_size == 0 else round(self.demo_ratio * batch_size)
            index = np.random.randint(
                0, len(self.demos["actions"]), size=n_demo
            )  # SB3 seeds numpy's global RNG
            self.demo_index = index
            demo = ReplayBufferSamples(
                observations=self.to_torch(self.demos["observations"][index]),
                actions=self.to_torch(self.demos["actions"][index]),
                next_observations=self.to_torch(self.demos["next_observations"][index]),
                dones=self.to_torch(self.demos["dones"][index, None]),
                rewards=self.to_torch(self.demos["rewards"][index, None]),
            )
            if n_demo == batch_size:
                return demo
            online = super().sample(batch_size - n_demo, env)
            # Fields SB3 leaves unset (None) stay unset; the others are the two parts one after the other.
            pairs: list[tuple[Any, Any]] = list(zip(demo, online, strict=True))
            joined: list[Any] = [None if a is None else torch.cat([a, b]) for a, b in pairs]
            return ReplayBufferSamples(*joined)

        @property
        def n_demo(self) -> int:
            """How many demonstration rows the last batch began with."""
            return 0 if self.demo_index is None else len(self.demo_index)

        def demo_tensor(self, key: str) -> torch.Tensor:
            """Field `key` of the demonstrations for the last batch's demonstration rows."""
            assert self.demos is not None and self.demo_index is not None
            return self.to_torch(self.demos[key][self.demo_index])

    # Pickled with SB3's checkpoints: found again as drive.demo_replay.DemoMixReplayBuffer (__getattr__ below).
    DemoMixReplayBuffer.__qualname__ = "DemoMixReplayBuffer"
    DemoMixReplayBuffer.__module__ = __name__
    return DemoMixReplayBuffer


def __getattr__(name: str) -> Any:
    if name == "DemoMixReplayBuffer":
        return demo_mix_replay_buffer_class()
    raise AttributeError(f"module 'drive.demo_replay' has no attribute {name!r}")


def margin_loss(q_values: torch.Tensor, expert_actions: torch.Tensor) -> torch.Tensor:
    """(B,) DQfD's large-margin loss: max_a [Q(s, a) + MARGIN * (a != a_E)] - Q(s, a_E), zero once the expert's
    action leads every other by the margin. `expert_actions`: (B,) or (B, 1) action indices."""
    import torch

    expert = expert_actions.reshape(-1, 1).long()
    margins = torch.full_like(q_values, MARGIN).scatter(1, expert, 0.0)
    return (q_values + margins).max(dim=1).values - q_values.gather(1, expert).squeeze(1)


@functools.cache
def dqfd_class() -> type:
    """SB3's DQN trained with DQfD's losses on the demonstration rows of its mixing buffer."""
    import torch
    import torch.nn.functional as F
    from stable_baselines3 import DQN

    class DQfD(DQN):
        demo_weight: float = 1.0
        """Weight of the margin loss (DQfD's lambda_2, 1 in the paper); fine-tuning may decay it."""

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            self.policy.set_training_mode(True)
            self._update_learning_rate(self.policy.optimizer)
            logged: dict[str, list[float]] = {"loss": [], "td_loss": [], "n_step_loss": [], "margin_loss": []}
            buffer: Any = self.replay_buffer
            for _ in range(gradient_steps):
                batch = buffer.sample(batch_size, env=self._vec_normalize_env)
                with torch.no_grad():
                    next_q = self.q_net_target(batch.next_observations).max(dim=1).values.reshape(-1, 1)
                    target = batch.rewards + (1 - batch.dones) * self.gamma * next_q
                q_values = self.q_net(batch.observations)
                taken = q_values.gather(1, batch.actions.long())
                td = F.smooth_l1_loss(taken, target)
                loss = td
                n_demo = buffer.n_demo
                if n_demo:
                    with torch.no_grad():
                        bootstrap = (
                            self.q_net_target(buffer.demo_tensor("nstep_observations")).max(dim=1).values
                        )
                        n_target = (
                            buffer.demo_tensor("nstep_returns")
                            + (1 - buffer.demo_tensor("nstep_dones"))
                            * buffer.demo_tensor("nstep_discounts")
                            * bootstrap
                        )
                    n_step = F.smooth_l1_loss(taken[:n_demo, 0], n_target)
                    margin = margin_loss(q_values[:n_demo], batch.actions[:n_demo]).mean()
                    loss = loss + n_step + self.demo_weight * margin
                    logged["n_step_loss"].append(n_step.item())
                    logged["margin_loss"].append(margin.item())
                logged["td_loss"].append(td.item())
                logged["loss"].append(loss.item())
                self.policy.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += gradient_steps
            self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
            for key, values in logged.items():
                if values:
                    self.logger.record(f"train/{key}", float(np.mean(values)))

        def sync_target(self) -> None:
            """Copy the Q network into the target network (what DQN does every target_update_interval)."""
            self.q_net_target.load_state_dict(self.q_net.state_dict())

    DQfD.__qualname__ = "DQfD"
    DQfD.__module__ = __name__
    return DQfD


def pretrain_dqfd(model: Any, n_steps: int, batch_size: int, target_every: int, on_step: Any = None) -> None:
    """DQfD's pretraining: `n_steps` gradient steps on the demonstrations alone (the online buffer is still
    empty, so every batch is demonstrations), the target network synced every `target_every` steps.
    `on_step(k)` is told after each chunk how many steps are done."""
    assert model.replay_buffer.size() == 0, "pretraining comes before any online transition"
    done = 0
    while done < n_steps:
        chunk = min(target_every, n_steps - done)
        model.train(gradient_steps=chunk, batch_size=batch_size)
        model.sync_target()
        done += chunk
        if on_step is not None:
            on_step(done)


@functools.cache
def td3_bc_class() -> type:
    """SB3's TD3 whose actor loss adds TD3+BC's term toward the demonstrated actions of each batch."""
    import torch
    import torch.nn.functional as F
    from stable_baselines3 import TD3
    from stable_baselines3.common.utils import polyak_update

    class TD3BC(TD3):
        demo_weight: float = 1.0
        """Weight of the BC term (1 in TD3+BC, against alpha on the normalised Q term); fine-tuning may decay it."""

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            self.policy.set_training_mode(True)
            self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
            logged: dict[str, list[float]] = {"critic_loss": [], "actor_loss": [], "bc_loss": []}
            buffer: Any = self.replay_buffer
            # During the critic warm-up the actor is frozen: the critics and their targets learn alone.
            actor_moves = any(p.requires_grad for p in self.actor.parameters())
            for _ in range(gradient_steps):
                self._n_updates += 1
                batch = buffer.sample(batch_size, env=self._vec_normalize_env)
                with torch.no_grad():
                    noise = batch.actions.clone().normal_(0, self.target_policy_noise)
                    noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                    next_actions = (self.actor_target(batch.next_observations) + noise).clamp(-1, 1)
                    next_q = torch.cat(self.critic_target(batch.next_observations, next_actions), dim=1)
                    target = (
                        batch.rewards
                        + (1 - batch.dones) * self.gamma * next_q.min(dim=1, keepdim=True).values
                    )
                critic_loss = sum(
                    F.mse_loss(q, target) for q in self.critic(batch.observations, batch.actions)
                )
                assert isinstance(critic_loss, torch.Tensor)
                self.critic.optimizer.zero_grad()
                critic_loss.backward()
                self.critic.optimizer.step()
                logged["critic_loss"].append(critic_loss.item())
                if self._n_updates % self.policy_delay != 0:
                    continue
                if actor_moves:
                    actions = self.actor(batch.observations)
                    q = self.critic.q1_forward(batch.observations, actions)
                    scale = TD3_BC_ALPHA / q.abs().mean().detach().clamp(min=1e-6)
                    actor_loss = -scale * q.mean()
                    n_demo = buffer.n_demo
                    if n_demo and self.demo_weight > 0:
                        bc = F.mse_loss(actions[:n_demo], batch.actions[:n_demo])
                        actor_loss = actor_loss + self.demo_weight * bc
                        logged["bc_loss"].append(bc.item())
                    self.actor.optimizer.zero_grad()
                    actor_loss.backward()
                    self.actor.optimizer.step()
                    logged["actor_loss"].append(actor_loss.item())
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)
            self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
            for key, values in logged.items():
                if values:
                    self.logger.record(f"train/{key}", float(np.mean(values)))

    TD3BC.__qualname__ = "TD3BC"
    TD3BC.__module__ = __name__
    return TD3BC


# The class fine-tuning trains each value-based algorithm with; the others train with SB3's own.
TRAINING_CLASSES = {"dqn": dqfd_class, "td3": td3_bc_class}
