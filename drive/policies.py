"""Policies as SB3 models: the one network spec, drive's on-disk format, loading by name or path.

A policy drive trains is a folder with `model.zip` (an SB3 PPO, SAC, DQN or TD3 zip that its class's `load`
opens) and `model_card.json` (what it was trained on, and how). `new_model` builds the same network for
BC and for RL, so fine-tuning loads BC's weights through `state_dict`. `ALGORITHMS` says what each
algorithm is to drive. This module is the only one that reads and writes SB3 zips and model cards.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from drive.envs import CAMERA_FIELDS, DECISION_FIELDS, ActionKind, ObservationKind, ScenarioConfig
from drive.rollout import ExpertSource
from drive.runs import install, provenance, read_json, write_atomically, write_json
from drive.seeding import global_generators_kept
from drive.sim.frames import lockstep_of

logger = logging.getLogger(__name__)

Algorithm = Literal["ppo", "sac", "dqn", "td3"]
MODEL_FILE = "model.zip"
CARD_FILE = "model_card.json"
README_FILE = "README.md"


class PolicyError(ValueError):
    """A policy that cannot be loaded or does not fit the scenario; the message says what to do."""


@dataclass(frozen=True)
class AlgorithmSpec:
    """What drive needs to know of one SB3 algorithm to pretrain, fine-tune and save it."""

    sb3_class: str
    """The class in stable_baselines3 whose `load` opens the policy."""
    actions: tuple[ActionKind, ...]
    """Action kinds it can drive."""
    critic_head: str | None
    """`net_arch` key of its value (vf) or Q (qf) head; None where the network that acts is the Q network
    (DQN), whose `net_arch` is one list."""
    actor: str
    """Attribute of the model holding the network that acts: BC fits it, fine-tuning copies it."""
    bc_loss: Literal["likelihood", "beta_nll", "margin", "squared_error"]
    """How BC fits the actor: plain likelihood, beta-NLL for a state-dependent std, DQfD's large-margin loss
    on Q-values, or the squared error of a deterministic actor (see drive.bc)."""
    pull: Literal["kl", "action_distance", "demo_margin", "demo_bc"]
    """Fine-tuning's regulariser: toward the pretrained actor (kl, action_distance; drive.finetune), or toward
    the demonstrations in each replay batch (demo_margin for DQfD, demo_bc for TD3+BC; drive.demo_replay)."""
    off_policy: bool
    """Learns from a replay buffer, which demonstrations can seed."""
    targets: tuple[tuple[str, str], ...] = ()
    """(network, its target network) attribute pairs, set equal when pretrained weights are loaded."""

    @property
    def has_q_networks(self) -> bool:
        """Acts with an actor beside continuous-action Q networks (SAC, TD3), which LayerNorm can normalise."""
        return self.critic_head == "qf"

    @property
    def dqfd(self) -> bool:
        """Learns DQfD's way: pretraining on the demonstrations, n-step returns and the margin loss."""
        return self.pull == "demo_margin"


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "ppo": AlgorithmSpec(
        "PPO", ("discrete", "continuous"), "vf", "policy", "likelihood", "kl", off_policy=False
    ),
    "sac": AlgorithmSpec(
        "SAC", ("continuous",), "qf", "actor", "beta_nll", "action_distance", off_policy=True
    ),
    "dqn": AlgorithmSpec(
        "DQN",
        ("discrete",),
        None,
        "q_net",
        "margin",
        "demo_margin",
        off_policy=True,
        targets=(("q_net", "q_net_target"),),
    ),
    "td3": AlgorithmSpec(
        "TD3",
        ("continuous",),
        "qf",
        "actor",
        "squared_error",
        "demo_bc",
        off_policy=True,
        targets=(("actor", "actor_target"),),
    ),
}


def make_sb3_logger(folder: Path) -> Any:
    """SB3's logger writing CSV (logs/progress.csv) and TensorBoard, as every training stage does, and its
    stdout table too when drive logs at debug level (`drive --verbose`): otherwise it buries the progress bar.

    A resumed run appends to the CSV rows already written: SB3's own CSV writer would start the file again."""
    from stable_baselines3.common.logger import (
        CSVOutputFormat,
        HumanOutputFormat,
        Logger,
        TensorBoardOutputFormat,
    )

    class AppendingCSV(CSVOutputFormat):
        def __init__(self, filename: str) -> None:  # SB3's own opens the file with "w+", which empties it
            existing = Path(filename).is_file() and Path(filename).stat().st_size > 0
            self.file = open(filename, "r+" if existing else "w+")
            self.keys: list[str] = []
            self.separator, self.quotechar = ",", '"'
            if existing:
                self.keys = self.file.readline().rstrip("\n").split(self.separator)
                self.file.seek(0, 2)

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    formats = [AppendingCSV(str(folder / "progress.csv")), TensorBoardOutputFormat(str(folder))]
    if logging.getLogger("drive").isEnabledFor(logging.DEBUG):
        formats.insert(0, HumanOutputFormat(sys.stdout))
    return Logger(folder=str(folder), output_formats=formats)


def sb3_class(name: str) -> Any:
    """The stable_baselines3 class called `name` (PPO, SAC, ...)."""
    import stable_baselines3

    return getattr(stable_baselines3, name)


def check_algorithm_fits(algorithm: str, scenario: ScenarioConfig) -> None:
    """Raise PolicyError naming what to do when `algorithm` is unknown or cannot act on `scenario`."""
    if algorithm not in ALGORITHMS:
        raise PolicyError(f"unknown algorithm {algorithm!r}: use one of {', '.join(ALGORITHMS)}")
    actions = ALGORITHMS[algorithm].actions
    if scenario.action not in actions:
        fitting = [name for name, spec in ALGORITHMS.items() if scenario.action in spec.actions]
        raise PolicyError(
            f"{algorithm.upper()} needs {' or '.join(actions)} actions, and the scenario has {scenario.action} "
            f"ones: pass --action {actions[0]}, or use {' or '.join(fitting)}"
        )


def actor_network(model: Any, algorithm: str) -> Any:
    """The torch module of `model` that acts (PPO's whole policy, SAC's and TD3's actor, DQN's Q network)."""
    return getattr(model, ALGORITHMS[algorithm].actor)


def load_actor(model: Any, algorithm: str, state_dict: dict[str, Any]) -> None:
    """Load the acting network's weights into `model`, and into its target copy where it has one (DQN's target
    Q network, TD3's target actor), so the first TD targets come from the same network."""
    actor_network(model, algorithm).load_state_dict(state_dict)
    for network, target in ALGORITHMS[algorithm].targets:
        getattr(model, target).load_state_dict(getattr(model, network).state_dict())


# drive's networks are small: with rollout workers on the other cores, two intra-op threads made a gradient
# step 3-8x slower; alone on the machine they make it 12-24% faster (tools/bench/threads.py).
TORCH_THREADS_VARIABLE = "DRIVE_TORCH_THREADS"


def set_training_threads() -> int:
    """Give torch one intra-op thread, or $DRIVE_TORCH_THREADS; returns the number set."""
    import os

    import torch

    value = os.environ.get(TORCH_THREADS_VARIABLE, "1")
    if not value.isdigit() or int(value) < 1:
        raise PolicyError(
            f"{TORCH_THREADS_VARIABLE}={value!r} is not a thread count: set it to a whole number >= 1"
        )
    torch.set_num_threads(int(value))
    return int(value)


# Hidden layers of the policy and value/Q heads for the kinematics observation.
MLP_LAYERS = (256, 256)
Network = Literal["attention", "mlp"]


@functools.cache
def _ego_attention_class() -> type:
    """Ego-attention over the vehicle rows of the kinematics observation (Leurent & Mercat 2019,
    arXiv 1911.12250, highway-env's own architecture for it).

    Every row is embedded by one shared MLP; the ego's embedding queries all present vehicles with
    multi-head attention. The result does not depend on the order of the rows, so the network need not
    learn, from a few thousand samples, which row holds the leader.
    """
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class EgoAttention(BaseFeaturesExtractor):
        def __init__(self, observation_space: gym.spaces.Box, embed_dim: int = 64, n_heads: int = 4) -> None:
            super().__init__(observation_space, features_dim=2 * embed_dim)
            n_features = observation_space.shape[-1]
            self.embed = torch.nn.Sequential(
                torch.nn.Linear(n_features, 64),
                torch.nn.ReLU(),
                torch.nn.Linear(64, embed_dim),
                torch.nn.ReLU(),
            )
            self.attention = torch.nn.MultiheadAttention(embed_dim, n_heads, batch_first=True)

        def forward(self, observations: torch.Tensor) -> torch.Tensor:
            rows = self.embed(observations)  # (B, rows, embed)
            absent = observations[..., 0] < 0.5  # the "presence" feature; the ego row is always present
            attended, _ = self.attention(rows[:, :1], rows, rows, key_padding_mask=absent)
            return torch.cat([rows[:, 0], attended[:, 0]], dim=1)

    return EgoAttention


@functools.cache
def _pilotnet_class() -> type:
    """PilotNet (Bojarski et al. 2016, arXiv 1604.07316) as an SB3 features extractor, sized to drive's images.

    Input normalisation, five convolutions (5x5 stride 2 with 24, 36, 48 maps; 3x3 with 64, 64), then the
    first two of PilotNet's three fully connected layers (100, 50); the third (10) is the policy's net_arch.
    """
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class PilotNet(BaseFeaturesExtractor):
        def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 50) -> None:
            super().__init__(observation_space, features_dim)
            channels = observation_space.shape[0]
            self.cnn = torch.nn.Sequential(
                torch.nn.Conv2d(channels, 24, 5, stride=2),
                torch.nn.ELU(),
                torch.nn.Conv2d(24, 36, 5, stride=2),
                torch.nn.ELU(),
                torch.nn.Conv2d(36, 48, 5, stride=2),
                torch.nn.ELU(),
                torch.nn.Conv2d(48, 64, 3),
                torch.nn.ELU(),
                torch.nn.Conv2d(64, 64, 3),
                torch.nn.ELU(),
                torch.nn.Flatten(),
            )
            with torch.no_grad():
                flat = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
            self.head = torch.nn.Sequential(
                torch.nn.Linear(flat, 100), torch.nn.ELU(), torch.nn.Linear(100, features_dim), torch.nn.ELU()
            )

        def forward(self, observations: torch.Tensor) -> torch.Tensor:
            # SB3 has scaled uint8 images to [0, 1]; centre them as PilotNet's normalisation layer does.
            return self.head(self.cnn(observations * 2.0 - 1.0))

    return PilotNet


def policy_kwargs(
    scenario: ScenarioConfig, algorithm: Algorithm, network: Network = "attention"
) -> dict[str, Any]:
    """The network spec shared by BC, DAgger and fine-tuning for a scenario and algorithm.

    Images get PilotNet; kinematics get ego-attention ("attention") or a plain MLP on the flattened rows ("mlp").
    """
    head = list(MLP_LAYERS)
    kwargs: dict[str, Any] = {}
    if scenario.observation == "image":
        import torch

        head = [10]
        # ELU in the head too, as in PilotNet: SB3's default tanh saturates on the unbounded ELU features
        # within the first epoch, and the policy then predicts the majority action whatever it sees.
        kwargs = {
            "features_extractor_class": _pilotnet_class(),
            "normalize_images": True,
            "activation_fn": torch.nn.ELU,
        }
    elif network == "attention":
        kwargs = {"features_extractor_class": _ego_attention_class()}
    critic_head = ALGORITHMS[algorithm].critic_head
    kwargs["net_arch"] = head if critic_head is None else {"pi": head, critic_head: head}
    return kwargs


def _layer_norm_critic_policy(sb3_class_name: str, policy: str) -> type:
    """SB3's `policy` of an actor-critic algorithm with continuous Q networks (SAC, TD3), with LayerNorm after
    every hidden linear layer of each Q network, as RLPD does (Ball et al. 2023, arXiv 2302.02948).

    Defined here rather than as an SB3 option (it has none): the zip carries the class, so the algorithm's
    own `load` opens it where drive is installed."""
    import torch
    from stable_baselines3.common.policies import ContinuousCritic
    from stable_baselines3.common.preprocessing import get_action_dim
    from stable_baselines3.common.torch_layers import create_mlp

    class LayerNormCritic(ContinuousCritic):
        def __init__(self, *, net_arch: list[int], features_dim: int, **kwargs: Any) -> None:
            super().__init__(net_arch=net_arch, features_dim=features_dim, **kwargs)
            activation_fn = kwargs.get("activation_fn", torch.nn.ReLU)
            inputs = features_dim + get_action_dim(self.action_space)
            for index in range(self.n_critics):
                layers = create_mlp(
                    inputs, 1, net_arch, activation_fn, post_linear_modules=[torch.nn.LayerNorm]
                )
                q_net = torch.nn.Sequential(*layers)
                self.add_module(f"qf{index}", q_net)  # replaces SB3's plain network of that name
                self.q_networks[index] = q_net

    class LayerNormCriticPolicy(sb3_class(sb3_class_name).policy_aliases[policy]):  # type: ignore[misc]
        def make_critic(self, features_extractor: Any = None) -> Any:
            critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
            return LayerNormCritic(**critic_kwargs).to(self.device)

    return LayerNormCriticPolicy


def network_name(scenario: ScenarioConfig, network: Network) -> str:
    """The network a model card names: PilotNet on images, else the kinematics network asked for."""
    return "pilotnet" if scenario.observation == "image" else network


Device = Literal["auto", "cpu", "cuda"]


def check_device(device: str) -> None:
    """PolicyError unless `device` is one drive can run on here (configs check it before anything is written)."""
    if device not in ("auto", "cpu", "cuda"):
        raise PolicyError(f"unknown device {device!r}: use auto, cpu or cuda")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise PolicyError("--device cuda, but no CUDA GPU is visible here: use --device cpu or auto")


def resolve_device(device: str) -> Device:
    """The torch device `device` names: auto is cuda where a CUDA GPU is visible, else cpu."""
    check_device(device)
    if device == "auto":
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    return "cuda" if device == "cuda" else "cpu"


def new_model(
    scenario: ScenarioConfig,
    algorithm: Algorithm,
    env: gym.Env,
    *,
    seed: int,
    network: Network = "attention",
    for_bc: bool = False,
    device: str = "cpu",
    model_class: Any = None,
    critic_layer_norm: bool = False,
    **algorithm_kwargs: Any,
) -> Any:
    """A fresh SB3 model of `algorithm` with drive's network for `scenario`, on the torch `device`.

    `for_bc`: the model only carries a policy for behavioural cloning, so it gets no large replay buffer.
    `model_class`: a subclass of the algorithm's SB3 class to build instead (drive.demo_replay's), whose saved
    zips the SB3 class itself opens.
    `critic_layer_norm`: LayerNorm in the Q networks (SAC, TD3; see `_layer_norm_critic_policy`).
    """
    check_algorithm_fits(algorithm, scenario)
    spec = ALGORITHMS[algorithm]
    if for_bc and spec.off_policy:
        algorithm_kwargs = {"buffer_size": 1_000, **algorithm_kwargs}
    policy: Any = "CnnPolicy" if scenario.observation == "image" else "MlpPolicy"
    if critic_layer_norm:
        if not spec.has_q_networks:
            raise PolicyError(
                f"{spec.sb3_class} has no continuous Q networks to normalise: leave out LayerNorm"
            )
        policy = _layer_norm_critic_policy(spec.sb3_class, policy)
    # The initial weights depend on torch's thread count (orthogonal init), which would otherwise be whatever
    # the process had: the core count in a fresh one, 1 after a training stage.
    set_training_threads()
    return (model_class or sb3_class(spec.sb3_class))(
        policy,
        env,
        policy_kwargs=policy_kwargs(scenario, algorithm, network),
        seed=seed,
        device=device,
        verbose=0,
        **algorithm_kwargs,
    )


def model_card(
    kind: str, model: Any, scenario: ScenarioConfig, algorithm: str, network: str | None, **details: Any
) -> dict[str, Any]:
    """A policy's model card: what it is and acts on, the stage's `details` (data, training), and provenance."""
    return {
        "kind": kind,
        "algorithm": algorithm,
        "network": network,
        "scenario": scenario.to_dict(),
        "observation_space": str(model.observation_space),
        "action_space": str(model.action_space),
        "device": str(model.device),  # where it was trained; SB3's load maps it to any device
        **details,
        **provenance(),
    }


def save_policy(model: Any, out: Path, card: dict[str, Any]) -> None:
    """Write `model.zip` and `model_card.json` into `out`, each atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_atomically(out / MODEL_FILE, model.save)
    write_card(out, card)


def copy_policy(source: Path, target: Path, card: dict[str, Any] | None = None) -> None:
    """Copy the policy folder `source`'s model into `target`, with `card` (default: source's card), atomically."""
    target.mkdir(parents=True, exist_ok=True)
    install(Path(source) / MODEL_FILE, target / MODEL_FILE)
    write_card(target, card if card is not None else read_card(source))


def save_replay_buffer(model: Any, path: Path) -> None:
    """Write an off-policy model's replay buffer (SB3's pickle) atomically."""
    write_atomically(Path(path), model.save_replay_buffer)


def load_replay_buffer(model: Any, path: Path) -> None:
    """Load a replay buffer written by `save_replay_buffer` into `model`."""
    model.load_replay_buffer(Path(path))


def model_path(path: Path) -> Path:
    """The SB3 zip behind a policy path: a drive policy folder or a zip file."""
    path = Path(path)
    if path.is_dir():
        path = path / MODEL_FILE
    if not path.is_file():
        raise PolicyError(
            f"no policy at {path}: pass a drive policy folder (with {MODEL_FILE}) or an SB3 model zip"
        )
    return path


def policy_folder(path: Path) -> Path | None:
    """The drive policy folder of a policy path (a folder, or the model zip inside one), or None for a bare zip."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    return folder if (folder / CARD_FILE).is_file() else None


def read_card(path: Path) -> dict[str, Any]:
    """The model card of a drive policy (its folder or its zip), or {} for a bare SB3 zip."""
    folder = policy_folder(path)
    return read_json(folder / CARD_FILE, PolicyError) if folder is not None else {}


def write_card(path: Path, card: dict[str, Any]) -> None:
    """Write a model card next to its model, atomically: `model_card.json` for drive and a Hugging Face
    style `README.md` (YAML metadata, then what the policy is and how to open it) for people and the Hub."""
    write_json(Path(path) / CARD_FILE, card, sort_keys=True)
    readme = hub_card(card, Path(path).name)
    write_atomically(Path(path) / README_FILE, lambda target: Path(target).write_text(readme))


_KIND_TEXT = {
    "bc": "behavioural cloning of {expert} expert demonstrations",
    "dagger": "DAgger: the policy drove, the {expert} expert labelled, {rounds} rounds",
    "finetune": "{algorithm_upper} fine-tuning of {init}",
    "finetune-checkpoint": "{algorithm_upper} fine-tuning of {init}, checkpointed after {step} steps",
}


def hub_card(card: dict[str, Any], folder: str = "POLICY") -> str:
    """A Hugging Face model card (huggingface_hub's ModelCard) for the drive model card `card` of the policy
    folder named `folder`."""
    from huggingface_hub import ModelCard, ModelCardData

    algorithm = str(card.get("algorithm", "ppo"))
    sb3 = ALGORITHMS[algorithm].sb3_class if algorithm in ALGORITHMS else "PPO"
    scenario = card.get("scenario", {})
    env_id = f"drive/{scenario.get('name', 'highway-fast')}-v0"
    kind = str(card.get("kind", "policy"))
    dataset = card.get("dataset") or {}
    made = _KIND_TEXT.get(kind, kind).format(
        expert=card.get("expert") or dataset.get("expert") or "the",
        rounds=card.get("round", "?"),
        algorithm_upper=algorithm.upper(),
        init=card.get("init") or "a policy trained from scratch",
        step=card.get("step", "?"),
    )
    data = ModelCardData(
        library_name="stable-baselines3",
        tags=[
            "reinforcement-learning",
            "imitation-learning",
            "stable-baselines3",
            "highway-env",
            "drive",
            kind,
        ],
    )
    lines = [
        f"# drive {kind} policy: {sb3} on {env_id}",
        "",
        f"A driving policy for highway-env's `{scenario.get('name')}` scenario, made by {made}. It acts on "
        f"{scenario.get('observation', 'kinematics')} observations (`{card.get('observation_space')}`) with "
        f"{scenario.get('action', 'discrete')} actions (`{card.get('action_space')}`), through drive's "
        f"`{card.get('network')}` network.",
        "",
        "## Use",
        "",
        "```python",
        f"from stable_baselines3 import {sb3}",
        "",
        f'model = {sb3}.load("model.zip")',
        "```",
        "",
        "Driving it needs drive's environments: `gym.make(\"drive:" + env_id + '")`. Its safety and comfort '
        f"report: `drive eval --policy path/to/{folder} --scenario {scenario.get('name')}`.",
    ]
    facts = []
    if dataset:
        facts.append(
            f"| demonstrations | {dataset.get('episodes', 0):,} episodes, {dataset.get('frames', 0):,} frames |"
        )
    training = card.get("training") or {}
    for key, label in (("val_accuracy", "validation accuracy"), ("val_action_mse", "validation action MSE")):
        if training.get(key) is not None:
            facts.append(f"| {label} | {training[key]:.3f} |")
    best = card.get("best") or {}
    if best:
        episodes = training.get("confirm_episodes") or training.get("n_eval_episodes")
        on = f" on {episodes:,} validation episodes" if episodes else ""
        facts.append(
            f"| kept checkpoint | step {best.get('step')}{on}: return {best.get('return_mean', 0):.2f}, "
            f"collisions {100 * best.get('collision_rate', 0):.1f}% |"
        )
    if training.get("total_timesteps"):
        facts.append(f"| environment steps | {training['total_timesteps']:,} |")
    versions = ", ".join(
        f"{name} {version}" for name, version in sorted((card.get("versions") or {}).items())
    )
    if versions:
        facts.append(f"| made with | {versions} (commit {str(card.get('git_commit'))[:12]}) |")
    if facts:
        lines += ["", "## Training", "", "| | |", "|---|---|", *facts]
    lines += [
        "",
        f"Everything else (settings, the per-epoch history or evaluation curve) is in `{CARD_FILE}`. Figures here "
        "are on validation seeds; held-out results come from `drive eval`.",
    ]
    return str(ModelCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(lines) + "\n"))


def _class_of(zip_path: Path, card: dict[str, Any]) -> str:
    """The SB3 class that saved a zip: the card's algorithm, else the module its policy class was pickled from."""
    if card.get("algorithm") in ALGORITHMS:
        return ALGORITHMS[card["algorithm"]].sb3_class
    import base64

    try:
        with zipfile.ZipFile(zip_path) as archive:
            data = json.loads(archive.read("data"))
        pickled = base64.b64decode(data["policy_class"][":serialized:"])
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError) as error:
        raise PolicyError(
            f"{zip_path} is not an SB3 model zip ({type(error).__name__}: {error}): pass a model saved by SB3"
        ) from None
    for name in ("SAC", "TD3", "DQN"):
        if f"stable_baselines3.{name.lower()}".encode() in pickled:
            return name
    return "PPO"  # an ActorCriticPolicy, which PPO and A2C share


def load_model(path: Path, device: str = "cpu", *, env: Any = None, model_class: Any = None) -> Any:
    """Open a drive policy (folder or zip) or an SB3 zip with its algorithm's `load` (or `model_class`'s, a
    subclass of it that trains on).

    Without `env` the caller's global random generators are left as they were. With `env` (a VecEnv, to train
    further), SB3's own behaviour stands: `load` reseeds them and the env with the model's seed, so a resumed
    training continues as SB3 resumes it."""
    zip_path = model_path(path)
    name = _class_of(zip_path, read_card(Path(path)))
    candidates = [name, "A2C"] if name == "PPO" else [name]
    errors = []
    for candidate in candidates:
        cls = model_class if model_class is not None else sb3_class(candidate)
        try:
            with global_generators_kept() if env is None else contextlib.nullcontext():
                return cls.load(zip_path, env=env, device=device)
        except Exception as error:  # noqa: BLE001  (SB3 raises many kinds for a zip it cannot open)
            errors.append(f"{candidate}.load: {type(error).__name__}: {error}")
    raise PolicyError(f"{zip_path} could not be opened ({'; '.join(errors)})")


PREDICT_BLOCK = 16
"""Rows per forward pass of a saved policy when drive drives it. BLAS kernels sum in an order that depends
on a matrix's shape, so one fixed shape makes each observation's action bitwise the same whatever
observations share its batch: one env or hundreds in lockstep, as same seed, same result needs."""


def predict_rows(model: Any, observations: np.ndarray) -> np.ndarray:
    """The model's deterministic actions for a batch of observations, one forward pass per PREDICT_BLOCK
    rows; the last block is padded with copies of its first row."""
    out = []
    for start in range(0, len(observations), PREDICT_BLOCK):
        block = observations[start : start + PREDICT_BLOCK]
        rows = len(block)
        if rows < PREDICT_BLOCK:
            block = np.concatenate([block, np.repeat(block[:1], PREDICT_BLOCK - rows, axis=0)])
        actions, _ = model.policy.predict(block, deterministic=True)
        out.append(actions[:rows])
    return np.concatenate(out)


class BlockPredictor:
    """A saved policy driving one env: SB3's `predict`, through `predict_rows`, so an observation gets the
    action it gets in a batched rollout."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        if not deterministic:
            return self.model.predict(observation, state, episode_start, deterministic=False)
        return predict_rows(self.model, np.asarray(observation)[None])[0], state


def check_fits(
    model: Any,
    env: gym.Env,
    what: str,
    advice: str = "use it on the scenario it was trained for (see its model_card.json)",
) -> None:
    """Raise PolicyError naming both sides when the model's observation or action space is not the env's."""
    for kind in ("observation_space", "action_space"):
        mine, theirs = getattr(model, kind), getattr(env, kind)
        if mine != theirs:
            raise PolicyError(
                f"{what} has {kind.replace('_', ' ')} {mine} but the scenario has {theirs}: {advice}"
            )


def _trained_scenario(path: Path) -> ScenarioConfig | None:
    """The scenario a policy's model card records it was trained in, or None where the card records none."""
    recorded = read_card(path).get("scenario")
    if not recorded:
        return None
    return ScenarioConfig.from_dict({**recorded, "sim": "fast"})  # older cards: the camera of their time


def trained_settings(path: Path) -> dict[str, Any]:
    """The settings a policy's actions and inputs mean something only under, as its card records them: the
    decision rate and the meta-actions' set-points, and an image policy's camera ({} without a card)."""
    trained = _trained_scenario(path)
    if trained is None:
        return {}
    fields = DECISION_FIELDS + (CAMERA_FIELDS if trained.observation == "image" else ())
    return {k: getattr(trained, k) for k in fields}


def check_trained_settings(path: Path, scenario: ScenarioConfig) -> None:
    """Raise PolicyError when a policy would drive under other settings than it was trained with: another camera,
    decision rate or set-points keep the spaces' shapes, so the spaces alone do not tell."""
    trained = _trained_scenario(path)
    if trained is None:
        return
    if trained.observation == "image" and scenario.observation == "image":
        differs = [k for k in CAMERA_FIELDS if getattr(trained, k) != getattr(scenario, k)]
        if differs:
            settings = ", ".join(f"{k} {getattr(trained, k)} (here {getattr(scenario, k)})" for k in differs)
            raise PolicyError(
                f"{path} was trained with {settings}: leave the --image-* options to the policy"
            )
    rate, here = trained.effective_policy_frequency_hz, scenario.effective_policy_frequency_hz
    if rate != here:
        raise PolicyError(
            f"{path} was trained deciding at {rate} Hz (here {here} Hz): leave --policy-frequency to the policy"
        )
    if trained.action == scenario.action == "discrete" and not np.array_equal(
        trained.target_speeds, scenario.target_speeds
    ):
        speeds = lambda s: ",".join(f"{v:g}" for v in s.target_speeds)  # noqa: E731
        raise PolicyError(
            f"{path} was trained with set-points {speeds(trained)} m/s (here {speeds(scenario)}): leave "
            "--target-speeds to the policy"
        )


def policy_settings(specs: list[str], observation: str) -> dict[str, Any]:
    """The defaults of a command on these policies: the decision rate and set-points of the first policy with a
    model card, and on images the camera of the first image policy ({} if none)."""
    from drive.experts import EXPERTS

    settings: dict[str, Any] = {}
    for spec in specs:
        path = spec.split("=", 1)[-1]
        if path in EXPERTS or not Path(path).exists():
            continue
        for key, value in trained_settings(Path(path)).items():
            if key in DECISION_FIELDS or observation == "image":
                settings.setdefault(key, value)
    return settings


def policy_kinds(specs: list[str], algorithm: str | None = None) -> tuple[ActionKind, ObservationKind]:
    """Default action and observation kinds for a command on these policies: the first one's (an expert's kind,
    or a model card's scenario), else the first kind `algorithm` drives, else discrete kinematics."""
    from drive.experts import EXPERTS

    for spec in specs:
        path = spec.split("=", 1)[-1]  # LABEL=PATH
        if path in EXPERTS:
            return EXPERTS[path].actions[0], "kinematics"
        scenario = read_card(Path(path)).get("scenario")
        if scenario:
            return scenario.get("action", "discrete"), scenario.get("observation", "kinematics")
    return (ALGORITHMS[algorithm].actions[0] if algorithm in ALGORITHMS else "discrete"), "kinematics"


@dataclass(frozen=True)
class PolicySource:
    """Picklable description of a policy to drive: a scripted expert by name, or a saved model by path.

    `spec` is NAME, PATH, or LABEL=PATH to give the policy a name in reports.
    """

    spec: str
    device: str = "cpu"
    """The torch device its model runs on (a resolved one: cpu or cuda)."""

    @property
    def path(self) -> str:
        return self.spec.split("=", 1)[1] if "=" in self.spec else self.spec

    @property
    def is_expert(self) -> bool:
        from drive.experts import EXPERTS

        return self.path in EXPERTS

    @property
    def label(self) -> str:
        if "=" in self.spec:
            return self.spec.split("=", 1)[0]
        return (
            self.path
            if self.is_expert
            else Path(self.path).stem
            if self.path.endswith(".zip")
            else Path(self.path).name
        )

    def validate(self, scenario: ScenarioConfig) -> None:
        """Fail early, in the main process, with a one-line error."""
        from drive.envs import make_env
        from drive.experts import check_expert_fits

        if self.is_expert:
            check_expert_fits(self.path, scenario)
            return
        if not Path(self.path).exists():
            from drive.experts import EXPERTS

            raise PolicyError(f"{self.path} is neither an expert ({', '.join(EXPERTS)}) nor a policy path")
        check_trained_settings(Path(self.path), scenario)
        env = make_env(scenario)
        try:
            check_fits(load_model(Path(self.path)), env, self.path)
        finally:
            env.close()

    def build(self, scenario: ScenarioConfig, env: gym.Env, seed: int) -> Any:
        if self.is_expert:
            return ExpertSource(self.path).build(scenario, env, seed)
        model = _loaded.get((self.path, self.device))
        if model is None:
            model = _loaded[self.path, self.device] = load_model(Path(self.path), self.device)
        lockstep = lockstep_of(env)
        if lockstep is not None:  # one env of a batched rollout: one forward pass per step for all
            return lockstep.predictor(model, env, predict_rows)
        return BlockPredictor(model)


_loaded: dict[tuple[str, str], Any] = {}  # per process: a worker loads each model once per device
