"""Behavioural cloning: training the SB3 policy object itself on a LeRobot dataset.

Loss = negative log-likelihood of the expert's actions + a small entropy bonus (as imitation's
`algorithms/bc.py`), on PPO's `ActorCriticPolicy` (discrete or continuous) or SAC's actor; for the networks
that do not define a likelihood, DQfD's large-margin loss on DQN's Q-values and the squared action error of
TD3's deterministic actor. The result is an SB3 zip that the algorithm's `load` opens. `fit_policy` is the
training loop DAgger reuses.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drive.dataset import DatasetError, Demonstrations, load_demonstrations, provenance_of
from drive.demo_replay import margin_loss
from drive.envs import ScenarioConfig, make_env
from drive.experts.scene import AFFORDANCES, Scene
from drive.policies import (
    ALGORITHMS,
    MODEL_FILE,
    Algorithm,
    Device,
    Network,
    PolicyError,
    actor_network,
    check_algorithm_fits,
    check_device,
    check_fits,
    load_actor,
    load_model,
    make_sb3_logger,
    model_card,
    network_name,
    new_model,
    resolve_device,
    save_policy,
    set_training_threads,
)
from drive.runs import Progress, identity, open_run, write_atomically

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

CHECKPOINT_FILE = "bc-checkpoint.pt"
TRAIN_PROBE_FRAMES = 2048


@dataclass(frozen=True)
class FitConfig:
    """How the policy is fitted to (observation, action) pairs."""

    n_epochs: int = 200
    """Most passes over the training episodes; early stopping usually ends sooner."""
    batch_size: int = 64
    """Samples per gradient step. Gradient steps are what BC's attention network needs: on 200 rule episodes,
    60 epochs at 64 reached 0.88 validation accuracy, at 256 0.80 (docs/RESULTS.md)."""
    learning_rate: float = 1e-3
    """Adam step size."""
    ent_weight: float = 1e-3
    """Weight of the entropy bonus (imitation's default)."""
    l2_weight: float = 0.0
    """Weight of the L2 penalty on the weights."""
    class_balance: float = 0.0
    """Discrete actions: weight each sample by its label's training frequency to the power -class_balance
    (0: plain likelihood, 1: every action counts alike), so that rare decisions such as lane changes weigh
    in the loss more than their share of the frames."""
    prior_correction: bool = True
    """Discrete policies with action probabilities (not DQN's Q-values) fitted to labels (not distillation
    targets) with class balance: fit the action logits less class_balance · log(label count), so that the saved
    policy decides by the labels' own frequencies while the loss still weighs rare labels up (logit adjustment,
    Menon et al. 2021). Without it the balanced fit leans towards the rare actions and weaves: a camera DAgger
    crashed in 5.0% of 1,000 held-out episodes at 92.3% autonomy, and with the correction applied to it 1.6% at
    97.1% (docs/RESULTS.md)."""
    start_weight: float = 1.0
    """Loss weight of each episode's first `start_decisions` frames against the others' 1: the learners' crashes
    come early, where the traffic spawns close around the ego and the rule changes lane three times as often,
    while the aggregate weighs every frame alike. At 3 it did not measurably lower DAgger's crashes (docs/RESULTS.md)."""
    start_decisions: int = 10
    """How many of each episode's first decisions `start_weight` weighs (highway-fast decides once a second)."""
    val_fraction: float = 0.1
    """Share of episodes held out for validation (split by episode, never by frame)."""
    patience: int = 10
    """Epochs without a better validation loss before stopping; the best weights are kept."""
    lr_drops: int = 0
    """Times a stall of `patience` epochs divides the learning rate by 10 and training goes on from the best
    weights, before the next stall stops it (a constant rate stops where its step size leaves the loss noisy)."""
    augment: bool = True
    """Image observations only: random shifts of up to 4 pixels and brightness jitter."""
    affordance_weight: float = 0.0
    """Image observations only: weight of an auxiliary loss that teaches the image features to read each lane's
    leader and follower gaps and closing speeds (`drive.experts.scene.AFFORDANCES`, from the kinematics view of
    every frame); labels alone leave PilotNet on the majority action for tens of epochs (docs/RESULTS.md)."""
    seed: int = 0
    """Seed of the initial weights, the split, the shuffling and the augmentation."""

    def __post_init__(self) -> None:
        if self.n_epochs < 1 or self.batch_size < 1 or self.patience < 1:
            raise ValueError("epochs, batch size and patience must be at least 1")
        if not (math.isfinite(self.start_weight) and self.start_weight > 0):
            raise ValueError(
                f"start weight is {self.start_weight}: use a positive value (1 weighs every frame alike)"
            )
        if self.start_decisions < 1:
            raise ValueError(f"start decisions is {self.start_decisions}: use 1 or more")
        if self.lr_drops < 0:
            raise ValueError(f"lr drops is {self.lr_drops}: use 0 (stop at the first stall) or more")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val fraction is {self.val_fraction}: use a value between 0 and 1, e.g. 0.1")
        if not 0.0 <= self.class_balance <= 1.0:
            raise ValueError(
                f"class balance is {self.class_balance}: use a value from 0 (off) to 1 (fully balanced)"
            )
        if self.ent_weight < 0 or self.l2_weight < 0 or self.affordance_weight < 0:
            raise ValueError("entropy, L2 and affordance weights must be >= 0")
        if self.learning_rate <= 0:
            raise ValueError(f"learning rate is {self.learning_rate}: use a positive value, e.g. 1e-3")


@dataclass(frozen=True)
class BCConfig:
    """Which dataset trains which kind of policy, and where it goes."""

    dataset: Path = Path("datasets/highway-fast-rule")
    """LeRobot dataset written by `drive collect` (or DAgger)."""
    out: Path = Path("policies/highway-fast-bc")
    """Policy folder: model.zip, model_card.json, logs/ (CSV, TensorBoard)."""
    algorithm: Algorithm = "ppo"
    """Policy class to train: ppo (ActorCriticPolicy, discrete or continuous), sac or td3 (actor; continuous),
    or dqn (Q network; discrete), each for `drive finetune` of the same algorithm."""
    network: Network = "attention"
    """Kinematics network: attention (ego-attention over vehicle rows) or mlp (flattened rows); images use PilotNet."""
    teacher: Path | None = None
    """Distillation: a discrete kinematics policy whose action probabilities, on the kinematics view of each
    recorded frame, are the targets instead of the expert's labels (as Roach and learning-by-cheating train
    camera policies)."""
    fit: FitConfig = field(default_factory=FitConfig)
    ensemble: int | None = None
    """Members fitted before the policy (discrete PPO policies): from seeds `fit.seed` on, on the same split, and
    the saved policy is one more network fitted to their mean action probabilities. One fit's crashes depend on its
    seed as well as its demonstrations: with five members, five demonstration sets' policies crash within 0.4
    points of each other, where single fits spread 3.8 points (docs/RESULTS.md). None: 5 on kinematics, 1 on
    images (where one fit takes tens of minutes) and wherever the targets are not the labels' probabilities; 1
    fits the policy to the labels."""
    overwrite: bool = False
    """Replace an existing policy at `out`."""
    resume: bool = False
    """Continue an interrupted training from its last epoch checkpoint."""
    device: Device = "auto"
    """Where training runs: auto (a CUDA GPU where one is visible, else the CPU), cpu or cuda. Rollouts and
    evaluations drive on the CPU."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"--for {self.algorithm!r}: use one of {', '.join(ALGORITHMS)}")
        if self.overwrite and self.resume:
            raise ValueError("--resume and --overwrite contradict each other: pick one")
        if self.teacher is not None and ALGORITHMS[self.algorithm].bc_loss != "likelihood":
            raise ValueError(
                f"--teacher distils action probabilities into PPO's policy: {self.algorithm.upper()}'s has none, "
                "so drop --for or --teacher"
            )
        if self.ensemble is not None and self.ensemble < 1:
            raise ValueError(f"ensemble is {self.ensemble}: use 1 (no members) or more, e.g. 5")
        if (self.ensemble or 1) > 1 and self.teacher is not None:
            raise ValueError("--ensemble and --teacher each give the targets to fit: pick one")
        if (self.ensemble or 1) > 1 and ALGORITHMS[self.algorithm].bc_loss != "likelihood":
            raise ValueError(
                f"--ensemble distils action probabilities into PPO's policy: {self.algorithm.upper()}'s has none, "
                "so drop --for or --ensemble"
            )
        check_device(self.device)

    def identity(self) -> dict[str, Any]:
        """What a resumed training must share with the one it continues."""
        return identity(self, ("out", "overwrite", "resume", "progress", "device"))


# A run recorded before a setting existed ran as that setting's default does, save where the setting came in with a
# default other than the old behaviour: fits before the prior correction had none.
FIT_BEFORE_RECORDED = {"prior_correction": False}


def recorded_defaults(identity: dict[str, Any]) -> dict[str, Any]:
    """`identity` (a config's, defaults and all) as a run recorded before some of its fit settings existed ran:
    what `open_run` and the pipeline fill a saved record's missing settings from."""
    if "fit" not in identity:
        return identity
    return {**identity, "fit": {**identity["fit"], **FIT_BEFORE_RECORDED}}


@dataclass(frozen=True)
class FitResult:
    epochs: int
    best_epoch: int
    best_val_loss: float
    val_accuracy: float | None
    val_action_mse: float | None
    samples_per_s: float
    seconds: float
    history: list[dict[str, float]]

    def record(self) -> dict[str, Any]:
        """The figures a model card keeps of the fit."""
        return {
            "epochs_run": self.epochs,
            "best_epoch": self.best_epoch,
            "best_val_loss": self.best_val_loss,
            "val_accuracy": self.val_accuracy,
            "val_action_mse": self.val_action_mse,
            "samples_per_s": self.samples_per_s,
            "seconds": self.seconds,
        }


@dataclass(frozen=True)
class BCResult:
    out: Path
    fit: FitResult


def check_demonstrations(
    demos: Demonstrations, scenario: ScenarioConfig, env: Any, algorithm: Algorithm, what: str
) -> None:
    """Raise DatasetError naming the mismatch when the data cannot train this policy."""
    if len(demos.actions) == 0:
        raise DatasetError(f"{what} holds no frames: collect episodes into it first (drive collect)")
    if tuple(demos.observations.shape[1:]) != tuple(env.observation_space.shape):
        raise DatasetError(
            f"{what} has observations of shape {tuple(demos.observations.shape[1:])} but the scenario's are "
            f"{tuple(env.observation_space.shape)}: the dataset's scenario settings do not match"
        )
    discrete = scenario.action == "discrete"
    if discrete != (demos.actions.ndim == 1):
        raise DatasetError(
            f"{what} holds {'continuous' if demos.actions.ndim > 1 else 'discrete'} actions but the scenario "
            f"is {scenario.action}: collect with a matching expert or --action"
        )
    try:
        check_algorithm_fits(algorithm, scenario)
    except PolicyError as error:
        raise PolicyError(f"{what}: {error}") from None
    for name, values in (("observations", demos.observations), ("actions", demos.actions)):
        if np.issubdtype(values.dtype, np.floating) and not np.isfinite(values).all():
            bad = int((~np.isfinite(values)).reshape(len(values), -1).any(axis=1).sum())
            raise DatasetError(
                f"{what} has NaN or infinite {name} in {bad} frames: re-collect those episodes"
            )


def _split(
    episode_index: np.ndarray, val_fraction: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    episodes = np.unique(episode_index)
    if len(episodes) < 2:
        raise DatasetError("validation needs at least 2 episodes: collect more episodes")
    n_val = max(1, round(val_fraction * len(episodes)))
    val_episodes = rng.choice(episodes, size=n_val, replace=False)
    is_val = np.isin(episode_index, val_episodes)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def _augment(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random shifts of up to 4 px (replicate padding) and a brightness change of up to 10%, per sample."""
    import torch

    n, _, w, h = images.shape
    padded = torch.nn.functional.pad(images.float(), (4, 4, 4, 4), mode="replicate")
    dx = torch.randint(0, 9, (n,), generator=generator)
    dy = torch.randint(0, 9, (n,), generator=generator)
    shifted = torch.stack([padded[i, :, dx[i] : dx[i] + w, dy[i] : dy[i] + h] for i in range(n)])
    gain = 1.0 + (torch.rand((n, 1, 1, 1), generator=generator) - 0.5) * 0.2
    return (shifted * gain).clamp(0, 255).to(torch.uint8)


# SAC's actor is a tanh-squashed Gaussian whose std depends on the state. Fitting it by plain likelihood
# fails: each sample can buy down its loss by shrinking its own std, so the mean's gradient weighs the
# samples it already fits most (Seitzer et al. 2022, arXiv 2203.09168). On 200 pursuit episodes that left
# 40x the action error of PPO's state-independent std. drive fits SAC's actor by beta-NLL: each sample's
# Gaussian log-likelihood in the pre-squash space, weighted by its (detached) variance to the power beta.
_BETA_NLL = 0.5
_BC_LOG_STD_MIN = -5.0  # a floor on the std the loss sees, so near-constant actions stay well conditioned
# +-1 has zero density under tanh; demonstrations hold actions on the bounds (full braking).
_SQUASH_EPS = 1e-2


def _nll_terms(
    model: Any, algorithm: Algorithm, obs: torch.Tensor, actions: torch.Tensor, *, for_training: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample log-likelihood of the actions and the policy's entropy (an estimate for SAC).

    For SAC the likelihood is the Gaussian's in the pre-squash space (the tanh Jacobian is a constant of
    the data): beta-weighted with `for_training`, the loss the gradient steps follow; otherwise plain, a
    scale that does not drift as the stds shrink, so validation loss can stop training.
    """
    import torch

    loss = ALGORITHMS[algorithm].bc_loss
    if loss == "likelihood":
        _, log_prob, entropy = actor_network(model, algorithm).evaluate_actions(obs, actions)
        return log_prob, entropy
    actor = actor_network(model, algorithm)
    # Networks without a likelihood: the negated loss stands in for it, and there is no entropy to reward.
    if loss == "margin":
        return -margin_loss(actor(obs), actions), torch.zeros(len(obs), device=obs.device)
    if loss == "squared_error":
        return -((actor(obs) - actions) ** 2).sum(dim=1), torch.zeros(len(obs), device=obs.device)
    mean, log_std, kwargs = actor.get_action_dist_params(obs)
    log_std = log_std.clamp(min=_BC_LOG_STD_MIN)
    pre_squash = torch.atanh(actions.clamp(-1 + _SQUASH_EPS, 1 - _SQUASH_EPS))
    gaussian = torch.distributions.Normal(mean, log_std.exp())
    weight = log_std.detach().mul(2 * _BETA_NLL).exp() if for_training else 1.0  # variance ** beta
    log_prob = (weight * gaussian.log_prob(pre_squash)).sum(dim=1)
    distribution = actor.action_dist.proba_distribution(mean, log_std, **kwargs)
    _, sample_log_prob = distribution.log_prob_from_params(mean, log_std, **kwargs)
    return log_prob, -sample_log_prob


def _soft_nll_terms(
    model: Any,
    algorithm: Algorithm,
    obs: torch.Tensor,
    targets: torch.Tensor,
    logit_shift: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample expected log-likelihood under the target action distributions (one-hot: the labels') of the
    policy's logits (less `logit_shift`, where given), and the policy's own entropy."""
    import torch

    distribution = actor_network(model, algorithm).get_distribution(obs).distribution
    log_probs = (
        distribution.logits
        if logit_shift is None
        else torch.log_softmax(distribution.logits - logit_shift, dim=1)
    )
    return (targets * log_probs).sum(dim=1), distribution.entropy()


def logit_shift(
    actions: np.ndarray, train_idx: np.ndarray, config: FitConfig, n_actions: int
) -> np.ndarray | None:
    """(n_actions,) what the fit takes off the logits so that the class-balanced loss's optimum is the labels' own
    posterior (`FitConfig.prior_correction`), or None where nothing is taken off."""
    if not (config.prior_correction and config.class_balance > 0):
        return None
    return config.class_balance * np.log(np.maximum(_label_counts(actions, train_idx, n_actions), 1.0))


def _label_counts(actions: np.ndarray, train_idx: np.ndarray, n_actions: int) -> np.ndarray:
    """(n_actions,) how many training frames carry each label: what class balance weighs and the correction
    takes back."""
    return np.bincount(actions[train_idx], minlength=n_actions).astype(float)


def _replayed_kinematics(
    demos: Demonstrations, scenario: ScenarioConfig
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Each episode's frame indices and the kinematics observations at those frames: the episode is replayed from
    its seed with its executed actions (the simulation is deterministic, whatever the observation) and must give
    back its recorded rewards."""
    env = make_env(scenario.with_kinematics(sim="auto"))
    try:
        for episode in np.unique(demos.episode_index):
            frames = np.flatnonzero(demos.episode_index == episode)
            obs, _ = env.reset(seed=int(demos.seeds[frames[0]]))
            views = []
            for t in frames:
                views.append(obs)
                action = demos.executed_actions[t]
                obs, reward, *_ = env.step(int(action) if action.ndim == 0 else action)
                if not np.isclose(float(reward), float(demos.rewards[t]), rtol=1e-5, atol=1e-6):
                    raise DatasetError(
                        f"episode {episode} (seed {demos.seeds[t]}) does not replay as recorded at frame {t}: "
                        "the dataset's scenario settings are not those it was collected with"
                    )
            yield frames, np.stack(views)
    finally:
        env.close()


def teacher_targets(demos: Demonstrations, scenario: ScenarioConfig, teacher: Path) -> np.ndarray:
    """(N, actions) probabilities of the teacher's actions at every recorded frame, on the kinematics view of the
    same world."""
    if scenario.action != "discrete":
        raise PolicyError("--teacher distils onto discrete actions: the dataset holds continuous ones")
    model = load_model(teacher)
    env = make_env(scenario.with_kinematics(sim="auto"))
    try:
        check_fits(model, env, str(teacher), "distil from a discrete kinematics policy of this scenario")
    finally:
        env.close()
    targets = np.empty((len(demos.actions), int(model.action_space.n)), dtype=np.float32)
    for frames, views in _replayed_kinematics(demos, scenario):
        targets[frames] = action_probabilities(model, views)
    return targets


def _frames_per_pass(observations: np.ndarray) -> int:
    """Frames per forward pass outside training: fewer for images, whose activations are the larger."""
    return 256 if observations.dtype == np.uint8 else 4096


def action_probabilities(model: Any, observations: np.ndarray) -> np.ndarray:
    """(N, actions) float32 probabilities of a discrete PPO policy's actions at each observation."""
    import torch

    policy = actor_network(model, "ppo")
    policy.set_training_mode(False)
    chunk = _frames_per_pass(observations)
    with torch.no_grad():
        return np.concatenate(
            [
                policy.get_distribution(
                    torch.as_tensor(observations[start : start + chunk], device=model.device)
                )
                .distribution.probs.cpu()
                .numpy()
                for start in range(0, len(observations), chunk)
            ]
        ).astype(np.float32)


def affordance_targets(demos: Demonstrations, scenario: ScenarioConfig) -> np.ndarray:
    """(N, len(AFFORDANCES)) what the kinematics view of each recorded frame says of the lanes around the ego."""
    lanes = scenario.effective_lanes_count
    targets = np.empty((len(demos.actions), len(AFFORDANCES)), dtype=np.float32)
    for frames, views in _replayed_kinematics(demos, scenario):
        targets[frames] = [Scene.from_observation(view, lanes).affordances() for view in views]
    return targets


def fit_affordances(demos: Demonstrations, scenario: ScenarioConfig, fit: FitConfig) -> np.ndarray | None:
    """The affordance targets `fit` asks for, or None; PolicyError where the observation is no image."""
    if not fit.affordance_weight:
        return None
    if scenario.observation != "image":
        raise PolicyError(
            "--affordance-weight teaches image features to read the lanes, and this dataset holds kinematics, "
            "which state them already: drop --affordance-weight"
        )
    return affordance_targets(demos, scenario)


class _AffordanceHead:
    """A linear read-out of the affordances from the features the policy's extractor computed in the same forward
    pass (a hook keeps them), trained beside the policy and not part of it: the saved policy is SB3's own."""

    def __init__(self, network: Any, targets: np.ndarray, train_idx: np.ndarray) -> None:
        import torch

        extractor = network.features_extractor
        self.linear = torch.nn.Linear(extractor.features_dim, targets.shape[1]).to(network.device)
        self.targets = torch.as_tensor(targets)
        # Each affordance weighs alike, whatever its spread on the training frames.
        self.variance = self.targets[train_idx].var(dim=0).clamp_min(1e-3)
        self._features: torch.Tensor | None = None
        self._hook = extractor.register_forward_hook(self._keep)

    def _keep(self, module: Any, inputs: Any, output: torch.Tensor) -> None:
        self._features = output

    def squared_errors(self, batch: np.ndarray) -> torch.Tensor:
        """(batch, affordances) squared errors of the last forward pass, each divided by its training variance."""
        assert self._features is not None, "the policy has not seen this batch"
        target = self.targets[batch].to(self._features.device)
        return (self.linear(self._features) - target) ** 2 / self.variance.to(target.device)

    def close(self) -> None:
        self._hook.remove()


def _deterministic_actions(model: Any, algorithm: Algorithm, obs: torch.Tensor) -> torch.Tensor:
    return actor_network(model, algorithm)._predict(obs, deterministic=True)


def _class_weights(actions: np.ndarray, train_idx: np.ndarray, balance: float) -> torch.Tensor:
    """(N,) loss weight of each sample: its label's training frequency to the power -balance, scaled so
    that the training samples' weights average 1 (all ones when balance is 0)."""
    import torch

    if balance == 0.0:
        return torch.ones(len(actions))
    counts = _label_counts(actions, train_idx, int(actions.max()) + 1)
    per_class = np.where(counts > 0, np.maximum(counts, 1.0) ** -balance, 0.0)
    per_class /= (per_class[actions[train_idx]]).mean()
    return torch.as_tensor(per_class[actions], dtype=torch.float32)


def decision_index(episode_index: np.ndarray) -> np.ndarray:
    """(N,) each frame's position in its episode, for frames in recorded order."""
    n = len(episode_index)
    starts = np.r_[True, episode_index[1:] != episode_index[:-1]]
    return np.arange(n) - np.maximum.accumulate(np.where(starts, np.arange(n), 0))


def _sample_weights(
    actions: np.ndarray,
    episode_index: np.ndarray,
    train_idx: np.ndarray,
    config: FitConfig,
    frame_weights: np.ndarray | None = None,
) -> torch.Tensor:
    """(N,) loss weight of each sample: its class weight (discrete actions) times its start weight times its
    frame weight, scaled so that the training samples' weights average 1."""
    import torch

    discrete = actions.ndim == 1
    weights = _class_weights(actions, train_idx, config.class_balance if discrete else 0.0)
    if config.start_weight == 1.0 and frame_weights is None:
        return weights
    early = decision_index(episode_index) < config.start_decisions
    weights = weights * torch.as_tensor(np.where(early, config.start_weight, 1.0), dtype=torch.float32)
    if frame_weights is not None:
        weights = weights * torch.as_tensor(frame_weights, dtype=torch.float32)
    return weights / weights[torch.as_tensor(train_idx)].mean()


def fit_policy(
    model: Any,
    algorithm: Algorithm,
    observations: np.ndarray,
    actions: np.ndarray,
    episode_index: np.ndarray,
    config: FitConfig,
    *,
    sb3_logger: Any,
    log_prefix: str = "bc",
    checkpoint: Path | None = None,
    progress: bool = True,
    targets: np.ndarray | None = None,
    affordances: np.ndarray | None = None,
    frame_weights: np.ndarray | None = None,
    split_seed: int | None = None,
) -> FitResult:
    """Fit the model's policy to the actions by maximum likelihood, with early stopping on held-out episodes.

    Args:
        model: an SB3 PPO or SAC model from `drive.policies.new_model` (trained in place).
        observations: (N, *obs_shape) float32 or uint8 images; actions: (N,) int64 or (N, A) float32.
        episode_index: (N,) episode of each sample, for the train/validation split.
        sb3_logger: an SB3 Logger; scalars go under `{log_prefix}/...`.
        checkpoint: file to save after every epoch and to resume from, if it exists.
        targets: (N, actions) action distributions to fit instead of the labels (distillation, discrete actions);
            accuracy is still measured against `actions`.
        affordances: (N, len(AFFORDANCES)) from `affordance_targets`, for `config.affordance_weight`; the
            validation figures then include how much of their variance the features explain (R^2).
        frame_weights: (N,) further loss weight of each sample (DAgger's critical frames), or None.
        split_seed: seed of the train/validation split where it is not `config.seed` (an ensemble's fits share it).
    """
    import torch

    set_training_threads()
    torch.manual_seed(config.seed)
    split_rng = np.random.default_rng(config.seed if split_seed is None else split_seed)
    train_idx, val_idx = _split(episode_index, config.val_fraction, split_rng)
    network = actor_network(model, algorithm)
    head = (
        _AffordanceHead(network, affordances, train_idx)
        if affordances is not None and config.affordance_weight > 0
        else None
    )
    trained = list(network.parameters()) + ([] if head is None else list(head.linear.parameters()))
    optimizer = torch.optim.Adam(trained, lr=config.learning_rate)
    image = observations.dtype == np.uint8
    device = model.device  # the data stays on the CPU; each batch goes to the model's device
    obs_all = torch.as_tensor(observations)
    act_all = torch.as_tensor(actions)
    discrete = actions.ndim == 1
    sample_weight = _sample_weights(actions, episode_index, train_idx, config, frame_weights)
    soft_all = torch.as_tensor(targets) if targets is not None else None
    n_logits = int(model.action_space.n) if discrete else 0
    # Only labels need the shift: a sample's class weight scales a distillation target as a whole, which leaves
    # the optimum at the target.
    shift = (
        logit_shift(actions, train_idx, config, n_logits)
        if discrete and targets is None and ALGORITHMS[algorithm].bc_loss == "likelihood"
        else None
    )
    if shift is not None and soft_all is None:  # the labels as one-hot targets, for the shifted logits
        soft_all = torch.nn.functional.one_hot(act_all, n_logits).float()
    logits_less = None if shift is None else torch.as_tensor(shift, dtype=torch.float32, device=device)

    def likelihood_terms(batch: np.ndarray, obs: torch.Tensor, for_training: bool = False):
        if soft_all is None:
            act = act_all[batch].to(device)
            return _nll_terms(model, algorithm, obs, act, for_training=for_training)
        return _soft_nll_terms(model, algorithm, obs, soft_all[batch].to(device), logits_less)

    state: dict[str, Any] = {
        "epoch": 0,
        "best_loss": math.inf,
        "best_epoch": 0,
        "bad_epochs": 0,
        "lr_drops": 0,
        "history": [],
        "best": None,
        "seconds": 0.0,
    }
    if checkpoint is not None and checkpoint.is_file():
        saved = torch.load(checkpoint, weights_only=False, map_location=device)
        network.load_state_dict(saved["network"])
        if head is not None:
            head.linear.load_state_dict(saved["affordance_head"])
        optimizer.load_state_dict(saved["optimizer"])
        state = {**state, **saved["state"]}  # a checkpoint from before a counter existed starts it at 0
        logger.info("resuming from epoch %d (%s)", state["epoch"], checkpoint)

    # The training figures of each epoch come from an evenly spaced subset: a full pass over the training
    # frames cost image BC a third of its epoch (the validation figures, which stop training, use every frame).
    train_probe = train_idx[:: max(1, len(train_idx) // TRAIN_PROBE_FRAMES)]
    chunk = _frames_per_pass(observations)

    def evaluate(indices: np.ndarray) -> dict[str, float]:
        network.eval()
        totals = {"loss": 0.0, "nll": 0.0, "correct": 0.0, "sq_error": 0.0}
        affordance_error = torch.zeros(len(AFFORDANCES))
        with torch.no_grad():
            for start in range(0, len(indices), chunk):
                batch = indices[start : start + chunk]
                obs, act, weight = (
                    obs_all[batch].to(device),
                    act_all[batch].to(device),
                    sample_weight[batch].to(device),
                )
                log_prob, entropy = likelihood_terms(batch, obs)
                if head is not None:
                    affordance_error = affordance_error + head.squared_errors(batch).sum(dim=0).cpu()
                totals["nll"] += float(-log_prob.sum())
                totals["loss"] += float((-log_prob * weight - config.ent_weight * entropy).sum())
                predicted = _deterministic_actions(model, algorithm, obs)
                if discrete:
                    totals["correct"] += float((predicted.reshape(-1) == act).sum())
                else:
                    totals["sq_error"] += float(((predicted - act) ** 2).mean(dim=1).sum())
        network.train()
        n = max(len(indices), 1)
        out = {"loss": totals["loss"] / n, "nll": totals["nll"] / n}
        out["accuracy" if discrete else "action_mse"] = (
            totals["correct"] if discrete else totals["sq_error"]
        ) / n
        if head is not None:  # errors are in units of the training variance; R^2 against these frames' own
            spread = head.targets[indices].var(dim=0).clamp_min(1e-6) / head.variance
            out["affordance_r2"] = float((1.0 - affordance_error / n / spread).mean())
        return out

    bar = Progress(
        total=config.n_epochs,
        initial=state["epoch"],
        desc=f"{log_prefix} epochs",
        unit="epoch",
        disable=not progress,
    )
    samples = 0
    start = time.perf_counter()
    while state["epoch"] < config.n_epochs:
        if state["bad_epochs"] >= config.patience:
            if state["lr_drops"] >= config.lr_drops:
                break
            state.update(lr_drops=state["lr_drops"] + 1, bad_epochs=0)
            network.load_state_dict(state["best"])
            for group in optimizer.param_groups:
                group["lr"] /= 10.0
            logger.info(
                "%s: no better validation loss for %d epochs; learning rate now %g from epoch %d's weights",
                log_prefix,
                config.patience,
                optimizer.param_groups[0]["lr"],
                state["best_epoch"],
            )
        epoch = state["epoch"]
        order = np.random.default_rng([config.seed, epoch]).permutation(
            train_idx
        )  # same order after a resume
        generator = torch.Generator().manual_seed(config.seed * 100_003 + epoch)
        for begin in range(0, len(order), config.batch_size):
            batch = order[begin : begin + config.batch_size]
            obs = obs_all[batch]
            if image and config.augment:
                obs = _augment(obs, generator)
            obs, weight = obs.to(device), sample_weight[batch].to(device)
            log_prob, entropy = likelihood_terms(batch, obs, for_training=True)
            loss = -(log_prob * weight).mean() - config.ent_weight * entropy.mean()
            if head is not None:
                loss = loss + config.affordance_weight * head.squared_errors(batch).mean()
            if config.l2_weight:
                loss = loss + config.l2_weight * sum((p**2).sum() for p in network.parameters())
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"{log_prefix} loss became {float(loss)} at epoch {epoch}: lower --lr or check the data"
                )
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            samples += len(batch)
        train = evaluate(train_probe)
        val = evaluate(val_idx)
        state["epoch"] = epoch + 1
        row = {
            "epoch": epoch + 1,
            "lr": optimizer.param_groups[0]["lr"],
            **{f"train_{k}": v for k, v in train.items()},
            **{f"val_{k}": v for k, v in val.items()},
        }
        state["history"].append(row)
        if val["loss"] < state["best_loss"] - 1e-6:
            state.update(best_loss=val["loss"], best_epoch=epoch + 1, bad_epochs=0)
            state["best"] = {k: v.clone() for k, v in network.state_dict().items()}
        else:
            state["bad_epochs"] += 1
        elapsed = state["seconds"] + time.perf_counter() - start
        for key, value in row.items():
            sb3_logger.record(f"{log_prefix}/{key}", value)
        sb3_logger.record(f"{log_prefix}/samples_per_s", samples / max(time.perf_counter() - start, 1e-9))
        sb3_logger.dump(step=epoch + 1)
        quality = f"accuracy {val['accuracy']:.3f}" if discrete else f"action MSE {val['action_mse']:.4f}"
        bar.set_postfix_str(
            f"val loss {val['loss']:.3f}, {quality}, {samples / max(time.perf_counter() - start, 1e-9):.0f} samples/s"
        )
        bar.update(1)
        if checkpoint is not None:
            saved = {
                "network": network.state_dict(),
                **({} if head is None else {"affordance_head": head.linear.state_dict()}),
                "optimizer": optimizer.state_dict(),
                "state": {**state, "seconds": elapsed},
            }
            write_atomically(checkpoint, functools.partial(_save_checkpoint, saved))
    bar.close()
    if head is not None:
        head.close()
    seconds = state["seconds"] + time.perf_counter() - start
    load_actor(model, algorithm, state["best"])  # its target network too, where it has one
    best = state["history"][state["best_epoch"] - 1]
    return FitResult(
        epochs=state["epoch"],
        best_epoch=state["best_epoch"],
        best_val_loss=state["best_loss"],
        val_accuracy=best.get("val_accuracy"),
        val_action_mse=best.get("val_action_mse"),
        samples_per_s=samples / max(time.perf_counter() - start, 1e-9) if samples else math.nan,
        seconds=seconds,
        history=state["history"],
    )


def _member_checkpoint(k: int) -> str:
    return f"member-{k}-{CHECKPOINT_FILE}"


def ensemble_size(config: BCConfig, scenario: ScenarioConfig) -> int:
    """The members `config.ensemble = None` stands for: 5 where the policy fits the labels' discrete action
    probabilities from kinematics, 1 elsewhere."""
    fits_label_probabilities = (
        scenario.action == "discrete"
        and config.teacher is None
        and ALGORITHMS[config.algorithm].bc_loss == "likelihood"
    )
    return 5 if fits_label_probabilities and scenario.observation != "image" else 1


def _fit_new_policy(
    config: BCConfig,
    fit: FitConfig,
    demos: Demonstrations,
    env: Any,
    *,
    sb3_logger: Any,
    log_prefix: str,
    checkpoint: Path,
    affordances: np.ndarray | None,
    targets: np.ndarray | None = None,
) -> tuple[Any, FitResult]:
    """A new network from `fit.seed`, fitted on the split of `config.fit.seed`, which an ensemble's fits share."""
    model = new_model(
        ScenarioConfig.from_dict(demos.metadata["scenario"]),
        config.algorithm,
        env,
        seed=fit.seed,
        network=config.network,
        for_bc=True,
        device=resolve_device(config.device),
    )
    result = fit_policy(
        model,
        config.algorithm,
        demos.observations,
        demos.actions,
        demos.episode_index,
        fit,
        sb3_logger=sb3_logger,
        log_prefix=log_prefix,
        checkpoint=checkpoint,
        progress=config.progress,
        targets=targets,
        affordances=affordances,
        split_seed=config.fit.seed,
    )
    return model, result


def _ensemble_targets(
    config: BCConfig,
    ensemble: int,
    demos: Demonstrations,
    env: Any,
    affordances: np.ndarray | None,
    sb3_logger: Any,
    work: Path,
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """(N, actions) mean action probabilities of `ensemble` networks fitted to the labels from seeds
    `config.fit.seed` on, all on the split of `config.fit.seed`, and each one's fit record. Each member keeps its
    checkpoint, so a resumed training refits none that had finished."""
    mean = np.zeros((len(demos.actions), int(env.action_space.n)), dtype=np.float64)
    records = []
    for k in range(ensemble):
        fit = replace(config.fit, seed=config.fit.seed + k)
        member, result = _fit_new_policy(
            config,
            fit,
            demos,
            env,
            sb3_logger=sb3_logger,
            log_prefix=f"bc-member-{k}",
            checkpoint=work / _member_checkpoint(k),
            affordances=affordances,
        )
        logger.info(
            "ensemble member %d of %d: best epoch %d, val loss %.4f",
            k + 1,
            ensemble,
            result.best_epoch,
            result.best_val_loss,
        )
        mean += action_probabilities(member, demos.observations)
        records.append({"seed": fit.seed, **result.record()})
    return (mean / ensemble).astype(np.float32), records


def _save_checkpoint(saved: dict[str, Any], path: Path) -> None:
    import torch

    torch.save(saved, path)


def train_bc(config: BCConfig) -> BCResult:
    """Train a policy on `config.dataset` and save it to `config.out` with its model card."""
    demos = load_demonstrations(Path(config.dataset))
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    env = make_env(scenario)
    try:
        check_demonstrations(demos, scenario, env, config.algorithm, str(config.dataset))
        if (config.ensemble or 1) > 1 and scenario.action != "discrete":
            raise PolicyError(
                "--ensemble averages action probabilities: the dataset holds continuous actions, so drop --ensemble"
            )
        ensemble = config.ensemble or ensemble_size(config, scenario)
        targets = None if config.teacher is None else teacher_targets(demos, scenario, Path(config.teacher))
        affordances = fit_affordances(demos, scenario, config.fit)
        run = open_run(
            config.out,
            "bc",
            config.identity(),
            defaults=recorded_defaults(BCConfig().identity()),
            overwrite=config.overwrite,
            resume=config.resume,
            must_resume=config.resume,
            marker=MODEL_FILE,
            inputs=(Path(config.dataset),),
            what="a BC policy",
        )
        sb3_logger = make_sb3_logger(run.work / "logs")
        members: list[dict[str, Any]] = []
        fit = config.fit
        if ensemble > 1:
            targets, members = _ensemble_targets(
                config, ensemble, demos, env, affordances, sb3_logger, run.work
            )
            fit = replace(fit, seed=fit.seed + ensemble)  # the policy's own start, apart from the members'
        model, result = _fit_new_policy(
            config,
            fit,
            demos,
            env,
            sb3_logger=sb3_logger,
            log_prefix="bc",
            checkpoint=run.work / CHECKPOINT_FILE,
            affordances=affordances,
            targets=targets,
        )
    finally:
        env.close()
    dataset = provenance_of(demos, config.dataset)
    if config.teacher is not None:
        dataset["teacher"] = str(config.teacher)  # the targets were its action probabilities, not the labels
    training = {
        **asdict(config.fit),
        **result.record(),
        "ensemble": ensemble,
        **({"ensemble_members": members} if members else {}),
    }
    card = model_card(
        "bc",
        model,
        scenario,
        config.algorithm,
        network_name(scenario, config.network),
        dataset=dataset,
        training=training,
        history=result.history,
    )
    save_policy(model, run.work, card)
    for name in (CHECKPOINT_FILE, *(_member_checkpoint(k) for k in range(ensemble))):
        (run.work / name).unlink(missing_ok=True)  # before a staged run's folder becomes `out`
    run.finish()
    logger.info(
        "BC policy saved to %s (best epoch %d, val loss %.4f)",
        run.out,
        result.best_epoch,
        result.best_val_loss,
    )
    return BCResult(out=run.out, fit=result)
