"""Fine-tuning pretrained policies with SB3's PPO, SAC, DQN and TD3, guarded against the collapse at the start.

A random critic can drag a good pretrained actor down in the first updates (HumanCompatibleAI/imitation#862,
DLR-RM/stable-baselines3#543; Wolczyk et al., ICML 2024). Three guards, each an option:
- critic warm-up: the value (PPO) or Q (SAC) function learns from rollouts of the frozen pretrained actor
  before the actor moves; those steps count against the budget;
- a KL regulariser toward the pretrained policy on the states just visited (PPO), with a weight that decays
  linearly to zero, applied as extra gradient steps after each PPO update;
- for the off-policy algorithms, a replay buffer seeded with the demonstrations and sampled at a fixed
  demo/online ratio (RLPD, Ball et al. 2023); DQN learns from them with DQfD's losses, after DQfD's pretraining
  on them alone, and TD3 with TD3+BC's (drive.demo_replay).
RL drives episodes from the RL seed range. Training evaluates with `drive eval`'s metrics every `eval_every`
steps on validation seeds, never on the held-out seeds of reports; it keeps the best model (by drive eval's
score among the evaluations at the start's return or above, unless `best_by` says otherwise), checkpoints,
and resumes from the last checkpoint on new RL seeds. With `confirm_episodes`, every checkpoint drives that many
validation episodes once training ends, and the rule chooses again from those.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np

from drive.dataset import DatasetError
from drive.demo_replay import (
    N_STEP,
    TRAINING_CLASSES,
    demo_mix_replay_buffer_class,
    demo_transitions,
    pretrain_dqfd,
)
from drive.envs import ScenarioConfig, crash_replay_of, make_env, make_sb3_vec_env
from drive.evaluate import ROW_FIGURES, validation_row
from drive.policies import (
    ALGORITHMS,
    Algorithm,
    Device,
    Network,
    PolicyError,
    actor_network,
    check_algorithm_fits,
    check_device,
    check_fits,
    check_trained_settings,
    copy_policy,
    load_actor,
    load_model,
    load_replay_buffer,
    make_sb3_logger,
    model_card,
    new_model,
    read_card,
    resolve_device,
    save_policy,
    save_replay_buffer,
    set_training_threads,
)
from drive.rewards import (
    RewardName,
    check_reward_fits,
    check_ttc_penalty_fits,
    paid_rewards_of,
    reward_vec_env,
)
from drive.runs import Progress, Run, RunError, identity, open_run, write_csv
from drive.seeding import SEED_RANGES

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

CURVE_FILE = "curve.csv"
CONFIRMED_FILE = "confirmed.csv"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
BestBy = Literal["return", "score", "score-at-start-return"]

# Rollout sizes per (algorithm, core) where the config leaves them unset. On the batched core PPO steps 256
# envs for 32 steps (rollouts of 8,192 steps, minibatches of 1,024: docs/RESULTS.md times it). The off-policy
# algorithms take SB3's own rhythm, one gradient step per step of all envs: a SAC gradient step on a batch of
# 256 costs about 130 ms here and an env step, the actor's forward pass included, under 1 ms, so fresh data is
# cheap and updates are not (docs/RESULTS.md). On the exact cores each env is a process: 2 of them, PPO
# rollouts of 512 steps.
ROLLOUT_DEFAULTS: dict[tuple[str, str], dict[str, Any]] = {
    ("ppo", "batch"): {"n_envs": 256, "n_steps": 32, "batch_size": 1024},
    ("ppo", "exact"): {"n_envs": 2, "n_steps": 256, "batch_size": 64},
    ("sac", "batch"): {"n_envs": 16, "batch_size": 256, "utd_ratio": 1 / 16},
    ("sac", "exact"): {"n_envs": 2, "batch_size": 64, "utd_ratio": 0.5},
    ("dqn", "batch"): {"n_envs": 16, "batch_size": 256, "utd_ratio": 1 / 16},
    ("dqn", "exact"): {"n_envs": 2, "batch_size": 64, "utd_ratio": 0.5},
    ("td3", "batch"): {"n_envs": 16, "batch_size": 256, "utd_ratio": 1 / 16},
    ("td3", "exact"): {"n_envs": 2, "batch_size": 64, "utd_ratio": 0.5},
}


DEFAULT_CRITIC_WARMUP = 5_000
DEFAULT_PRETRAIN_STEPS = 5_000
# (from a pretrained start, from scratch): DQN's epsilon, TD3's action noise std.
EXPLORATION_DEFAULTS = {"dqn": (0.02, 0.05), "td3": (0.05, 0.1)}
# DQN's target network is synced every this many gradient steps, in pretraining and in RL alike.
TARGET_UPDATE_GRADIENT_STEPS = 500


def check_train_densities(densities: tuple[float, ...], scenario: ScenarioConfig) -> None:
    """Refuse a density mix the batched core cannot split its envs over, in one line."""
    if scenario.sim != "batch":
        raise ValueError("--train-densities splits the batched core's envs: add --sim batch")
    if scenario.vehicles_density is not None:
        raise ValueError("--train-densities replaces --density: pass one of them")
    if not densities or not all(math.isfinite(d) and d > 0 for d in densities):
        raise ValueError(f"train densities {list(densities)}: use positive numbers, e.g. 1,1.75")


def validation_scenario(scenario: ScenarioConfig, eval_density: float | None) -> ScenarioConfig:
    """The training scenario, in the traffic density of the validation evaluations where one is given."""
    return scenario if eval_density is None else scenario.replace(vehicles_density=eval_density)


@dataclass(frozen=True)
class FinetuneConfig:
    """What to fine-tune, with which algorithm and guards, for how many environment steps."""

    algorithm: Algorithm = "ppo"
    """ppo (discrete or continuous), sac or td3 (continuous), dqn (discrete)."""
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    init: Path | None = Path("policies/highway-fast-bc")
    """Pretrained policy folder (BC or DAgger), or None to train from scratch with the same settings."""
    out: Path = Path("policies/highway-fast-ppo-ft")
    """Output folder: model.zip (the best evaluated model), model_card.json, curve.csv, checkpoints/, logs/."""
    total_timesteps: int = 100_000
    """Environment steps (policy decisions, summed over parallel envs), warm-up included."""
    n_envs: int | None = None
    """Parallel environments, in lockstep in one process on the batched core, a process each on the exact
    cores; default 256 (PPO) or 16 (SAC) on the batched core, 2 on the exact cores."""
    seed: int = 0
    """Training seed: network initialisation, sampling, and the RL traffic seeds (2,000,000 + 1,000 x seed)."""
    network: Network = "attention"
    """From scratch on kinematics: attention or mlp (a pretrained policy keeps its own network)."""
    learning_rate: float = 1e-4
    """Adam step size for actor and critic."""
    gamma: float = 0.8
    """Discount factor (highway-env's examples use 0.8: rewards are dense and the horizon short)."""
    reward: RewardName = "highway"
    """What RL optimises: highway (highway-env's reward, comparable with published results) or score (drive's
    score per decision: progress, scaled down by TTC, speeding and, for continuous actions, comfort infractions;
    drive.rewards). Demonstrations in the replay are paid the same reward. Evaluations report highway-env's
    return either way."""
    collision_penalty: float = 0.0
    """Subtracted from the reward of a decision that ends in a collision, on either reward (0: off; replayed
    demonstrations are charged alike). Both rewards charge a crash little more than the decisions it cuts off
    (about 4 at gamma 0.8), while a faster policy earns a few hundredths per decision, so PPO buys speed with
    collisions once the KL pull fades (docs/RESULTS.md)."""
    ttc_penalty: float = 0.0
    """Subtracted from the reward of a decision that does not crash but comes closer to another vehicle than the
    score's TTC threshold (0.95 s of box TTC) in one of its simulation frames, on either reward (0: off; the
    batched core, without demonstrations in the replay, which record no frames). The score fails a whole
    episode's TTC term there, which neither reward charges (drive.rewards)."""
    crash_replay: float = 0.0
    """Share of the training episodes that drive the traffic of a recent training episode that crashed again,
    each crash up to 3 times (0: off; the batched core). Crashes come about once in 2,000 decisions on the
    training traffic; replays put the learner back where it failed (drive.sim.batch.vec_env.CrashReplay)."""
    crash_rewind: int = 0
    """Decisions before the crash that a replay starts from, in the state the crashed episode was in there (0:
    from the episode's spawn). Kinematics observations only: an image stack would start empty part-way."""
    train_densities: tuple[float, ...] | None = None
    """Traffic densities the training envs are split over, in place of the scenario's one (env e drives
    densities[e % k]; the batched core), so that a run meets dense traffic's states while it keeps the training
    traffic's speed (None: the scenario's). Validation drives the scenario's density, or --eval-density."""
    critic_warmup_steps: int | None = None
    """Steps during which only the critic learns, on rollouts of the frozen pretrained actor (0: off);
    default 5,000 (at most half the budget) with a pretrained actor, 0 from scratch and for DQN, whose Q
    network is its policy (DQN warms up with --pretrain-steps)."""
    pretrain_steps: int | None = None
    """DQN: gradient steps of DQfD's pretraining on the demonstrations alone, before the first environment step;
    default 5,000 when demonstrations are replayed, else 0 (pass 0 for an --init whose Q-values already
    learned by TD, such as a fine-tuned DQN)."""
    pretrain_learning_rate: float = 1e-3
    """DQN: Adam step size of DQfD's pretraining, BC's (at 1e-4, 5,000 steps from scratch left the margin loss on
    its plateau and the policy crashing in every validation episode; at 1e-3, in 11%: docs/RESULTS.md)."""
    exploration: float | None = None
    """DQN: the epsilon of epsilon-greedy (from scratch, where it decays from 1 over the first tenth of the
    budget); TD3: the std of its Gaussian action noise. Default 0.02 (DQN) or 0.05 (TD3) from a pretrained start,
    0.05 or 0.1 from scratch."""
    kl_weight: float = 1.0
    """Initial weight of the regulariser (0: off): toward the pretrained policy, for PPO the KL divergence and
    for SAC the squared distance between the two actors' actions on replay states (docs/RESULTS.md says why it
    is on by default); toward the demonstrations in each batch, for DQN DQfD's margin loss and for TD3 TD3+BC's
    squared action error (1 in both papers)."""
    kl_decay_steps: int = 50_000
    """Steps over which the KL weight decays linearly to its final weight."""
    kl_weight_final: float = 0.0
    """Weight the regulariser keeps after its decay: a pull that starts strong and then holds weaker."""
    demo_dataset: Path | None = None
    """SAC, DQN, TD3: demonstrations (LeRobot dataset) that seed the replay buffer (None: the init policy's
    dataset). DQN from --init none with demonstrations is DQfD: pretraining on them, then fine-tuning."""
    demo_ratio: float = 0.5
    """SAC, DQN, TD3: share of each batch drawn from the demonstrations (RLPD's symmetric sampling; 0: off)."""
    n_steps: int | None = None
    """PPO: steps per env per rollout; default 32 on the batched core, 256 on the exact cores."""
    batch_size: int | None = None
    """Minibatch size (PPO) or batch size (SAC, DQN, TD3); default 1,024 (PPO) or 256 (the others) on the
    batched core, 64 on the exact cores."""
    utd_ratio: float | None = None
    """SAC, DQN, TD3: gradient steps per environment step (the update-to-data ratio); default one per step of
    all envs, as SB3 does: 1/16 on the batched core, 1/2 on the exact cores."""
    critic_layer_norm: bool = False
    """SAC, TD3: LayerNorm after every hidden layer of the Q networks (RLPD, Ball et al. 2023), to bound the
    Q-values of actions away from the data; from the continuous DAgger it mended neither the dip after the
    warm-up nor the later fall (docs/RESULTS.md)."""
    eval_every: int = 10_000
    """Evaluate (and checkpoint) every this many environment steps."""
    n_eval_episodes: int = 50
    """Validation episodes per evaluation (seeds no report uses)."""
    confirm_episodes: int = 0
    """Validation episodes every checkpoint drives again once training ends, the first `n_eval_episodes`
    included, for the kept model to be chosen again by `best_by` from those (0: off). On 200 episodes the start's
    return, score-at-start-return's floor, is read to about +-1.7, room enough for a slower policy to pass it;
    docs/RESULTS.md shows kept checkpoints falling below it on 700."""
    n_eval_workers: int = 2
    """Worker processes for the evaluations."""
    eval_density: float | None = None
    """Traffic density of the validation evaluations (default: the training traffic's), so that a run trained on
    denser traffic, where crashes come more often, keeps the checkpoint that drives best on the traffic it is for."""
    best_by: BestBy = "score-at-start-return"
    """Which validation evaluation keeps a model as the best: score-at-start-return (the best score among the
    evaluations whose return is at least the first evaluation's, the start's: a policy that buys score by
    driving slower is not kept), score (drive eval's highway score, zero for an episode with a collision, a
    road departure or no progress; ties broken by return) or return (ties broken by fewer collisions).
    docs/RESULTS.md compares them."""
    overwrite: bool = False
    """Start again, deleting an earlier run at `out`; without it an unfinished run resumes."""
    device: Device = "auto"
    """Where training runs: auto (a CUDA GPU where one is visible, else the CPU), cpu or cuda. Rollouts and
    evaluations drive on the CPU."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        check_algorithm_fits(self.algorithm, self.scenario)
        check_reward_fits(self.reward, self.scenario)
        if not (self.collision_penalty >= 0 and math.isfinite(self.collision_penalty)):
            raise ValueError(f"collision penalty is {self.collision_penalty}: use a value >= 0, e.g. 50")
        check_ttc_penalty_fits(self.ttc_penalty, self.scenario)
        if not 0.0 <= self.crash_replay <= 1.0:
            raise ValueError(f"crash replay is {self.crash_replay}: use a share in [0, 1], e.g. 0.5")
        if self.crash_replay and self.scenario.sim != "batch":
            raise ValueError("--crash-replay replays traffic on the batched core: add --sim batch")
        if self.crash_rewind < 0:
            raise ValueError(f"crash rewind is {self.crash_rewind}: use 0 (from the spawn) or more decisions")
        if self.crash_rewind and not self.crash_replay:
            raise ValueError("--crash-rewind says where crash replays start: add --crash-replay, e.g. 0.5")
        if self.crash_rewind and self.scenario.observation != "kinematics":
            raise ValueError("--crash-rewind starts replays part-way, which an image stack cannot: drop it")
        if self.train_densities is not None:
            check_train_densities(self.train_densities, self.scenario)
        warmup = self.critic_warmup_steps
        value_based = ALGORITHMS[self.algorithm].critic_head is None
        if warmup and value_based:
            raise ValueError(
                f"{self.algorithm.upper()}'s Q network is its policy, with no critic of its own to warm up: "
                "pass --pretrain-steps (DQfD on the demonstrations) instead of --critic-warmup"
            )
        if warmup is None:
            pretrained = self.init is not None and not value_based
            warmup = min(DEFAULT_CRITIC_WARMUP, self.total_timesteps // 2) if pretrained else 0
            object.__setattr__(self, "critic_warmup_steps", warmup)
        dqfd = ALGORITHMS[self.algorithm].dqfd
        if not dqfd and self.pretrain_steps:
            raise ValueError("--pretrain-steps is DQfD's, for DQN: warm up the critic with --critic-warmup")
        if self.pretrain_steps and not self.demo_ratio > 0:
            raise ValueError("DQfD's pretraining learns from demonstrations: pass --demo-ratio above 0")
        if self.pretrain_steps is None:
            replays_demos = dqfd and self.demo_ratio > 0
            object.__setattr__(self, "pretrain_steps", DEFAULT_PRETRAIN_STEPS if replays_demos else 0)
        core = "batch" if self.scenario.sim == "batch" else "exact"
        for name, value in ROLLOUT_DEFAULTS[self.algorithm, core].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma is {self.gamma}: use a discount factor in (0, 1], e.g. 0.8")
        if not self.learning_rate > 0:
            raise ValueError(f"learning rate is {self.learning_rate}: use a positive value, e.g. 1e-4")
        if not self.pretrain_learning_rate > 0:
            raise ValueError(
                f"pretraining learning rate is {self.pretrain_learning_rate}: use a positive value, e.g. 1e-3"
            )
        if self.kl_weight < 0 or self.kl_decay_steps < 1:
            raise ValueError("the KL weight must be >= 0 and its decay at least 1 step")
        if not 0 <= self.kl_weight_final <= self.kl_weight:
            raise ValueError(
                f"final KL weight is {self.kl_weight_final}: use a weight from 0 to the initial "
                f"--kl-weight ({self.kl_weight})"
            )
        if not ALGORITHMS[self.algorithm].off_policy:
            object.__setattr__(self, "demo_ratio", 0.0)  # only a replay buffer replays demonstrations
            object.__setattr__(self, "utd_ratio", None)  # nor has gradient steps per env step
        if self.algorithm in EXPLORATION_DEFAULTS and self.exploration is None:
            started, scratch = EXPLORATION_DEFAULTS[self.algorithm]
            object.__setattr__(self, "exploration", started if self.pretrained_start else scratch)
        if self.exploration is not None and not 0.0 <= self.exploration <= 1.0:
            raise ValueError(f"exploration is {self.exploration}: use a value in [0, 1], e.g. 0.05")
        if self.pretrain_steps < 0:  # type: ignore[operator]
            raise ValueError(f"pretrain steps is {self.pretrain_steps}: use 0 (none) or more")
        if self.confirm_episodes and not self.confirm_episodes > self.n_eval_episodes:
            raise ValueError(
                f"confirm episodes is {self.confirm_episodes}: use 0 (off) or more than the "
                f"{self.n_eval_episodes} episodes of each evaluation (--eval-episodes)"
            )
        for name in ("total_timesteps", "n_envs", "eval_every", "n_eval_episodes", "n_steps", "batch_size"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} is {value}: use at least 1")
        if self.n_envs is not None and self.n_envs > 1_000:  # each training seed's block has 1,000 RL seeds
            raise ValueError(f"{self.n_envs} envs: use at most 1,000")
        if self.train_densities and self.n_envs is not None and self.n_envs < len(self.train_densities):
            raise ValueError(
                f"{self.n_envs} envs cannot drive {len(self.train_densities)} train densities: pass more --envs"
            )
        if self.utd_ratio is not None and not self.utd_ratio > 0:
            raise ValueError(f"update-to-data ratio is {self.utd_ratio}: use a positive value, e.g. 0.25")
        if warmup < 0 or warmup >= self.total_timesteps:
            raise ValueError(
                f"critic warm-up of {warmup} steps must be >= 0 and below the {self.total_timesteps}-step budget"
            )
        if warmup and self.init is None:
            raise ValueError(
                "critic warm-up needs a pretrained actor: pass --critic-warmup 0 with --init none"
            )
        if not 0.0 <= self.demo_ratio < 1.0:
            raise ValueError(f"demo ratio is {self.demo_ratio}: use a share in [0, 1)")
        if self.ttc_penalty and self.demo_ratio > 0:
            raise ValueError(
                "--ttc-penalty charges simulation frames, which demonstrations do not record: use --demo-ratio 0"
            )
        if self.critic_layer_norm and not ALGORITHMS[self.algorithm].has_q_networks:
            raise ValueError(
                f"--critic-layer-norm normalises the Q networks of SAC and TD3; {self.algorithm.upper()} has "
                "none: leave it out"
            )
        if self.best_by not in get_args(BestBy):
            raise ValueError(f"best_by {self.best_by!r}: use {', '.join(get_args(BestBy))}")
        if self.eval_density is not None and not (math.isfinite(self.eval_density) and self.eval_density > 0):
            raise ValueError(f"eval density is {self.eval_density}: use a positive number, e.g. 1.0")
        check_device(self.device)

    @property
    def validation_scenario(self) -> ScenarioConfig:
        """The scenario the validation evaluations drive in."""
        return validation_scenario(self.scenario, self.eval_density)

    @property
    def pretrained_start(self) -> bool:
        """RL starts from a pretrained policy: an --init, or DQfD's pretraining on the demonstrations."""
        return self.init is not None or bool(self.pretrain_steps)

    @property
    def train_schedule(self) -> tuple[int, int]:
        """Off-policy: (steps of all envs between updates, gradient steps per update) for `utd_ratio`."""
        per_env_step = self.utd_ratio * self.n_envs  # type: ignore[operator]
        if per_env_step >= 1:
            return 1, round(per_env_step)
        return round(1 / per_env_step), 1

    @property
    def pays_other_reward(self) -> bool:
        """Whether RL is paid other than highway-env's own reward (demonstrations then need relabelling)."""
        return self.reward != "highway" or self.collision_penalty > 0 or self.ttc_penalty > 0

    def identity(self) -> dict[str, Any]:
        return identity(self, ("overwrite", "progress", "n_eval_workers", "device"))


@dataclass(frozen=True)
class FinetuneResult:
    out: Path
    curve: list[dict[str, Any]]
    """The validation evaluations during training, in order."""
    confirmed: list[dict[str, Any]]
    """The same checkpoints on `confirm_episodes` validation episodes (empty without them)."""
    best: dict[str, Any]
    """The evaluation (or confirmation) of the model kept."""


def __getattr__(name: str) -> Any:
    # SAC zips saved before drive.demo_replay existed name the demo buffer as drive.finetune's.
    if name == "DemoMixReplayBuffer":
        return demo_mix_replay_buffer_class()
    raise AttributeError(f"module 'drive.finetune' has no attribute {name!r}")


# --------------------------------------------------------------------------------------------- guards


def _actor_parameters(model: Any, algorithm: Algorithm) -> list[torch.nn.Parameter]:
    from stable_baselines3.common.policies import ActorCriticPolicy

    policy = actor_network(model, algorithm)
    if not isinstance(policy, ActorCriticPolicy):  # an actor of its own (SAC)
        return list(policy.parameters())
    # An actor-critic policy: its actor is the policy head, the action net and the features it reads.
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
    if hasattr(policy, "log_std"):
        params.append(policy.log_std)
    if policy.share_features_extractor:
        params += list(policy.features_extractor.parameters())
    else:
        params += list(policy.pi_features_extractor.parameters())
    return params


def _set_actor_frozen(model: Any, algorithm: Algorithm, frozen: bool) -> None:
    for parameter in _actor_parameters(model, algorithm):
        parameter.requires_grad_(not frozen)


def _callbacks(config: FinetuneConfig, reference: Any, run: Run, bar: Any, network: Network) -> Any:
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    pull = ALGORITHMS[config.algorithm].pull

    class Guard(BaseCallback):
        """Progress, the regulariser toward the pretrained policy, and the periodic evaluations with checkpoints."""

        def _on_step(self) -> bool:
            bar.update(self.num_timesteps - bar.n)
            if pull in ("demo_margin", "demo_bc"):  # the model's own train() weighs its demonstration term
                self.model.demo_weight = _kl_weight(config, self.num_timesteps)  # type: ignore[attr-defined]
            if pull == "action_distance" and reference is not None:
                # As many pull steps as the update after this env step makes gradient steps.
                train_every, gradient_steps = config.train_schedule
                if self.n_calls % train_every == 0:
                    for _ in range(gradient_steps):
                        self._pull_actor_actions()
            if self.num_timesteps >= run.state["next_eval"]:
                _evaluate_now(config, self.model, run, network)
                _show_last_evaluation(bar, run)
            return True

        def _pull_actor_actions(self) -> None:
            """One extra actor step on replay states toward the pretrained actor's actions (a BC term, as in
            TD3+BC). For SAC a KL to the BC actor, whose stds are tiny, would fight its entropy target."""
            weight = _kl_weight(config, self.num_timesteps)
            model: Any = self.model
            actor, buffer = model.actor, model.replay_buffer
            if weight <= 0 or buffer.size() == 0 or not any(p.requires_grad for p in actor.parameters()):
                return
            states = buffer.sample(config.batch_size, env=model._vec_normalize_env).observations
            with torch.no_grad():
                target = reference.actor._predict(states, deterministic=True)
            loss = weight * ((actor._predict(states, deterministic=True) - target) ** 2).sum(dim=1).mean()
            actor.optimizer.zero_grad()
            loss.backward()
            actor.optimizer.step()
            self.logger.record("finetune/kl_weight", weight)
            self.logger.record("finetune/bc_loss", float(loss.detach()))

        def _on_rollout_end(self) -> None:
            actor_moves = any(p.requires_grad for p in _actor_parameters(self.model, config.algorithm))
            # During the critic warm-up the actor is frozen: nothing to regularise.
            if (
                pull == "kl"
                and reference is not None
                and actor_moves
                and _kl_weight(config, self.num_timesteps) > 0
            ):
                self._states = self.model.rollout_buffer.observations.copy()  # type: ignore[attr-defined]

        def _on_rollout_start(self) -> None:
            states = getattr(self, "_states", None)
            if states is None:
                return
            weight = _kl_weight(config, self.num_timesteps)
            policy: Any = self.model.policy
            flat = torch.as_tensor(states.reshape(-1, *states.shape[2:])).to(policy.device)
            order = torch.randperm(len(flat))
            losses = []
            size = config.batch_size
            assert size is not None  # settled by the config
            for begin in range(0, len(flat), size):
                batch = flat[order[begin : begin + size]]
                with torch.no_grad():
                    target = reference.policy.get_distribution(batch).distribution
                current = policy.get_distribution(batch).distribution
                loss = (
                    weight
                    * torch.distributions.kl_divergence(target, current).reshape(len(batch), -1).sum(1).mean()
                )
                policy.optimizer.zero_grad()
                loss.backward()
                policy.optimizer.step()
                losses.append(float(loss.detach()))
            self.logger.record("finetune/kl_weight", weight)
            self.logger.record("finetune/kl_loss", float(np.mean(losses)))
            self._states = None

    return Guard()


def _kl_weight(config: FinetuneConfig, step: int) -> float:
    left = max(0.0, 1.0 - step / config.kl_decay_steps)
    return config.kl_weight_final + (config.kl_weight - config.kl_weight_final) * left


# ----------------------------------------------------------------------------------------- evaluation


def best_of(curve: list[dict[str, Any]], best_by: BestBy) -> dict[str, Any]:
    """The validation evaluation that `best_by` keeps, from a run's curve (its evaluations in order)."""
    if best_by == "return":
        return max(curve, key=lambda row: (row["return_mean"], -row["collision_rate"]))
    if best_by == "score-at-start-return":  # the first evaluation, the start, always qualifies
        curve = [row for row in curve if row["return_mean"] >= curve[0]["return_mean"]]
    return max(curve, key=lambda row: (row["score"], row["return_mean"]))


def _checkpoint(out: Path, step: int) -> Path:
    return out / "checkpoints" / f"step-{step}"


def _evaluate_now(config: FinetuneConfig, model: Any, run: Run, network: Network) -> None:
    """Evaluate the current model on validation seeds; checkpoint it; keep it if it is the best so far."""
    out, state = run.work, run.state
    step = int(model.num_timesteps)
    checkpoint = _checkpoint(out, step)
    card = model_card(
        "finetune-checkpoint",
        model,
        config.scenario,
        config.algorithm,
        network,
        init=str(config.init) if config.init else None,
        step=step,
        training=config.identity(),
    )
    save_policy(model, checkpoint, card)
    row = {
        "step": step,
        **validation_row(
            config.validation_scenario,
            checkpoint,
            n_episodes=config.n_eval_episodes,
            n_workers=config.n_eval_workers,
            reference_cache=out / "reference-distances.json",
        ),
    }
    for key in ROW_FIGURES:
        model.logger.record(f"eval/{key}", row[key])
    model.logger.dump(step=step)
    state["curve"].append(row)
    if best_of(state["curve"], config.best_by) is row:
        state["best"] = row
        copy_policy(checkpoint, out / "best")
    state["next_eval"] = step + config.eval_every
    state["last_checkpoint"] = str(checkpoint)
    replay = crash_replay_of(model.env)
    if replay is not None:
        state["crash_replay"] = replay.state_dict()
        counts = replay.counts
        logger.log(
            logging.DEBUG if config.progress else logging.INFO,
            "crash replay: %d of %d training episodes so far were replays, %d of them crashed again "
            "(fresh episodes: %d crashed)",
            counts["replayed"],
            counts["replayed"] + counts["fresh"],
            counts["replayed_crashed"],
            counts["fresh_crashed"],
        )
    if ALGORITHMS[config.algorithm].off_policy:
        save_replay_buffer(model, out / "checkpoints" / REPLAY_BUFFER_FILE)
    write_csv(out / CURVE_FILE, state["curve"])
    run.save()
    # The progress bar shows the last evaluation; without one, each is a log line.
    logger.log(
        logging.DEBUG if config.progress else logging.INFO,
        "step %d: return %.2f, collisions %.1f%%",
        step,
        row["return_mean"],
        100 * row["collision_rate"],
    )


def _confirm(config: FinetuneConfig, run: Run) -> None:
    """Drive every checkpoint on the first `confirm_episodes` validation seeds and keep the best by `best_by`
    among those figures; a killed confirmation resumes after the last checkpoint it finished."""
    out, state = run.work, run.state
    confirmed = state.setdefault("confirmed", [])
    bar = Progress(
        total=len(state["curve"]),
        initial=len(confirmed),
        desc=f"checkpoints on {config.confirm_episodes} episodes",
        unit="checkpoints",
        disable=not config.progress,
        dynamic_ncols=True,
    )
    for row in state["curve"][len(confirmed) :]:
        checkpoint = _checkpoint(out, row["step"])
        confirmed.append(
            {
                "step": row["step"],
                **validation_row(
                    config.validation_scenario,
                    checkpoint,
                    n_episodes=config.confirm_episodes,
                    n_workers=config.n_eval_workers,
                    reference_cache=out / "reference-distances.json",
                    report="confirm",
                ),
            }
        )
        write_csv(out / CONFIRMED_FILE, confirmed)
        run.save()
        bar.update()
    bar.close()
    best = best_of(confirmed, config.best_by)
    if best["step"] != state["best"]["step"]:
        logger.info(
            "on %d validation episodes the kept checkpoint is step %d (on %d: step %d)",
            config.confirm_episodes,
            best["step"],
            config.n_eval_episodes,
            state["best"]["step"],
        )
    state["best"] = best
    copy_policy(_checkpoint(out, best["step"]), out / "best")
    run.save()


def _show_last_evaluation(bar: Any, run: Run) -> None:
    row = run.state["curve"][-1]
    bar.set_postfix_str(
        f"val return {row['return_mean']:.2f}, collisions {100 * row['collision_rate']:.1f}%", refresh=False
    )


# ------------------------------------------------------------------------------------------- training


def _vec_env(config: FinetuneConfig) -> Any:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    n_envs = config.n_envs
    assert n_envs is not None  # settled by the config
    if config.scenario.sim == "batch":  # all envs in lockstep in this process; the same episodes
        venv = make_sb3_vec_env(
            config.scenario,
            n_envs,
            config.crash_replay,
            replay_seed=config.seed,
            crash_rewind=config.crash_rewind,
            densities=config.train_densities,
        )
    else:
        venv = make_vec_env(
            functools.partial(make_env, config.scenario),
            n_envs=n_envs,
            vec_env_cls=SubprocVecEnv if n_envs > 1 else DummyVecEnv,
            vec_env_kwargs={"start_method": "spawn"} if n_envs > 1 else None,
        )
    venv = reward_vec_env(venv, config.scenario, config.reward, config.collision_penalty, config.ttc_penalty)
    # SB3 logs the episodes' returns in the reward RL optimises (make_vec_env's Monitors: highway-env's).
    return VecMonitor(venv) if config.scenario.sim == "batch" or config.pays_other_reward else venv


def _seed_episodes(model: Any, config: FinetuneConfig) -> None:
    """Seed the next episodes from the RL range, 1,000 seeds per training seed.

    SB3 seeds the environments with the algorithm's own seed when it builds or loads a model, which would
    start RL on the demonstrations' seeds. A resume takes the next seeds of its block (by the step it
    resumes at) rather than replaying the run's first episodes."""
    checkpoints_behind = int(model.num_timesteps) // max(config.eval_every, 1)
    n_envs = model.env.num_envs
    # n_envs seeds per checkpoint, wrapping within the block so no run reaches into the next seed's.
    offset = (n_envs * checkpoints_behind) % (1_000 - n_envs + 1)
    model.env.seed(SEED_RANGES["rl"].start + 1_000 * config.seed + offset)


def _ppo_kwargs(config: FinetuneConfig, action_space: Any) -> dict[str, Any]:
    return {
        "learning_rate": config.learning_rate,
        "gamma": config.gamma,
        "n_steps": config.n_steps,
        "batch_size": config.batch_size,
        "n_epochs": 10,
        "ent_coef": 0.0,
    }


def _off_policy_kwargs(config: FinetuneConfig) -> dict[str, Any]:
    return {
        "learning_rate": config.learning_rate,
        "gamma": config.gamma,
        "batch_size": config.batch_size,
        "train_freq": (config.train_schedule[0], "step"),
        "gradient_steps": config.train_schedule[1],
        "buffer_size": max(config.total_timesteps, 1_000),
        # From scratch an off-policy learner first explores for 1,000 steps; a pretrained policy drives from the
        # first step, and the critic warm-up or DQfD's pretraining takes the place of those steps.
        "learning_starts": 0 if config.pretrained_start else 1_000,
        "replay_buffer_class": demo_mix_replay_buffer_class(),
    }


def _sac_kwargs(config: FinetuneConfig, action_space: Any) -> dict[str, Any]:
    return {**_off_policy_kwargs(config), "ent_coef": "auto_0.01" if config.init is not None else "auto"}


def _dqn_kwargs(config: FinetuneConfig, action_space: Any) -> dict[str, Any]:
    epsilon = config.exploration
    return {
        **_off_policy_kwargs(config),
        # SB3 counts the target update in env steps: this many make TARGET_UPDATE_GRADIENT_STEPS gradient steps.
        "target_update_interval": round(TARGET_UPDATE_GRADIENT_STEPS / config.utd_ratio),  # type: ignore[operator]
        # A pretrained Q network explores a little from the start; from scratch epsilon decays from 1.
        "exploration_initial_eps": epsilon if config.pretrained_start else 1.0,
        "exploration_final_eps": epsilon,
        "exploration_fraction": 0.1,
    }


def _td3_kwargs(config: FinetuneConfig, action_space: Any) -> dict[str, Any]:
    from stable_baselines3.common.noise import NormalActionNoise

    shape = action_space.shape
    return {
        **_off_policy_kwargs(config),
        "action_noise": NormalActionNoise(np.zeros(shape), np.full(shape, config.exploration)),
    }


# Each algorithm's SB3 settings for fine-tuning, from the config and the env's action space (the rest of what it
# is lives in drive.policies.ALGORITHMS).
ALGORITHM_KWARGS: dict[str, Callable[[FinetuneConfig, Any], dict[str, Any]]] = {
    "ppo": _ppo_kwargs,
    "sac": _sac_kwargs,
    "dqn": _dqn_kwargs,
    "td3": _td3_kwargs,
}


def _check_init(config: FinetuneConfig, pretrained: Any, env: Any) -> None:
    assert config.init is not None
    trained_for = read_card(config.init).get("algorithm", "ppo")
    if trained_for != config.algorithm:
        raise PolicyError(
            f"{config.init} is a {trained_for.upper()} policy ({pretrained.action_space}) and cannot start "
            f"{config.algorithm.upper()} on {env.action_space}: train BC --for {config.algorithm}"
        )
    check_fits(pretrained, env, str(config.init), "fine-tune it on the scenario it was trained for")
    check_trained_settings(config.init, config.scenario)


def _demonstrations(
    config: FinetuneConfig, action_space: Any
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The transitions an off-policy model's replay buffer is seeded with (from the init card's dataset by
    default), and what the model card records of them."""
    recorded = read_card(Path(config.init)).get("dataset", {}).get("path") if config.init else None
    source = config.demo_dataset or recorded
    if not source or not Path(source).is_dir():
        # A card records its dataset's path as given at training time, often relative to another folder.
        given_by = "--demo-dataset" if config.demo_dataset else "the init card"
        where = f" (looked for {source}, from {given_by})" if source else ""
        raise DatasetError(
            f"the demo buffer needs demonstrations{where}: pass --demo-dataset, or --demo-ratio 0"
        )
    n_step = N_STEP if ALGORITHMS[config.algorithm].dqfd else 1
    relabel = (
        functools.partial(
            paid_rewards_of,
            scenario=config.scenario,
            reward=config.reward,
            collision_penalty=config.collision_penalty,
        )
        if config.pays_other_reward
        else None
    )
    return demo_transitions(Path(source), config.algorithm, action_space, config.gamma, n_step, relabel)


def _network(config: FinetuneConfig, init_card: dict[str, Any]) -> Network:
    """A pretrained policy keeps its own network; from scratch, the one asked for."""
    return (init_card.get("network") or "attention") if config.init is not None else config.network


def _resume_or_build(config: FinetuneConfig, run: Run, env: Any, pretrained: Any, network: Network) -> Any:
    """The model at the run's last checkpoint, or a new one that starts from the pretrained actor's weights."""
    checkpoints = run.work / "checkpoints"
    model_class = TRAINING_CLASSES[config.algorithm]() if config.algorithm in TRAINING_CLASSES else None
    if run.state["last_checkpoint"]:
        checkpoint = Path(run.state["last_checkpoint"])
        model = load_model(checkpoint, resolve_device(config.device), env=env, model_class=model_class)
        if ALGORITHMS[config.algorithm].off_policy and (checkpoints / REPLAY_BUFFER_FILE).is_file():
            load_replay_buffer(model, checkpoints / REPLAY_BUFFER_FILE)
        logger.info("resuming %s at step %d", run.out, model.num_timesteps)
        return model
    model = new_model(
        config.scenario,
        config.algorithm,
        env,
        seed=config.seed,
        network=network,
        device=resolve_device(config.device),
        model_class=model_class,
        critic_layer_norm=config.critic_layer_norm,
        **ALGORITHM_KWARGS[config.algorithm](config, env.action_space),
    )
    if pretrained is not None:
        load_actor(model, config.algorithm, actor_network(pretrained, config.algorithm).state_dict())
    return model


def _pretrain(config: FinetuneConfig, model: Any) -> None:
    """DQfD's pretraining on the demonstrations, at its own learning rate, with its own progress bar."""
    from stable_baselines3.common.utils import ConstantSchedule

    steps = config.pretrain_steps or 0
    bar = Progress(
        total=steps, desc="dqfd pretraining", unit="step", disable=not config.progress, dynamic_ncols=True
    )
    batch_size = config.batch_size
    assert batch_size is not None  # settled by the config
    schedule = model.lr_schedule  # SB3 sets the optimizer's step size from it before every update
    model.lr_schedule = ConstantSchedule(config.pretrain_learning_rate)
    pretrain_dqfd(
        model, steps, batch_size, TARGET_UPDATE_GRADIENT_STEPS, lambda done: bar.update(done - bar.n)
    )
    model.lr_schedule = schedule
    bar.close()


def finetune(config: FinetuneConfig) -> FinetuneResult:
    """Fine-tune (or train from scratch) and save the best evaluated model to `config.out`."""
    init_card = read_card(Path(config.init)) if config.init is not None else {}
    set_training_threads()
    # Every input is checked before the output folder is opened, so a wrong one writes nothing.
    probe = make_env(config.scenario)
    try:
        pretrained = None
        if config.init is not None:
            pretrained = load_model(Path(config.init))
            _check_init(config, pretrained, probe)
        demos = None
        if ALGORITHMS[config.algorithm].off_policy and config.demo_ratio > 0:
            demos = _demonstrations(config, probe.action_space)
    finally:
        probe.close()
    inputs = tuple(Path(p) for p in (config.init, config.demo_dataset) if p is not None)
    run = open_run(
        config.out,
        "finetune",
        config.identity(),
        defaults=FinetuneConfig().identity(),
        overwrite=config.overwrite,
        inputs=inputs,
        what="a fine-tuning run",
    )
    run.state = {"curve": [], "next_eval": 0, "best": None, "last_checkpoint": None, **run.state}
    out, state = run.work, run.state
    env = _vec_env(config)
    resuming = bool(state["last_checkpoint"])
    network = _network(config, init_card)
    model = _resume_or_build(config, run, env, pretrained, network)
    if demos is not None:
        model.replay_buffer.demos, model.replay_buffer.demo_ratio = demos[0], config.demo_ratio
    _seed_episodes(model, config)
    replay = crash_replay_of(model.env)
    if replay is not None and "crash_replay" in state:
        try:
            replay.load_state_dict(state["crash_replay"])
        except (KeyError, TypeError, ValueError) as error:
            raise RunError(
                f"{run.out}: its saved crash replay is unreadable ({error!r}): pass --overwrite to start again"
            ) from error
    model.set_logger(make_sb3_logger(out / "logs"))
    if not resuming and config.pretrain_steps:  # a checkpoint comes after the pretraining
        _pretrain(config, model)
    pulls_toward_init = ALGORITHMS[config.algorithm].pull in ("kl", "action_distance")
    reference = (
        load_model(Path(config.init), str(model.device))
        if config.init is not None and config.kl_weight > 0 and pulls_toward_init
        else None
    )
    bar = Progress(
        total=config.total_timesteps,
        initial=int(model.num_timesteps),
        desc=f"{config.algorithm} steps",
        unit="step",
        disable=not config.progress,
        dynamic_ncols=True,
    )
    callback = _callbacks(config, reference, run, bar, network)
    start = time.perf_counter()
    if model.num_timesteps == 0:
        # Step 0: the pretrained policy's own level, the no-collapse baseline.
        _evaluate_now(config, model, run, network)
    _show_last_evaluation(bar, run)
    warmup_left = (
        max(0, (config.critic_warmup_steps or 0) - int(model.num_timesteps)) if config.init is not None else 0
    )
    if warmup_left:
        _set_actor_frozen(model, config.algorithm, True)
        model.learn(warmup_left, callback=callback, reset_num_timesteps=False)
        _set_actor_frozen(model, config.algorithm, False)
    remaining = config.total_timesteps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(remaining, callback=callback, reset_num_timesteps=False)
    if state["curve"][-1]["step"] != model.num_timesteps:
        _evaluate_now(config, model, run, network)
    bar.close()
    env.close()
    if config.confirm_episodes:
        _confirm(config, run)
    card = model_card(
        "finetune",
        model,
        config.scenario,
        config.algorithm,
        network,
        init=str(config.init) if config.init else None,
        best=state["best"],
        curve=state["curve"],
        confirmed=state.get("confirmed", []),
        training={**config.identity(), "seconds_this_session": time.perf_counter() - start},
        # What it imitated: the init policy's demonstrations, else those DQfD pretrained on.
        dataset=init_card.get("dataset") if config.init else (demos[1] if demos else None),
    )
    copy_policy(out / "best", run.out, card)
    run.finish()
    return FinetuneResult(
        out=run.out, curve=state["curve"], confirmed=state.get("confirmed", []), best=state["best"]
    )
