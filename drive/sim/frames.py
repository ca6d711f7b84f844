"""The frame source: what is recorded of the simulator at every simulation frame and policy step, as plain arrays.

A policy step spans several simulation frames (5 on highway-fast, 15 on highway); lane changes and
braking happen between policy steps, so the metrics of `drive.metrics` read these per-frame arrays,
never the simulator. `FrameRecorder` hooks the road's `step` of one episode and appends one row per frame
(and, when asked, the rendered image); `ego_state` gives the ego's signals at a policy step. This module and
the cores beside it are the only readers of highway-env's roads and vehicles: a second core provides the
same records, and metrics, reports and datasets work unchanged.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np

# Nearest other vehicles kept per frame, within NEIGHBOUR_RADIUS_M (enough for TTC and at-fault checks).
N_NEIGHBOURS = 8
NEIGHBOUR_RADIUS_M = 100.0
# Tolerance of the drivable-area check, as in nuPlan.
DRIVABLE_TOLERANCE_M = 0.3

# Per-frame ego signals and their units; every array has one row per recorded frame.
EGO_FRAME_SIGNALS: dict[str, str] = {
    "t_s": "s since reset",
    "x_m": "m, world",
    "y_m": "m, world",
    "heading_rad": "rad, world",
    "speed_mps": "m/s",
    "length_m": "m",
    "width_m": "m",
    "segment": "road segment (from, to node pair) as a small integer, stable within an episode",
    "lane": "lane index within its road segment, -1 if none",
    "lane_offset_m": "m, lateral offset from the current lane's centre (left negative)",
    "target_lane_offset_m": "m, lateral offset from the centre of the lane the ego is heading for",
    "heading_error_rad": "rad, heading minus the current lane's heading, in (-pi, pi]",
    "ds_m": "m, progress along the road since the previous frame (negative when backing up)",
    "speed_limit_mps": "m/s, the current lane's limit",
    "target_speed_mps": "m/s, the meta-action set-point (NaN for continuous control)",
    "on_road": "bool, every corner on some lane within the tolerance",
    "spans_lanes": "bool, some corner outside the current lane",
    "changing_lane": "bool, the ego heads for another lane",
    "leader_gap_m": "m, bumper-to-bumper gap to the vehicle ahead in the lane (inf if none)",
    "leader_speed_mps": "m/s, its speed (NaN if none)",
    "traffic_speed_mps": "m/s, mean speed of other vehicles within 100 m (NaN if none)",
    "crashed": "bool",
}
# Per-frame arrays of shape (frames, N_NEIGHBOURS), nearest first, padded with NaN (-1 for ids).
NEIGHBOUR_FRAME_SIGNALS: dict[str, str] = {
    "nb_id": "index of the vehicle on the road, stable within an episode",
    "nb_x_m": "m, world",
    "nb_y_m": "m, world",
    "nb_heading_rad": "rad, world",
    "nb_speed_mps": "m/s",
    "nb_length_m": "m",
    "nb_width_m": "m",
    "nb_crashed": "1.0 if crashed",
}
_BOOL_SIGNALS = ("on_road", "spans_lanes", "changing_lane", "crashed")


def _wrap_angle(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _on_some_lane(road: Any, point: np.ndarray, first: Any) -> bool:
    if first.on_lane(point, margin=DRIVABLE_TOLERANCE_M):
        return True
    return any(lane.on_lane(point, margin=DRIVABLE_TOLERANCE_M) for lane in road.network.lanes_list())


def on_road(road: Any, vehicle: Any, corners: np.ndarray | None = None) -> bool:
    """drive's one meaning of on-road (nuPlan's drivable area): every corner of the vehicle's box lies on some
    lane, within DRIVABLE_TOLERANCE_M. highway-env's own `vehicle.on_road` tests only the centre point."""
    corners = vehicle.polygon()[:4] if corners is None else corners
    return all(_on_some_lane(road, corner, vehicle.lane) for corner in corners)


def step_periods(env: Any) -> tuple[float, float]:
    """(seconds per policy step, seconds per simulation frame) of an env's scenario."""
    config = env.unwrapped.config
    return 1.0 / config["policy_frequency"], 1.0 / config["simulation_frequency"]


def ego_state(env: Any) -> dict[str, float]:
    """The ego's signals at a policy step (see `drive.rollout.EGO_SIGNALS`), before its action."""
    base = env.unwrapped
    if hasattr(base, "ego_state"):  # a core with its own frame source
        return base.ego_state()
    vehicle = base.vehicle
    return {
        "speed_mps": float(vehicle.speed),
        "accel_mps2": float(vehicle.action.get("acceleration", 0.0)),
        "heading_rad": float(vehicle.heading),
        "x_m": float(vehicle.position[0]),
        "y_m": float(vehicle.position[1]),
        "lane": int(vehicle.lane_index[2]) if vehicle.lane_index is not None else -1,
        "on_road": on_road(base.road, vehicle),
    }


def hook_road_step(road: Any, after: Callable[[float], None]) -> None:
    """Call `after(dt)` once each simulation frame of this road has been stepped.

    The hook is a method bound to `road`, so a deep copy of the simulator (the planner's look-ahead) gets a
    hook bound to the copy, which steps normally and calls nothing: only the real road is recorded.
    """

    def step_then_call(this_road: Any, dt: float) -> None:
        type(this_road).step(this_road, dt)
        if this_road is road:
            after(dt)

    road.step = types.MethodType(step_then_call, road)


def lockstep_of(env: Any) -> Any:
    """What the batched rollout stepping `env` shares between its envs (`drive.rollout.Lockstep`: one policy
    forward pass per step for all), or None for an env stepped on its own."""
    return getattr(env.unwrapped, "lockstep", None)


def frame_recorder(env: Any, render: bool = False) -> Any:
    """A recorder of `env`'s frames: the core's own where it has one (the batched core's envs in a batched
    rollout, which records the same rows from arrays), else a `FrameRecorder`."""
    base = env.unwrapped
    if hasattr(base, "frame_recorder") and not render:
        return base.frame_recorder()
    return FrameRecorder(render=render)


class FrameRecorder:
    """Records one row per simulation frame of one episode: call `start(env)` after each reset.

    It wraps the episode's `road.step` (the road is rebuilt at every reset) so a row is taken after
    every frame's dynamics and collision checks; recording stops after the first crashed frame.
    """

    def __init__(self, render: bool = False) -> None:
        """`render`: also keep the env's rendered image of every frame (the env needs render_mode="rgb_array")."""
        self._rows: list[dict[str, Any]] = []
        self._neighbours: list[dict[str, np.ndarray]] = []
        self._stopped = False
        self._render = render
        self.images: list[np.ndarray] = []

    def start(self, env: Any) -> None:
        base = env.unwrapped
        self._rows, self._neighbours, self._stopped, self.images = [], [], False, []
        self._env = base
        self._dt = 1.0 / base.config["simulation_frequency"]
        self._t = 0.0
        self._previous_lane: tuple[Any, float] | None = None
        self._segments: dict[tuple[str, str], int] = {}
        hook_road_step(base.road, self._after_step)
        self._record()

    def _after_step(self, dt: float) -> None:
        self._t += dt
        self._record()

    def _record(self) -> None:
        if self._render:  # every frame the episode shows, the crashed one and those after it included
            self.images.append(self._env.render())
        self._record_signals()

    def _record_signals(self) -> None:
        if self._stopped:
            return
        base = self._env
        road, ego = base.road, base.vehicle
        lane = ego.lane
        s, lateral = lane.local_coordinates(ego.position)
        if self._previous_lane is None:
            ds = 0.0
        else:
            previous_lane, previous_s = self._previous_lane
            ds = float(previous_lane.local_coordinates(ego.position)[0] - previous_s)
        self._previous_lane = (lane, float(s))
        target_index = getattr(ego, "target_lane_index", None) or ego.lane_index
        target_lane = road.network.get_lane(target_index)
        target_lateral = target_lane.local_coordinates(ego.position)[1]
        corners = ego.polygon()[:4]
        leader, _ = road.neighbour_vehicles(ego, ego.lane_index)
        if leader is not None:
            gap = float(lane.local_coordinates(leader.position)[0] - s - (leader.LENGTH + ego.LENGTH) / 2)
            leader_speed = float(leader.speed)
        else:
            gap, leader_speed = math.inf, math.nan
        others = [v for v in road.vehicles if v is not ego]
        if others:
            positions = np.array([v.position for v in others])
            distances = np.linalg.norm(positions - ego.position, axis=1)
            near = np.flatnonzero(distances <= NEIGHBOUR_RADIUS_M)
            traffic_speed = float(np.mean([others[i].speed for i in near])) if len(near) else math.nan
            nearest = near[np.argsort(distances[near], kind="stable")][:N_NEIGHBOURS]
        else:
            traffic_speed, nearest = math.nan, np.array([], dtype=int)
        neighbours = {name: np.full(N_NEIGHBOURS, np.nan) for name in NEIGHBOUR_FRAME_SIGNALS}
        neighbours["nb_id"] = np.full(N_NEIGHBOURS, -1, dtype=np.int64)
        for k, i in enumerate(nearest):
            other = others[i]
            neighbours["nb_id"][k] = road.vehicles.index(other)
            neighbours["nb_x_m"][k], neighbours["nb_y_m"][k] = other.position
            neighbours["nb_heading_rad"][k] = other.heading
            neighbours["nb_speed_mps"][k] = other.speed
            neighbours["nb_length_m"][k] = other.LENGTH
            neighbours["nb_width_m"][k] = other.WIDTH
            neighbours["nb_crashed"][k] = float(other.crashed)
        heading_error = _wrap_angle(float(ego.heading - lane.heading_at(s)))
        self._rows.append(
            {
                "t_s": self._t,
                "x_m": float(ego.position[0]),
                "y_m": float(ego.position[1]),
                "heading_rad": float(ego.heading),
                "speed_mps": float(ego.speed),
                "length_m": float(ego.LENGTH),
                "width_m": float(ego.WIDTH),
                "segment": self._segments.setdefault(tuple(ego.lane_index[:2]), len(self._segments)),
                "lane": int(ego.lane_index[2]),
                "lane_offset_m": float(lateral),
                "target_lane_offset_m": float(target_lateral),
                "heading_error_rad": heading_error,
                "ds_m": ds,
                "speed_limit_mps": float(lane.speed_limit),
                "target_speed_mps": float(getattr(ego, "target_speed", math.nan)),
                "on_road": on_road(road, ego, corners),
                "spans_lanes": not all(lane.on_lane(corner) for corner in corners),
                # Meta-action vehicles name the lane they steer to; continuous control counts as changing
                # lane while its lateral speed towards another lane exceeds 0.5 m/s.
                "changing_lane": target_index != ego.lane_index
                or abs(ego.speed * math.sin(heading_error)) > 0.5,
                "leader_gap_m": gap,
                "leader_speed_mps": leader_speed,
                "traffic_speed_mps": traffic_speed,
                "crashed": bool(ego.crashed),
            }
        )
        self._neighbours.append(neighbours)
        if ego.crashed:
            self._stopped = True

    def arrays(self) -> dict[str, np.ndarray]:
        """The recording as name -> array, (F,) for ego signals and (F, N_NEIGHBOURS) for neighbours."""
        out: dict[str, np.ndarray] = {}
        for name in EGO_FRAME_SIGNALS:
            dtype = bool if name in _BOOL_SIGNALS else np.int64 if name in ("lane", "segment") else np.float64
            out[name] = np.array([row[name] for row in self._rows], dtype=dtype)
        for name in NEIGHBOUR_FRAME_SIGNALS:
            out[name] = np.stack([row[name] for row in self._neighbours])
        return out

    @property
    def dt_s(self) -> float:
        return self._dt
