"""Driving scenarios: typed, frozen configs over highway-env, and the one place that builds an env.

`ScenarioConfig.to_highway_config()` is the only place where highway-env's config keys are written;
every stage builds its environment with `make_env`. Each scenario is also registered with gymnasium as
`drive/<name>-v0`, so SB3, rl-zoo3 and any gymnasium tool can use it directly.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from dataclasses import dataclass
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np

# SDL (pygame, behind highway-env's rendering) otherwise turns SIGTERM and SIGINT into a quit event that
# nothing reads: a worker that has rendered an image then ignores the pool's terminate and hangs its parent.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

ScenarioName = Literal["highway", "highway-fast", "merge", "roundabout"]
ObservationKind = Literal["kinematics", "image"]
ActionKind = Literal["discrete", "continuous"]
# The cores simulate the same world bit for bit, so configs that differ only in `sim` compare equal.
SimCore = Literal["auto", "fast", "stock", "batch"]

SCENARIOS: tuple[str, ...] = get_args(ScenarioName)
OBSERVATIONS: tuple[str, ...] = get_args(ObservationKind)
ACTIONS: tuple[str, ...] = get_args(ActionKind)
# Scenarios whose road highway-env builds from lanes_count / vehicles_count / density.
_TRAFFIC_KNOB_SCENARIOS = ("highway", "highway-fast")

# highway-env environment id behind each scenario.
_HIGHWAY_ENV_IDS: dict[str, str] = {
    "highway": "highway-v0",
    "highway-fast": "highway-fast-v0",
    "merge": "merge-v0",
    "roundabout": "roundabout-v0",
}

# The kinematics observation: one row per vehicle, ego first, then the nearest vehicles (sorted by
# distance along the lane, behind included, because lane changes need the follower in the target lane).
KINEMATICS_FEATURES: tuple[str, ...] = (
    "presence",
    "x",
    "y",
    "vx",
    "vy",
    "cos_h",
    "sin_h",
    "lat_off",
    "ang_off",
)
# Fixed normalisation ranges (m, m/s): every value maps linearly to [-1, 1]. Fixed rather than derived
# from the road, so experts and learners can decode the observation without the simulator.
KINEMATICS_RANGES: dict[str, tuple[float, float]] = {
    "x": (-200.0, 200.0),
    "y": (-20.0, 20.0),
    "vx": (-80.0, 80.0),
    "vy": (-80.0, 80.0),
}
LANE_WIDTH_M = 4.0  # highway-env's AbstractLane.DEFAULT_WIDTH
# highway-env's meta-actions, in the order of their indices (DiscreteMetaAction.ACTIONS_ALL).
META_ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
CONTINUOUS_POLICY_FREQUENCY_HZ = 5
# The camera of image scenarios recorded before its settings were: 128 x 64 pixels at 1.75 px/m with the ego
# at 0.3 of the width, 4 frames stacked.
_LEGACY_CAMERA = {"image_size_px": (128, 64), "image_px_per_m": 1.75, "image_ego_x": 0.3, "image_stack": 4}
CAMERA_FIELDS = tuple(_LEGACY_CAMERA)  # the ScenarioConfig fields of the image observation
# The fields an action means something only under: how long it holds, and the set-points meta-actions step through.
DECISION_FIELDS = ("policy_frequency_hz", "target_speeds_mps")


@dataclass(frozen=True)
class ScenarioConfig:
    """A driving scenario: which highway-env road, what the policy sees and how it acts.

    Fields left as None keep highway-env's own default for that scenario, so results stay comparable
    with published ones.
    """

    name: ScenarioName = "highway-fast"
    """Scenario: highway (highway-v0), highway-fast (highway-fast-v0), merge (merge-v0), roundabout."""
    observation: ObservationKind = "kinematics"
    """What the policy sees: kinematics (nearby vehicles' states) or image (stacked grayscale frames)."""
    action: ActionKind = "discrete"
    """How the policy acts: discrete meta-actions or continuous (acceleration, steering)."""
    observed_vehicles: int = 15
    """Rows of the kinematics observation: the ego plus the nearest vehicles (>= 10)."""
    vehicles_count: int | None = None
    """Other vehicles on the road (highway scenarios; default 50 for highway, 20 for highway-fast)."""
    vehicles_density: float | None = None
    """Traffic density multiplier (highway scenarios; default 1)."""
    lanes_count: int | None = None
    """Number of lanes (highway scenarios; default 4 for highway, 3 for highway-fast)."""
    duration_s: float | None = None
    """Episode length in seconds of simulated time (default 40 highway, 30 highway-fast)."""
    policy_frequency_hz: int | None = None
    """Decisions per second of simulated time (default 1 for discrete actions, 5 for continuous)."""
    simulation_frequency_hz: int | None = None
    """Simulation frames per second (default 15 highway, 5 highway-fast)."""
    target_speeds_mps: tuple[float, ...] | None = None
    """Cruise set-points of the discrete meta-actions in m/s (default highway-env's 20, 25, 30)."""
    image_size_px: tuple[int, int] = (128, 64)
    """Image observation: width (along the road) and height of each grayscale frame, in pixels."""
    image_px_per_m: float = 1.75
    """Image observation: pixels per metre of road (vehicles are 5 m long)."""
    image_ego_x: float = 0.3
    """Image observation: where the ego sits across the frame's width, from its left (0) to its right (1) edge;
    traffic moves right to left, so a lower value shows more road ahead and less behind."""
    image_stack: int = 4
    """Image observation: frames stacked, one per decision, newest last."""
    sim: SimCore = dataclasses.field(default="auto", compare=False)
    """Simulation core: batch (drive's compiled core of the highway scenarios, many envs in lockstep), fast (drive's exact accelerated core of every scenario; both bitwise identical to stock), stock (highway-env's own), or auto: batch where it runs the scenario exactly (kinematics observations), else fast."""

    def __post_init__(self) -> None:
        if self.name not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.name!r}: choose one of {', '.join(SCENARIOS)}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(
                f"unknown observation {self.observation!r}: choose one of {', '.join(OBSERVATIONS)}"
            )
        if self.sim not in get_args(SimCore):
            raise ValueError(f"unknown simulation core {self.sim!r}: choose auto, batch, fast or stock")
        if self.action not in ACTIONS:
            raise ValueError(f"unknown action {self.action!r}: choose one of {', '.join(ACTIONS)}")
        if self.observed_vehicles < 10:
            raise ValueError(f"observed_vehicles is {self.observed_vehicles}: use at least 10")
        if self.name not in _TRAFFIC_KNOB_SCENARIOS:
            for knob in ("vehicles_count", "vehicles_density", "lanes_count"):
                if getattr(self, knob) is not None:
                    raise ValueError(
                        f"{knob} applies only to {' and '.join(_TRAFFIC_KNOB_SCENARIOS)}, not {self.name}"
                    )
        for knob in ("vehicles_count", "lanes_count", "policy_frequency_hz", "simulation_frequency_hz"):
            value = getattr(self, knob)
            if value is not None and value < 1:
                raise ValueError(f"{knob} is {value}: use a whole number of at least 1")
        for knob in ("vehicles_density", "duration_s"):
            value = getattr(self, knob)
            if value is not None and not value > 0:
                raise ValueError(f"{knob} is {value}: use a positive number")
        if self.target_speeds_mps is not None:
            speeds = tuple(float(s) for s in self.target_speeds_mps)
            if len(speeds) < 2 or list(speeds) != sorted(speeds) or speeds[0] < 0:
                raise ValueError(
                    "target_speeds_mps must be at least two increasing speeds >= 0, e.g. 10,15,20,25,30"
                )
            object.__setattr__(self, "target_speeds_mps", speeds)
        size = tuple(self.image_size_px)
        if len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in size):
            raise ValueError(f"image_size_px is {self.image_size_px!r}: give [width, height] in whole pixels")
        object.__setattr__(self, "image_size_px", size)
        if self.observation != "image":
            changed = [k for k in CAMERA_FIELDS if getattr(self, k) != CAMERA_DEFAULTS[k]]
            if changed:
                raise ValueError(f"{', '.join(changed)} apply to --observation image only")
        width, height = self.image_size_px
        if width < 64 or height < 64:
            # PilotNet's five unpadded convolutions need 61 pixels each way.
            raise ValueError(f"image size is {width}x{height}: use at least 64x64 pixels")
        if not 0.5 <= self.image_px_per_m < 6.67:
            raise ValueError(f"image_px_per_m is {self.image_px_per_m}: use 0.5 to 6.6 pixels per metre")
        if not 0.0 <= self.image_ego_x <= 1.0:
            raise ValueError(f"image_ego_x is {self.image_ego_x}: use a fraction of the width, 0 to 1")
        if self.image_stack < 1:
            raise ValueError(f"image_stack is {self.image_stack}: stack at least 1 frame")
        if self.action == "continuous" and self.name not in _TRAFFIC_KNOB_SCENARIOS:
            # highway-env 1.12 writes merge's and roundabout's rewards for meta-actions only.
            raise ValueError(f"{self.name} supports discrete actions only: drop --action continuous")
        if self.target_speeds_mps is not None and self.action != "discrete":
            raise ValueError("target_speeds_mps applies to discrete meta-actions only")
        if self.sim in ("batch", "auto"):
            reason = self.batch_unsupported_reason()
            if reason is not None and self.sim == "batch":
                raise ValueError(f"--sim batch: {reason}; --sim fast runs it")
            if self.sim == "auto":  # settled here, so every consumer sees the core that runs
                # Where the batched core is bitwise exact: its image observation is a close approximation,
                # which --sim batch asks for.
                exact = reason is None and self.observation == "kinematics"
                object.__setattr__(self, "sim", "batch" if exact else "fast")

    def batch_unsupported_reason(self) -> str | None:
        """Why the batched core cannot run this scenario, or None when it can."""
        return _batch_unsupported_reason(self.name, tuple(sorted(self.to_dict().items())))

    @property
    def env_id(self) -> str:
        """The gymnasium id drive registers for this scenario."""
        return f"drive/{self.name}-v0"

    def replace(self, **changes: Any) -> ScenarioConfig:
        return dataclasses.replace(self, **changes)

    def with_kinematics(self, **changes: Any) -> ScenarioConfig:
        """The same road and traffic observed as kinematics: the camera settings go back to their defaults."""
        return dataclasses.replace(self, **{**CAMERA_DEFAULTS, "observation": "kinematics", **changes})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScenarioConfig:
        data = dict(data)
        if data.get("observation") == "image":
            for key, value in _LEGACY_CAMERA.items():
                data.setdefault(key, value)
        if data.get("image_size_px") is not None:
            data["image_size_px"] = tuple(data["image_size_px"])
        if data.get("target_speeds_mps") is not None:
            data["target_speeds_mps"] = tuple(data["target_speeds_mps"])
        return cls(**data)

    def to_highway_config(self) -> dict[str, Any]:
        """The highway-env config dict for this scenario, merged over the env's own defaults."""
        defaults = _highway_env_class(self.name).default_config()
        config: dict[str, Any] = {}
        if self.observation == "kinematics":
            config["observation"] = {
                "type": "Kinematics",
                "vehicles_count": self.observed_vehicles,
                "features": list(KINEMATICS_FEATURES),
                "features_range": {k: list(v) for k, v in KINEMATICS_RANGES.items()},
                "absolute": False,
                "normalize": True,
                "clip": True,
                "see_behind": True,
                "order": "sorted",
            }
        else:
            config["observation"] = {
                "type": "GrayscaleObservation",
                "observation_shape": self.image_size_px,
                "stack_size": self.image_stack,
                "weights": [0.2989, 0.5870, 0.1140],
                "scaling": self.image_px_per_m,
                "centering_position": [self.image_ego_x, 0.5],
            }
        if self.action == "discrete":
            action = dict(defaults["action"], type="DiscreteMetaAction")
            if self.target_speeds_mps is not None:
                action["target_speeds"] = list(self.target_speeds_mps)
        else:
            action = {"type": "ContinuousAction", "longitudinal": True, "lateral": True, "clip": True}
            # highway-env's 1 Hz default would hold one steering command for a whole second, which no
            # lateral controller keeps stable at 30 m/s; continuous control decides 5 times a second.
            config["policy_frequency"] = CONTINUOUS_POLICY_FREQUENCY_HZ
        config["action"] = action
        for key, value in (
            ("vehicles_count", self.vehicles_count),
            ("vehicles_density", self.vehicles_density),
            ("lanes_count", self.lanes_count),
            ("duration", self.duration_s),
            ("policy_frequency", self.policy_frequency_hz),
            ("simulation_frequency", self.simulation_frequency_hz),
        ):
            if value is not None:
                config[key] = value
        return config

    def resolved(self) -> dict[str, Any]:
        """Every highway-env setting in effect (defaults included), for records and model cards."""
        config = _highway_env_class(self.name).default_config()
        config.update(self.to_highway_config())
        return config

    @property
    def target_speeds(self) -> np.ndarray:
        """The meta-action cruise set-points in effect, m/s (discrete actions)."""
        return np.asarray(
            self.resolved()["action"].get("target_speeds", _default_target_speeds()), dtype=float
        )

    @property
    def episode_duration_s(self) -> float | None:
        """Simulated seconds after which an episode is truncated; None where the road's end ends it (merge)."""
        duration = self.resolved().get("duration")
        return float(duration) if duration is not None else None

    @property
    def effective_policy_frequency_hz(self) -> int:
        """Decisions per second in effect (defaults included)."""
        return int(self.resolved()["policy_frequency"])

    @property
    def effective_simulation_frequency_hz(self) -> int:
        """Simulation frames per second in effect (defaults included)."""
        return int(self.resolved()["simulation_frequency"])

    @property
    def effective_lanes_count(self) -> int:
        """Lanes of the road: the setting in effect on the highway scenarios, 2 on merge and roundabout."""
        return int(self.resolved().get("lanes_count", 2))

    @property
    def policy_dt_s(self) -> float:
        return 1.0 / self.effective_policy_frequency_hz


# The image observation's settings where none are given.
CAMERA_DEFAULTS: dict[str, Any] = {k: ScenarioConfig.__dataclass_fields__[k].default for k in CAMERA_FIELDS}

# Settings of a resolved highway-env config (a report's `scenario_config`) that say how the ego acts, not what
# traffic it meets: reports that differ only in them compare the same traffic.
_ACTING_KEYS = ("action", "policy_frequency")


@functools.lru_cache(maxsize=256)
def _batch_unsupported_reason(name: str, fields: tuple[tuple[str, Any], ...]) -> str | None:
    from drive.sim.batch.core import unsupported_reason

    settings = dict(fields) | {"sim": "fast"}
    return unsupported_reason(name, ScenarioConfig.from_dict(settings).resolved())


def traffic_settings(highway_config: dict[str, Any]) -> dict[str, Any]:
    """A resolved highway-env config without the settings of how the ego acts."""
    return {k: v for k, v in highway_config.items() if k not in _ACTING_KEYS}


def offered_combinations() -> list[tuple[str, str, str]]:
    """Every (scenario, observation, action) drive offers."""
    return [
        (name, observation, action)
        for name in SCENARIOS
        for observation in OBSERVATIONS
        for action in ACTIONS
        if action == "discrete" or name in _TRAFFIC_KNOB_SCENARIOS
    ]


def _default_target_speeds() -> np.ndarray:
    from highway_env.vehicle.controller import MDPVehicle

    return np.asarray(MDPVehicle.DEFAULT_TARGET_SPEEDS, dtype=float)


def _highway_env_class(name: str) -> Any:
    import highway_env  # noqa: F401  (registers highway-env's ids)

    spec = gym.spec(_HIGHWAY_ENV_IDS[name])
    module, _, cls = str(spec.entry_point).partition(":")
    return getattr(__import__(module, fromlist=[cls]), cls)


def make_env(scenario: ScenarioConfig, render_mode: str | None = None) -> gym.Env:
    """Build the gymnasium env for a scenario, with the standard wrappers (time limit, order enforcing)."""
    if scenario.sim == "batch" and render_mode is not None:
        raise ValueError("the batched core does not render: --sim fast renders the same episodes")
    return gym.make(scenario.env_id, render_mode=render_mode, **scenario.to_dict())


def make_vector_env(scenario: ScenarioConfig, num_envs: int) -> gym.vector.VectorEnv:
    """`num_envs` envs of a scenario in lockstep: the batched core for `sim="batch"`, else the chosen
    exact core in gymnasium's SyncVectorEnv (what `gym.make_vec(scenario.env_id, ...)` returns)."""
    if scenario.sim == "batch":
        from drive.sim.batch.env import spaces_of
        from drive.sim.batch.vector import BatchVectorEnv

        config = scenario.resolved()
        return BatchVectorEnv(make_batch_core(scenario, num_envs), *spaces_of(config))
    fields = scenario.to_dict()
    return gym.vector.SyncVectorEnv([lambda: gym.make(scenario.env_id, **fields) for _ in range(num_envs)])


def make_sb3_vec_env(
    scenario: ScenarioConfig,
    num_envs: int,
    crash_replay: float = 0.0,
    replay_seed: int = 0,
    crash_rewind: int = 0,
    densities: tuple[float, ...] | None = None,
) -> Any:
    """The batched core as an SB3 VecEnv of `num_envs` envs (`PPO("MlpPolicy", venv)` trains on it); a share
    `crash_replay` of its episodes drive a crashed episode's traffic again (`CrashReplay`, seeded by
    `replay_seed`), from its spawn or `crash_rewind` decisions before the crash; `densities` splits the envs
    over traffic densities (see `make_batch_core`)."""
    if scenario.sim != "batch":
        raise ValueError(f"make_sb3_vec_env runs the batched core: got sim={scenario.sim!r}")
    from drive.sim.batch.env import spaces_of
    from drive.sim.batch.vec_env import BatchVecEnv, CrashReplay

    replay = CrashReplay(crash_replay, replay_seed, crash_rewind) if crash_replay else None
    core = make_batch_core(scenario, num_envs, densities)
    return BatchVecEnv(core, *spaces_of(scenario.resolved()), replay)


def crash_replay_of(venv: Any) -> Any:
    """The `CrashReplay` of an SB3 VecEnv on the batched core, through its wrappers (None: it has none)."""
    return getattr(venv.unwrapped, "crash_replay", None)


def traced_core_of(venv: Any) -> Any:
    """The batched core under an SB3 VecEnv, set to keep each step's simulation frames in its `trace` (None: the
    VecEnv is not on the batched core)."""
    inner = venv.unwrapped
    if not hasattr(inner, "record_trace"):
        return None
    inner.record_trace = True
    return inner.core


def make_batch_core(
    scenario: ScenarioConfig, num_envs: int, densities: tuple[float, ...] | None = None
) -> Any:
    """The batched core of `num_envs` envs of a scenario (`BatchCore`), for those who step it themselves;
    `densities` splits the envs over traffic densities in place of the scenario's (env e at densities[e % k])."""
    from drive.sim.batch.core import BatchCore

    return BatchCore(scenario.name, scenario.resolved(), num_envs, _default_target_speeds(), densities)


def _make_highway_env(render_mode: str | None = None, **scenario_fields: Any) -> gym.Env:
    """gymnasium entry point of the `drive/...` ids: keyword arguments are ScenarioConfig fields."""
    # Headless rendering: highway-env's frames come out all black under SDL's "dummy" video driver (a
    # common headless setting); its "offscreen" driver draws them.
    if os.environ.get("SDL_VIDEODRIVER", "dummy") == "dummy":
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    scenario = ScenarioConfig.from_dict(scenario_fields)
    if scenario.sim == "batch":
        from drive.sim.batch.env import BatchEnv

        return BatchEnv(scenario.name, scenario.resolved(), _default_target_speeds())
    env_class = _highway_env_class(scenario.name)
    if scenario.sim == "fast":
        from drive.sim import fast_env_class

        env_class = fast_env_class(env_class)
    return env_class(config=scenario.to_highway_config(), render_mode=render_mode)


def _make_vector_env(num_envs: int = 1, **scenario_fields: Any) -> gym.vector.VectorEnv:
    """gymnasium vector entry point of the `drive/...` ids: the batched core unless `sim` names another
    (merge and roundabout run on the exact core, in a SyncVectorEnv)."""
    return make_vector_env(ScenarioConfig.from_dict(scenario_fields), num_envs)


def register_envs() -> None:
    """Register `drive/<scenario>-v0` for every scenario (idempotent)."""
    for name in SCENARIOS:
        env_id = f"drive/{name}-v0"
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=_make_highway_env,
            vector_entry_point=_make_vector_env,
            kwargs={"name": name},
            # highway-env ends episodes itself through `duration` (truncated); no extra TimeLimit.
            max_episode_steps=None,
            disable_env_checker=True,
        )
