"""Policies as SB3 models: the one network spec, drive's on-disk format, loading by name or path.

A policy drive trains is a folder with `model.zip` (an SB3 PPO or SAC zip that `PPO.load` / `SAC.load`
open) and `model_card.json` (what it was trained on, and how). `new_model` builds the same network for
BC and for PPO/SAC, so fine-tuning loads BC's weights through `state_dict`. This module is the only one
that knows SB3's save format; every stage loads policies through `load_model` / `PolicySource`.
"""

from __future__ import annotations

import functools
import json
import logging
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym

from drive.envs import ScenarioConfig
from drive.rollout import ExpertSource
from drive.seeding import global_generators_kept

logger = logging.getLogger(__name__)

Algorithm = Literal["ppo", "sac"]
MODEL_FILE = "model.zip"
CARD_FILE = "model_card.json"


class PolicyError(ValueError):
    """A policy that cannot be loaded or does not fit the scenario; the message says what to do."""


# drive's networks are small: with rollout workers on the other cores, two intra-op threads made a gradient
# step 3-8x slower; alone on the machine they make it 12-24% faster (tools/bench/threads.py).
TORCH_THREADS_VARIABLE = "DRIVE_TORCH_THREADS"


def set_training_threads() -> int:
    """Give torch one intra-op thread, or $DRIVE_TORCH_THREADS; returns the number set."""
    import os

    import torch

    value = os.environ.get(TORCH_THREADS_VARIABLE, "1")
    if not value.isdigit() or int(value) < 1:
        raise PolicyError(f"{TORCH_THREADS_VARIABLE}={value!r} is not a thread count: set it to a whole number >= 1")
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
                torch.nn.Linear(n_features, 64), torch.nn.ReLU(), torch.nn.Linear(64, embed_dim), torch.nn.ReLU()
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
                torch.nn.Conv2d(channels, 24, 5, stride=2), torch.nn.ELU(),
                torch.nn.Conv2d(24, 36, 5, stride=2), torch.nn.ELU(),
                torch.nn.Conv2d(36, 48, 5, stride=2), torch.nn.ELU(),
                torch.nn.Conv2d(48, 64, 3), torch.nn.ELU(),
                torch.nn.Conv2d(64, 64, 3), torch.nn.ELU(),
                torch.nn.Flatten(),
            )
            with torch.no_grad():
                flat = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
            self.head = torch.nn.Sequential(torch.nn.Linear(flat, 100), torch.nn.ELU(), torch.nn.Linear(100, features_dim), torch.nn.ELU())

        def forward(self, observations: torch.Tensor) -> torch.Tensor:
            # SB3 has scaled uint8 images to [0, 1]; centre them as PilotNet's normalisation layer does.
            return self.head(self.cnn(observations * 2.0 - 1.0))

    return PilotNet


def policy_kwargs(scenario: ScenarioConfig, algorithm: Algorithm, network: Network = "attention") -> dict[str, Any]:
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
        kwargs = {"features_extractor_class": _pilotnet_class(), "normalize_images": True, "activation_fn": torch.nn.ELU}
    elif network == "attention":
        kwargs = {"features_extractor_class": _ego_attention_class()}
    if algorithm == "ppo":
        kwargs["net_arch"] = {"pi": head, "vf": head}
    else:
        kwargs["net_arch"] = {"pi": head, "qf": head}
    return kwargs


def new_model(
    scenario: ScenarioConfig, algorithm: Algorithm, env: gym.Env, *, seed: int, network: Network = "attention",
    **algorithm_kwargs: Any,
) -> Any:
    """A fresh SB3 PPO or SAC model with drive's network for `scenario`, on the CPU."""
    if algorithm == "sac" and scenario.action != "continuous":
        raise PolicyError("SAC needs continuous actions: use --action continuous, or PPO for meta-actions")
    classes = _algorithm_classes()
    policy = "CnnPolicy" if scenario.observation == "image" else "MlpPolicy"
    return classes[algorithm](policy, env, policy_kwargs=policy_kwargs(scenario, algorithm, network), seed=seed, device="cpu",
                              verbose=0, **algorithm_kwargs)


def save_policy(model: Any, out: Path, card: dict[str, Any]) -> None:
    """Write `model.zip` and `model_card.json` into `out`, each atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "model.partial.zip"
    model.save(partial)
    partial.replace(out / MODEL_FILE)
    write_card(out, card)


def _algorithm_classes() -> dict[str, type]:
    from stable_baselines3 import A2C, DQN, PPO, SAC, TD3

    return {"ppo": PPO, "sac": SAC, "dqn": DQN, "a2c": A2C, "td3": TD3}


def model_path(path: Path) -> Path:
    """The SB3 zip behind a policy path: a drive policy folder or a zip file."""
    path = Path(path)
    if path.is_dir():
        path = path / MODEL_FILE
    if not path.is_file():
        raise PolicyError(f"no policy at {path}: pass a drive policy folder (with {MODEL_FILE}) or an SB3 model zip")
    return path


def read_card(path: Path) -> dict[str, Any]:
    """The model card of a drive policy folder, or {} for a bare SB3 zip."""
    card = Path(path) / CARD_FILE
    return json.loads(card.read_text()) if Path(path).is_dir() and card.is_file() else {}


def write_card(path: Path, card: dict[str, Any]) -> None:
    """Write a model card next to its model, atomically."""
    target = Path(path) / CARD_FILE
    partial = target.with_suffix(".json.partial")
    partial.write_text(json.dumps(card, indent=2, sort_keys=True, default=str) + "\n")
    partial.replace(target)


def _algorithm_of(zip_path: Path, card: dict[str, Any]) -> str:
    if card.get("algorithm"):
        return str(card["algorithm"])
    with zipfile.ZipFile(zip_path) as archive:  # SB3 zips name the policy class in their "data" entry
        data = json.loads(archive.read("data"))
    policy_class = str(data.get("policy_class", {}).get(":serialized:", "")) + json.dumps(data.get("policy_class", ""))
    for name in ("sac", "td3", "dqn"):
        if name in policy_class.lower():
            return name
    return "ppo"


def load_model(path: Path, device: str = "cpu") -> Any:
    """Open a drive policy folder or an SB3 zip with its algorithm's `load` (PPO, SAC, DQN, A2C, TD3), leaving
    the caller's global random generators as they were."""
    zip_path = model_path(path)
    card = read_card(Path(path))
    name = _algorithm_of(zip_path, card)
    classes = _algorithm_classes()
    tried = [name] + [n for n in classes if n != name]
    for candidate in tried:
        try:
            with global_generators_kept():
                return classes[candidate].load(zip_path, device=device)
        except Exception as error:  # noqa: BLE001  (SB3 raises many kinds for a wrong class)
            last = error
    raise PolicyError(f"{zip_path} is not an SB3 model zip that PPO, SAC, DQN, A2C or TD3 can open ({last})")


def check_fits(model: Any, env: gym.Env, what: str) -> None:
    """Raise PolicyError naming both sides when the model's spaces differ from the env's."""
    for kind in ("observation_space", "action_space"):
        mine, theirs = getattr(model, kind), getattr(env, kind)
        if mine.shape != theirs.shape or type(mine) is not type(theirs) or getattr(mine, "n", None) != getattr(theirs, "n", None):
            raise PolicyError(f"{what} expects {kind.replace('_', ' ')} {mine} but the scenario has {theirs}: "
                              "evaluate it on the scenario it was trained for (see its model_card.json)")


@dataclass(frozen=True)
class PolicySource:
    """Picklable description of a policy to drive: a scripted expert by name, or a saved model by path.

    `spec` is NAME, PATH, or LABEL=PATH to give the policy a name in reports.
    """

    spec: str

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
        return self.path if self.is_expert else Path(self.path).stem if self.path.endswith(".zip") else Path(self.path).name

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
        env = make_env(scenario)
        try:
            check_fits(load_model(Path(self.path)), env, self.path)
        finally:
            env.close()

    def build(self, scenario: ScenarioConfig, env: gym.Env, seed: int) -> Any:
        if self.is_expert:
            return ExpertSource(self.path).build(scenario, env, seed)
        cached = _loaded.get(self.path)
        if cached is None:
            cached = _loaded[self.path] = load_model(Path(self.path))
        return cached


_loaded: dict[str, Any] = {}  # per process: a worker loads each model once
