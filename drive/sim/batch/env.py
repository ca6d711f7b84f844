"""One episode of the batched core as a gymnasium `Env`: what `make_env` returns for `--sim batch`.

It is a `BatchCore` of one env with highway-env's single-env conventions: `reset(seed=...)` as
`AbstractEnv.reset`, `step` returning highway-env's info, `config` the resolved highway-env config.

For the frame source (`drive.sim.frames`), `road` and `vehicle` are read-only views of the core's state
with the attributes it reads from highway-env's objects (positions, lanes, rectangles, neighbour search),
on highway-env's own lane objects. A recorder hooks `road.step`, as on the exact core; while one is
hooked, each step replays its simulation frames through the views, so the records are the exact core's.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from drive.sim.batch import dynamics
from drive.sim.batch.core import FEATURES, BatchCore
from drive.sim.batch.frames import Lanes, TraceRecorder, ego_state, env_state


def spaces_of(config: dict[str, Any]) -> tuple[gym.Space, gym.Space]:
    """The observation and action spaces highway-env builds for `config` (kinematics, meta or continuous)."""
    settings = config["observation"]
    if settings["type"] == "GrayscaleObservation":
        shape = (int(settings["stack_size"]), *(int(v) for v in settings["observation_shape"]))
        observation: gym.Space = gym.spaces.Box(low=0, high=255, shape=shape, dtype=np.uint8)
    else:
        rows = int(settings["vehicles_count"])
        observation = gym.spaces.Box(low=-np.inf, high=np.inf, shape=(rows, len(FEATURES)), dtype=np.float32)
    if config["action"]["type"] == "ContinuousAction":
        return observation, gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return observation, gym.spaces.Discrete(5)


class VehicleView:
    """One vehicle of the core, as the frame source reads a highway-env vehicle."""

    LENGTH = dynamics.LENGTH
    WIDTH = dynamics.WIDTH

    def __init__(self, road: RoadView, index: int) -> None:
        self.road, self.index = road, index
        self.position: np.ndarray = np.zeros(2)
        self.heading = self.speed = 0.0
        self.crashed = False
        self.lane_index: tuple[str, str, int] = ("0", "1", 0)
        self.lane: Any = None
        self.action: dict[str, float] = {}

    def polygon(self) -> np.ndarray:
        corners = np.empty((5, 2))
        dynamics.rectangle(float(self.position[0]), float(self.position[1]), self.heading, corners)
        return corners


class RoadView:
    """Env `e`'s road for the frame source: highway-env's straight-road network and the vehicle views."""

    def __init__(self, network: Any, core: BatchCore, e: int = 0) -> None:
        self.network, self.core, self.e = network, core, e
        self.vehicles = [VehicleView(self, i) for i in range(int(core.count[e]))]
        self._lanes = [network.get_lane(("0", "1", k)) for k in range(core.lanes)]

    def show(self, state: np.ndarray | None = None) -> None:
        """Point the views at the env's current state, or at one traced frame (vehicles x 6)."""
        core, e = self.core, self.e
        if state is None:
            state = env_state(core, e)
        for vehicle, (x, y, heading, speed, lane, crashed) in zip(
            self.vehicles, state.tolist(), strict=False
        ):
            vehicle.position = np.array([x, y])
            vehicle.heading, vehicle.speed, vehicle.crashed = heading, speed, bool(crashed)
            vehicle.lane_index, vehicle.lane = ("0", "1", int(lane)), self._lanes[int(lane)]
        ego = self.vehicles[0]
        ego.action = {"steering": float(core.steering[e, 0]), "acceleration": float(core.acceleration[e, 0])}
        if not core.continuous:  # an MDPVehicle's set-points; the continuous ego has none
            ego.target_lane_index = ("0", "1", int(core.target_lane[e, 0]))  # type: ignore[attr-defined]
            ego.target_speed = float(core.target_speed[e, 0])  # type: ignore[attr-defined]

    def neighbour_vehicles(self, vehicle: VehicleView, lane_index: Any = None) -> tuple[Any, Any]:
        lane = (lane_index or vehicle.lane_index)[2]
        positions = np.array([v.position for v in self.vehicles])
        count = len(self.vehicles)
        members = np.empty((self.core.lanes, count), dtype=bool)
        dynamics.lane_members(positions[:, 0], positions[:, 1], count, self.core.lanes, members)
        front, rear = dynamics.neighbours(positions[:, 0], members, count, vehicle.index, lane)
        return (self.vehicles[front] if front >= 0 else None, self.vehicles[rear] if rear >= 0 else None)

    def step(self, dt: float) -> None:
        """Nothing to simulate here (the core did); the frame source hooks this to take its records."""

    @property
    def hooked(self) -> bool:
        return "step" in self.__dict__


class EnvView:
    """Env `e` of a core as the frame source and the experts read one highway-env env: the resolved
    `config`, the spaces, and read-only `road` and `vehicle` views of its current episode.

    It does not step: whoever steps the core calls `begin` after the env's reset and `after_step` after each
    of its steps. `frame_recorder` and `ego_state` are the batched core's own frame source
    (`drive.sim.batch.frames`); a `FrameRecorder` hooked to `road.step` works too, through the views:
    `after_step` replays the step's frames through them.
    """

    render_mode = None

    def __init__(self, core: BatchCore, e: int, config: dict[str, Any], network: Any) -> None:
        self.core, self.e, self.config, self._network = core, e, config, network
        self.observation_space, self.action_space = spaces_of(config)
        self._lanes = Lanes(network, core.lanes)
        self._road: RoadView | None = None  # built when read, once per episode, as highway-env builds roads
        self._stale = False
        self.recorder: TraceRecorder | None = None
        self.lockstep: Any = None
        """What a batched rollout shares between its envs (one policy forward pass per step); None alone."""

    @property
    def unwrapped(self) -> EnvView:
        return self

    @property
    def road(self) -> RoadView:
        if self._road is None:
            self._road, self._stale = RoadView(self._network, self.core, self.e), True
        if self._stale:
            self._road.show()
            self._stale = False
        return self._road

    @property
    def vehicle(self) -> VehicleView:
        return self.road.vehicles[0]

    def begin(self) -> None:
        self._road, self.recorder = None, None

    def frame_recorder(self) -> TraceRecorder:
        return TraceRecorder(self, self._lanes)

    def ego_state(self) -> dict[str, float]:
        return ego_state(self.core, self.e, self._lanes)

    @property
    def wants_trace(self) -> bool:
        return self.recorder is not None or (self._road is not None and self._road.hooked)

    def after_step(self) -> None:
        if self.recorder is not None:
            self.recorder.add_step()
        road = self._road
        if road is not None and road.hooked:
            self._stale = False  # the replay points the views at each frame in turn; reads must not refresh
            for frame in self.core.trace[self.e]:
                road.show(frame)
                road.step(self.core.dt)
        self._stale = True

    def kinematics(self, rows: int, ranges: np.ndarray) -> np.ndarray:
        """drive's kinematics observation of this env's ego (`rows` vehicles, `ranges` of x, y, vx, vy)."""
        mask = np.zeros(self.core.num_envs, dtype=bool)
        mask[self.e] = True
        return self.core.kinematics(rows, ranges, mask)[self.e]


def straight_road(lanes: int) -> Any:
    """highway-env's road network of the straight-road scenarios."""
    from highway_env.road.road import RoadNetwork

    return RoadNetwork.straight_road_network(lanes, speed_limit=dynamics.SPEED_LIMIT)


class BatchEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, name: str, config: dict[str, Any], default_target_speeds: np.ndarray):
        self.config = config
        self.core = BatchCore(name, config, 1, default_target_speeds)
        self.view = EnvView(self.core, 0, config, straight_road(self.core.lanes))
        self.observation_space, self.action_space = self.view.observation_space, self.view.action_space
        self.render_mode = None

    @property
    def road(self) -> RoadView:
        return self.view.road

    @property
    def vehicle(self) -> VehicleView:
        return self.view.vehicle

    def kinematics(self, rows: int, ranges: np.ndarray) -> np.ndarray:
        return self.view.kinematics(rows, ranges)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"the batched core takes no reset options (got {sorted(options)})")
        observation = self.core.reset(seeds=[seed])[0]
        self.view.begin()
        return observation, self.core.ego_info(0, None, self.core.rewards()[1][0])

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        actions = np.asarray(action)[None] if self.core.continuous else np.array([int(action)])
        result = self.core.step(actions, trace=self.view.wants_trace)
        self.view.after_step()
        info = self.core.ego_info(0, action, result.reward_terms[0])
        return (
            result.observations[0],
            float(result.rewards[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            info,
        )
