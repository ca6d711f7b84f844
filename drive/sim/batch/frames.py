"""The frame source on the batched core: `drive.sim.frames`' records, computed from the core's arrays.

`FrameRecorder` reads highway-env's objects one frame at a time. On the batched core every frame's
vehicle states are arrays already (`BatchCore.step(..., trace=True)`), so `TraceRecorder` computes the
same records from them, over many frames at once, with the arithmetic highway-env's straight lanes do
(`local_coordinates` is a subtraction there): the records are bitwise those `FrameRecorder` takes on the
exact core (tests/test_batch.py). `ego_state` gives `drive.sim.frames.ego_state`'s signals likewise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from drive.sim.batch import dynamics
from drive.sim.frames import (
    DRIVABLE_TOLERANCE_M,
    EGO_FRAME_SIGNALS,
    N_NEIGHBOURS,
    NEIGHBOUR_FRAME_SIGNALS,
    NEIGHBOUR_RADIUS_M,
)


class Lanes:
    """The straight road's lanes as arrays, read from highway-env's own lane objects."""

    def __init__(self, network: Any, lanes: int) -> None:
        objects = [network.get_lane(("0", "1", k)) for k in range(lanes)]
        # Along the x axis from one start line, a lane's longitudinal coordinate is x minus that line.
        if any(
            tuple(lane.direction) != (1.0, 0.0) or lane.start[0] != objects[0].start[0] for lane in objects
        ):
            raise ValueError("the batched core's frame source needs parallel lanes along the x axis")
        self.start_x = np.array([lane.start[0] for lane in objects])
        self.start_y = np.array([lane.start[1] for lane in objects])
        self.half_width = np.array([lane.width_at(0.0) / 2 for lane in objects])
        self.length = np.array([lane.length for lane in objects])
        self.heading = np.array([lane.heading_at(0.0) for lane in objects])
        self.speed_limit = np.array([lane.speed_limit for lane in objects], dtype=float)
        self.vehicle_length = float(objects[0].VEHICLE_LENGTH)

    def contains(self, points: np.ndarray, margin: float) -> np.ndarray:
        """(..., lanes) bool: `AbstractLane.on_lane(point, margin=margin)` of every point (..., 2), lane."""
        longitudinal = points[..., 0, None] - self.start_x  # times direction (1, 0): exact
        lateral = points[..., 1, None] - self.start_y
        return (
            (np.abs(lateral) <= self.half_width + margin)
            & (-self.vehicle_length <= longitudinal)
            & (longitudinal < self.length + self.vehicle_length)
        )


def corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(n, 4, 2) corners of the vehicles' rectangles, as `polygon()[:4]` computes them."""
    out = np.empty((len(x), 5, 2))
    for i, (xi, yi, hi) in enumerate(zip(x.tolist(), y.tolist(), heading.tolist(), strict=True)):
        dynamics.rectangle(xi, yi, hi, out[i])
    return out[:, :4]


def ego_state(core: Any, e: int, lanes: Lanes) -> dict[str, float]:
    """`drive.sim.frames.ego_state` of env e's ego."""
    x, y, heading = float(core.x[e, 0]), float(core.y[e, 0]), float(core.heading[e, 0])
    box = corners(np.array([x]), np.array([y]), np.array([heading]))[0]
    return {
        "speed_mps": float(core.speed[e, 0]),
        "accel_mps2": float(core.acceleration[e, 0]),
        "heading_rad": heading,
        "x_m": x,
        "y_m": y,
        "lane": int(core.lane[e, 0]),
        "on_road": bool(lanes.contains(box, DRIVABLE_TOLERANCE_M).any(-1).all()),
    }


def env_state(core: Any, e: int) -> np.ndarray:
    """Env e's vehicles now, as one traced frame (vehicles, 6: x, y, heading, speed, lane, crashed)."""
    columns = (core.x, core.y, core.heading, core.speed, core.lane, core.crashed)
    return np.stack([column[e] for column in columns], axis=1).astype(float)


class TraceRecorder:
    """`FrameRecorder` for env e of a batched core: `start` after its reset, `add_step` after each step
    (with the step's trace), `arrays` whenever; recording stops after the first crashed frame."""

    images: list[np.ndarray] = []  # the batched core does not render

    def __init__(self, view: Any, lanes: Lanes) -> None:
        self.view, self.core, self.e, self.lanes = view, view.core, view.e, lanes
        self.dt_s = view.core.dt

    def start(self, env: Any = None) -> None:
        """Begin the episode's recording (`env`, for FrameRecorder's signature, is the view it records)."""
        self.view.recorder = self
        self._pending = [env_state(self.core, self.e)[None]]
        self._targets = [self._target(1)]
        self._blocks: list[dict[str, np.ndarray]] = []
        self._last: tuple[float, float] | None = None  # (t, longitudinal) of the last computed frame
        self._stopped = False

    def _target(self, frames: int) -> np.ndarray:
        """(frames, 2): the ego's target lane and target speed, which hold through a policy step."""
        core, e = self.core, self.e
        if core.continuous:  # no set-points: the lane it is on, and no speed
            return np.full((frames, 2), [-1.0, math.nan])
        return np.full((frames, 2), [float(core.target_lane[e, 0]), float(core.target_speed[e, 0])])

    def add_step(self) -> None:
        if self._stopped:
            return
        frames = self.core.trace[self.e]
        crashed = frames[:, 0, 5] > 0
        if crashed.any():
            frames, self._stopped = frames[: int(np.argmax(crashed)) + 1], True
        self._pending.append(frames.copy())
        self._targets.append(self._target(len(frames)))

    def arrays(self) -> dict[str, np.ndarray]:
        if self._pending:
            block = self._compute(np.concatenate(self._pending), np.concatenate(self._targets))
            self._pending, self._targets = [], []
            if self._blocks:
                block = {name: np.concatenate([self._blocks[0][name], block[name]]) for name in block}
            self._blocks = [block]
        return dict(self._blocks[0])

    def _compute(self, states: np.ndarray, targets: np.ndarray) -> dict[str, np.ndarray]:
        """The records of frames `states` (frames, vehicles, 6) with their `targets` (frames, 2)."""
        lanes, n = self.lanes, len(states)
        ego = states[:, 0]
        x, y, heading, speed = ego[:, 0], ego[:, 1], ego[:, 2], ego[:, 3]
        lane = ego[:, 4].astype(np.int64)
        target_lane = np.where(targets[:, 0] < 0, lane, targets[:, 0].astype(np.int64))
        steps = np.full(n, self.dt_s)
        if self._last is None:
            t = np.cumsum(np.concatenate([[0.0], steps[1:]]))
        else:
            t = np.cumsum(np.concatenate([[self._last[0]], steps]))[1:]
        longitudinal = x - lanes.start_x[lane]
        first = longitudinal[0] if self._last is None else self._last[1]  # ds is 0 at the first frame
        ds = longitudinal - np.concatenate([[first], longitudinal[:-1]])
        self._last = (float(t[-1]), float(longitudinal[-1]))
        heading_error = np.remainder(heading - lanes.heading[lane] + math.pi, 2 * math.pi) - math.pi
        box = corners(x, y, heading)
        on_lanes = lanes.contains(box, DRIVABLE_TOLERANCE_M)  # (frames, 4, lanes)
        on_own_lane = np.take_along_axis(lanes.contains(box, 0.0), lane[:, None, None], axis=2)[..., 0]
        lateral_speed = np.abs(speed * np.array([math.sin(h) for h in heading_error.tolist()]))
        out: dict[str, np.ndarray] = {
            "t_s": t,
            "x_m": x.copy(),
            "y_m": y.copy(),
            "heading_rad": heading.copy(),
            "speed_mps": speed.copy(),
            "length_m": np.full(n, dynamics.LENGTH),
            "width_m": np.full(n, dynamics.WIDTH),
            "segment": np.zeros(n, dtype=np.int64),  # one road segment, ("0", "1")
            "lane": lane,
            "lane_offset_m": y - lanes.start_y[lane],
            "target_lane_offset_m": y - lanes.start_y[target_lane],
            "heading_error_rad": heading_error,
            "ds_m": ds,
            "speed_limit_mps": lanes.speed_limit[lane],
            "target_speed_mps": targets[:, 1].copy(),
            "on_road": np.asarray(on_lanes.any(-1).all(-1)),
            "spans_lanes": np.asarray(~on_own_lane.all(-1)),
            "changing_lane": (target_lane != lane) | (lateral_speed > 0.5),
            "crashed": ego[:, 5] > 0,
        }
        out.update(self._around(states, lane, longitudinal))
        return {name: out[name] for name in (*EGO_FRAME_SIGNALS, *NEIGHBOUR_FRAME_SIGNALS)}

    def _around(
        self, states: np.ndarray, lane: np.ndarray, longitudinal: np.ndarray
    ) -> dict[str, np.ndarray]:
        """The leader in the ego's lane, the traffic speed and the nearest neighbours of every frame."""
        n = len(states)
        front = np.empty(n, dtype=np.int64)
        dynamics.leaders(
            np.ascontiguousarray(states[:, :, 0]), np.ascontiguousarray(states[:, :, 1]), lane,
            len(self.lanes.start_x), front,
        )  # fmt: skip
        frames = np.arange(n)
        leader = states[frames, np.maximum(front, 0)]
        has_leader = front >= 0
        ahead = leader[:, 0] - self.lanes.start_x[lane]
        gap = np.where(has_leader, ahead - longitudinal - (dynamics.LENGTH + dynamics.LENGTH) / 2, math.inf)
        leader_speed = np.where(has_leader, leader[:, 3], math.nan)
        others = states[:, 1:]
        neighbours, near = neighbours_of(states)
        # The mean speed of the vehicles near: np.mean of each frame's own row, as FrameRecorder takes it
        # (frames with as many near vehicles share one call, row by row; the same sums).
        traffic_speed = np.full(n, math.nan)
        counts = near.sum(axis=1)
        for k in np.unique(counts[counts > 0]).tolist():
            rows = np.flatnonzero(counts == k)
            columns = np.nonzero(near[rows])[1].reshape(len(rows), k)
            traffic_speed[rows] = others[rows[:, None], columns, 3].mean(axis=1)
        return {
            "leader_gap_m": gap,
            "leader_speed_mps": leader_speed,
            "traffic_speed_mps": traffic_speed,
            **neighbours,
        }


def neighbours_of(states: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The neighbour signals (NEIGHBOUR_FRAME_SIGNALS) of traced frames `states` (frames, vehicles, 6), as a
    frame recording keeps them: the nearest N_NEIGHBOURS within NEIGHBOUR_RADIUS_M, NaN (id -1) where there are
    fewer; and which vehicles are near (frames, vehicles - 1)."""
    n, others = len(states), states[:, 1:]
    distances = np.linalg.norm(others[..., :2] - states[:, :1, :2], axis=2)  # (frames, others)
    near = distances <= NEIGHBOUR_RADIUS_M
    order = np.argsort(np.where(near, distances, np.inf), axis=1, kind="stable")[:, :N_NEIGHBOURS]
    kept = np.take_along_axis(near, order, axis=1)  # the nearest first; far ones sort last
    width = order.shape[1]
    neighbours = {name: np.full((n, N_NEIGHBOURS), np.nan) for name in NEIGHBOUR_FRAME_SIGNALS}
    neighbours["nb_id"] = np.full((n, N_NEIGHBOURS), -1, dtype=np.int64)
    neighbours["nb_id"][:, :width] = np.where(kept, order + 1, -1)  # the ego is vehicle 0 on the road
    chosen = others[np.arange(n)[:, None], order]  # (frames, width, 6)
    for name, column in (
        ("nb_x_m", 0),
        ("nb_y_m", 1),
        ("nb_heading_rad", 2),
        ("nb_speed_mps", 3),
        ("nb_crashed", 5),
    ):
        neighbours[name][:, :width] = np.where(kept, chosen[..., column], np.nan)
    neighbours["nb_length_m"][:, :width] = np.where(kept, dynamics.LENGTH, np.nan)
    neighbours["nb_width_m"][:, :width] = np.where(kept, dynamics.WIDTH, np.nan)
    return neighbours, near
