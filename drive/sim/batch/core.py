"""`BatchCore`: N highway episodes as arrays, stepped in lockstep by compiled kernels.

The state of env e lives in row e of (envs, vehicles) arrays, the ego in column 0 and traffic after it in
road order. Spawning is `HighwayEnv._create_vehicles` written out for the straight road: the same draws
from each env's generator, in the same order, with the same arithmetic (`Vehicle.create_random`,
`IDMVehicle.randomize_behavior`), so seed s gives the road that `env.reset(seed=s)` gives. Stepping,
observing and rewarding are the kernels of `dynamics` and `observe`.

Supported: highway and highway-fast with the kinematics or the image observation, meta-actions
(MDPVehicle) or continuous actions (Vehicle), and every --lanes/--vehicles/--density/--duration/
--target-speeds setting. Past the road's 10 km end highway-env finds no next road and keeps each
vehicle's lane, as the core does. `unsupported_reason` names anything else, and `--sim fast` runs it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.utils import seeding

# highway-env's settings the core reproduces; any other value of these keys is refused.
_MODELLED = {
    "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
    "controlled_vehicles": 1,
    "initial_lane_id": None,
    "show_trajectories": False,
    "manual_control": False,
    "offroad_terminal": False,
    "neighbour_vehicles_connected_lanes": False,
    "normalize_reward": True,
}

# The kinematics observation the core builds (drive's: envs.ScenarioConfig.to_highway_config).
FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h", "lat_off", "ang_off")
_OBSERVATION = {"absolute": False, "normalize": True, "clip": True, "see_behind": True, "order": "sorted"}
_ACTIONS = ("DiscreteMetaAction", "ContinuousAction")
_IMAGE_KEYS = ("observation_shape", "stack_size", "weights", "scaling", "centering_position")
SCENARIOS = ("highway", "highway-fast")


def unsupported_reason(name: str, config: dict[str, Any]) -> str | None:
    """Why the batched core cannot run scenario `name` with the resolved highway-env `config`, or None."""
    if name not in SCENARIOS:
        return f"the batched core simulates {' and '.join(SCENARIOS)}, not {name}"
    observation = config["observation"]
    if observation.get("type") == "GrayscaleObservation":
        unknown = set(observation) - {"type", *_IMAGE_KEYS}
        if unknown:
            return f"the batched core does not model the image observation's {', '.join(sorted(unknown))}"
        if int(0.3 * float(observation.get("scaling") or config["scaling"])) > 1:  # LaneGraphics.STRIPE_WIDTH
            return "the batched core draws 1-pixel lane lines: use an image scaling below 6.67"
        observation = {}
    elif observation.get("type") != "Kinematics":
        return f"the batched core builds the kinematics and grayscale observations, not {observation.get('type')}"
    elif tuple(observation.get("features", ())) != FEATURES or set(
        observation.get("features_range", {})
    ) != set(FEATURES[1:5]):
        return "the batched core builds drive's kinematics features and ranges only"
    for key, value in _OBSERVATION.items() if observation else ():
        if observation.get(key) != value:
            return f"the batched core does not model the observation's {key}={observation.get(key)!r}"
    action = config["action"]
    if action.get("type") not in _ACTIONS:
        return f"the batched core does not model the {action.get('type')} action"
    if not (action.get("longitudinal", True) and action.get("lateral", True)):
        return "the batched core models actions with both their longitudinal and lateral parts"
    if action["type"] == "ContinuousAction" and not action.get("clip", True) or action.get("dynamical"):
        return "the batched core models clipped continuous actions of the kinematic vehicle"
    for key, value in _MODELLED.items():
        if config.get(key) != value:
            return f"the batched core does not model {key}={config.get(key)!r}"
    return None


@dataclass
class StepResult:
    observations: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    reward_terms: np.ndarray  # (envs, 4): collision, right lane, high speed, on road


REWARD_TERMS = ("collision_reward", "right_lane_reward", "high_speed_reward", "on_road_reward")

# BatchCore's arrays that hold an env's state between decisions; the generator matters only at a spawn.
_STATE_ARRAYS = (
    "x", "y", "heading", "speed", "lane", "target_lane", "target_speed", "has_target", "speed_index",
    "timer", "delta", "steering", "acceleration", "crashed", "impact", "has_impact", "count", "time",
)  # fmt: skip


class BatchCore:
    """`num_envs` episodes of one scenario; `reset` and `step` work on all envs or on a mask of them."""

    def __init__(
        self,
        name: str,
        config: dict[str, Any],
        num_envs: int,
        default_target_speeds: np.ndarray,
        densities: tuple[float, ...] | None = None,
    ):
        """`config`: the resolved highway-env config of scenario `name` (ScenarioConfig.resolved()). `densities`
        splits the envs over traffic densities in place of the config's (env e spawns at densities[e % k])."""
        reason = unsupported_reason(name, config)
        if reason is not None:
            raise ValueError(f"{reason}: --sim fast runs it")
        if num_envs < 1:
            raise ValueError(f"num_envs is {num_envs}: use at least 1")
        from drive.sim.batch import dynamics, observe  # compiled on first use (cached on disk)

        self._dynamics, self._observe = dynamics, observe
        self.num_envs = num_envs
        self.lanes = int(config["lanes_count"])
        self.traffic = int(config["vehicles_count"])
        mix = densities or (config["vehicles_density"],)
        if not all(math.isfinite(d) and d > 0 for d in mix):
            raise ValueError(f"traffic densities {list(mix)}: use positive numbers, e.g. 1,1.75")
        self.densities = np.array([mix[e % len(mix)] for e in range(num_envs)], dtype=float)
        self.ego_spacing = config["ego_spacing"]
        # Vehicle.create_random's spacing factor, computed by numpy as there.
        self.spacing_factor = float(np.exp(-5 / 40 * self.lanes))
        self.continuous = config["action"]["type"] == "ContinuousAction"
        self.target_speeds = np.asarray(
            config["action"].get("target_speeds", default_target_speeds), dtype=float
        )
        self.frames = int(config["simulation_frequency"] // config["policy_frequency"])
        self.dt = 1 / config["simulation_frequency"]
        self.policy_period = 1 / config["policy_frequency"]
        self.duration = config["duration"]
        self.traffic_collides = name != "highway-fast"  # HighwayEnvFast: only the ego checks collisions
        observation = config["observation"]
        self.images = observation["type"] == "GrayscaleObservation"
        self.rows = int(observation.get("vehicles_count", 0))
        if not self.images:
            ranges = observation["features_range"]
            self.ranges = np.array([ranges[f] for f in ("x", "y", "vx", "vy")], dtype=float)
        self.reward_weights = np.array(
            [config["collision_reward"], config["right_lane_reward"], config["high_speed_reward"]],
            dtype=float,
        )
        self.speed_range = np.asarray(config["reward_speed_range"], dtype=float)
        n, v = num_envs, self.traffic + 1
        self.x, self.y = np.zeros((n, v)), np.zeros((n, v))
        self.heading, self.speed = np.zeros((n, v)), np.zeros((n, v))
        self.lane, self.target_lane = np.zeros((n, v), dtype=np.int64), np.zeros((n, v), dtype=np.int64)
        self.target_speed, self.has_target = np.zeros((n, v)), np.zeros((n, v), dtype=bool)
        self.speed_index = np.zeros(n, dtype=np.int64)
        self.timer, self.delta = np.zeros((n, v)), np.zeros((n, v))
        self.steering, self.acceleration = np.zeros((n, v)), np.zeros((n, v))
        self.crashed = np.zeros((n, v), dtype=bool)
        self.impact, self.has_impact = np.zeros((n, v, 2)), np.zeros((n, v), dtype=bool)
        self.count = np.zeros(n, dtype=np.int64)
        self.time = np.zeros(n)
        self.trace = np.zeros((n, 0, v, 6))
        self.generators: list[np.random.Generator | None] = [None] * n
        # Each env's generator state just before its episode's spawn: all an episode's randomness, so
        # `reset(replays=...)` can drive the same traffic again.
        self.spawn_states: list[dict[str, Any] | None] = [None] * n
        if self.images:
            from drive.sim.batch.raster import Rasteriser

            settings = observation | {"scaling": observation.get("scaling") or config["scaling"]}
            self.rasteriser = Rasteriser(settings, config["centering_position"], n, self.lanes)

    # -- reset -------------------------------------------------------------------------------------------

    def reset(
        self,
        mask: np.ndarray | None = None,
        seeds: list[int | None] | None = None,
        replays: list[dict[str, Any] | None] | None = None,
    ) -> np.ndarray:
        """Start a new episode in each env of `mask` (all by default); `seeds[e]` reseeds env e's generator
        as `env.reset(seed=...)` does, None continues it. `replays[e]`, an earlier episode's `spawn_states`
        entry, drives that episode's traffic again, and `{"part_way": {name: row}}` (rows of `state_arrays`)
        starts env e where that state was, part-way through an episode; both leave env e's generator where it
        was. Returns every env's observation (an image stack starts empty)."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        for e in np.flatnonzero(mask).tolist():
            replay = None if replays is None else replays[e]
            if replay is not None and "part_way" in replay:
                self.spawn_states[e] = None  # an episode begun part-way has no spawn of its own
                self._restore(e, replay["part_way"])
                continue
            density = float(self.densities[e])
            if replay is not None:
                spawn = dict(replay)
                density = float(spawn.pop("density", density))
                generator = np.random.Generator(getattr(np.random, spawn["bit_generator"])())
                generator.bit_generator.state = spawn
            else:
                seed = None if seeds is None else seeds[e]
                if seed is not None or self.generators[e] is None:
                    self.generators[e] = seeding.np_random(seed)[0]
                generator = self.generators[e]
                assert generator is not None
            self.spawn_states[e] = dict(generator.bit_generator.state) | {"density": density}
            self._spawn(e, generator, density)
        return self.observe(mask, restart=True)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Every array that holds the envs' state between two decisions (row e: env e), by name: what `reset`
        restores from a `replays` entry that holds `{"part_way": ...}`."""
        return {name: getattr(self, name) for name in _STATE_ARRAYS}

    def _restore(self, e: int, state: dict[str, Any]) -> None:
        for name, rows in self.state_arrays().items():
            rows[e] = np.asarray(state[name], dtype=rows.dtype)

    def _spawn(self, e: int, rng: np.random.Generator, density: float) -> None:
        for rows in (self.x, self.y, self.heading, self.speed, self.steering, self.acceleration, self.timer):
            rows[e] = 0.0
        self.delta[e], self.target_speed[e], self.impact[e] = 0.0, 0.0, 0.0
        self.crashed[e], self.has_impact[e], self.has_target[e] = False, False, False
        self.time[e] = 0
        # The draws of Vehicle.create_random, in its order. Its three `choice`s of the road's start node, end
        # node and lane draw as one `integers(lanes)` does (a one-element choice draws nothing), and
        # `uniform(a, b)` is a + (b - a) * random(): the same values, the generator left in the same state.
        n = self.traffic + 1
        lanes_drawn, uniforms = np.zeros(n, dtype=np.int64), np.zeros((n, 3))
        lanes_drawn[0], uniforms[0, 1] = rng.integers(self.lanes), rng.random()
        for i in range(1, n):
            lanes_drawn[i] = rng.integers(self.lanes)
            uniforms[i] = rng.random(3)  # speed, gap, then randomize_behavior's delta
        self._dynamics.place_vehicles(
            e, lanes_drawn, uniforms, self.lanes, self.spacing_factor, self.ego_spacing, 1 / density,
            not self.continuous, self.target_speeds,
            self.x, self.y, self.speed, self.lane, self.target_lane, self.target_speed, self.has_target,
            self.speed_index, self.timer, self.delta,
        )  # fmt: skip
        self.count[e] = n

    # -- step --------------------------------------------------------------------------------------------

    def commands(self, actions: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """ContinuousAction.get_action for every env: [-1, 1]^2 to (acceleration m/s^2, steering rad), in
        the actions' own float type as highway-env computes it, then as float64. A list holds one action per
        env, each computed in its own type (a policy's float32 beside an expert's float64)."""
        if isinstance(actions, list):
            rows = [np.asarray(action).reshape(2) for action in actions]
            out = np.zeros((len(rows), 2))
            for dtype in {row.dtype for row in rows}:
                same = [e for e, row in enumerate(rows) if row.dtype == dtype]
                out[same] = self.commands(np.stack([rows[e] for e in same]))
            return out
        actions = np.asarray(actions)
        if not np.all(np.isfinite(actions)):
            raise ValueError("continuous actions must be finite: got NaN or infinity")
        actions = np.clip(actions, -1, 1)
        acceleration = -5 + (actions[:, 0] - -1) * (5.0 - -5) / (1 - -1)
        steering = -np.pi / 4 + (actions[:, 1] - -1) * (np.pi / 4 - -np.pi / 4) / (1 - -1)
        return np.stack([acceleration, steering], axis=1).astype(np.float64)

    def step(
        self, actions: np.ndarray | list[np.ndarray], mask: np.ndarray | None = None, trace: bool = False
    ) -> StepResult:
        """One policy step of every env in `mask` (all by default) with `actions` (envs,) or (envs, 2), or
        for continuous actions a list of one per env (see `commands`).

        With `trace`, `self.trace` holds each simulation frame's vehicle states afterwards (envs, frames,
        vehicles, 6: x, y, heading, speed, lane, crashed)."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if self.continuous:
            commands, meta = self.commands(actions), np.zeros(self.num_envs, dtype=np.int64)
        else:
            commands, meta = np.zeros((self.num_envs, 2)), np.asarray(actions, dtype=np.int64).reshape(-1)
        self.time[mask] += self.policy_period
        shape = (self.num_envs, self.frames if trace else 0, self.traffic + 1, 6)
        self.trace = np.zeros(shape)
        self._dynamics.simulate(
            mask, meta, commands, self.continuous,
            self.x, self.y, self.heading, self.speed, self.lane, self.target_lane, self.target_speed,
            self.has_target, self.speed_index, self.timer, self.delta, self.steering, self.acceleration,
            self.crashed, self.impact, self.has_impact, self.count,
            self.lanes, self.target_speeds, self.frames, self.dt, self.traffic_collides, self.trace,
        )  # fmt: skip
        observations = self.observe(mask)
        rewards, terms = self.rewards(mask)
        terminated = self.crashed[:, 0].copy()
        truncated = self.time >= self.duration
        return StepResult(observations, rewards, terminated & mask, truncated & mask, terms)

    def rewards(self, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """HighwayEnv's reward of each env's current state, and its terms (envs, 4)."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        rewards, terms = np.zeros(self.num_envs), np.zeros((self.num_envs, 4))
        self._observe.rewards(
            mask, self.x, self.y, self.heading, self.speed, self.lane, self.target_lane, self.crashed,
            not self.continuous, self.lanes, self.reward_weights, self.speed_range, True, rewards, terms,
        )  # fmt: skip
        return rewards, terms

    def observe(self, mask: np.ndarray | None = None, restart: bool = False) -> np.ndarray:
        """Every env's observation, updated for those in `mask`; `restart`: their episodes just began
        (an image stack starts empty)."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if self.images:
            return self.rasteriser.draw(self, mask, mask if restart else np.zeros_like(mask))
        return self.kinematics(self.rows, self.ranges, mask)

    def kinematics(self, rows: int, ranges: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """drive's kinematics observation of each env (`rows` vehicles, `ranges` of x, y, vx, vy), as
        FastKinematicObservation builds it; image scenarios' experts read it."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        out = np.zeros((self.num_envs, rows, len(FEATURES)), dtype=np.float32)
        self._observe.observe(
            mask, self.x, self.y, self.heading, self.speed, self.lane, self.count, ranges, out
        )
        return out

    def ego_info(self, e: int, action: Any, terms: np.ndarray) -> dict[str, Any]:
        """highway-env's step info for env e: speed, crashed, action and the reward terms."""
        return {
            "speed": float(self.speed[e, 0]),
            "crashed": bool(self.crashed[e, 0]),
            "action": action,
            "rewards": dict(zip(REWARD_TERMS, terms.tolist(), strict=True)),
        }
