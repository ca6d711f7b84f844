"""The batched core's outputs: drive's kinematics observation and highway-env's reward, compiled.

`observe` builds exactly what `FastKinematicObservation` (and stock's pandas code) builds for drive's
observation config: the ego's own row, then up to `rows - 1` vehicles within the perception distance,
sorted stably by |longitudinal distance| on the ego's lane, relative to the ego, mapped linearly to
[-1, 1] over fixed ranges and clipped, zero rows to fill, cast to float32. `rewards` is HighwayEnv's
`_reward` and its terms.
"""

from __future__ import annotations

import math

import numpy as np

from drive.sim.batch.dynamics import MAX_SPEED, jit, lateral, on_lane, wrap_to_pi

PERCEPTION_DISTANCE = 5.0 * MAX_SPEED


@jit
def observe(
    active: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    lane: np.ndarray,
    count: np.ndarray,
    ranges: np.ndarray,
    out: np.ndarray,
) -> None:
    """Write the observation of every active env into `out` (envs, rows, 9 features).

    Features: presence, x, y, vx, vy, cos_h, sin_h, lat_off, ang_off; `ranges` (4, 2) are the
    normalisation ranges of x, y, vx, vy."""
    rows = out.shape[1]
    table = np.empty((rows, 9))
    order = np.empty(x.shape[1], dtype=np.int64)
    keys = np.empty(x.shape[1])
    for e in range(active.shape[0]):
        if not active[e]:
            continue
        n = count[e]
        xe, ye = x[e], y[e]
        table[:] = 0.0
        # The ego's own row (to_dict, absolute).
        ego_vx = speed[e, 0] * math.cos(heading[e, 0])
        ego_vy = speed[e, 0] * math.sin(heading[e, 0])
        _vehicle_row(table, 0, xe[0], ye[0], heading[e, 0], speed[e, 0], lane[e, 0])
        # Neighbours: road order, those within reach, stable-sorted by |distance along the ego's lane|.
        found = 0
        for j in range(1, n):
            dx, dy = xe[j] - xe[0], ye[j] - ye[0]
            if math.sqrt(dx * dx + dy * dy) < PERCEPTION_DISTANCE:
                key = abs(xe[j] - xe[0])
                k = found
                while k > 0 and keys[k - 1] > key:  # insertion sort: equal keys keep road order
                    keys[k] = keys[k - 1]
                    order[k] = order[k - 1]
                    k -= 1
                keys[k] = key
                order[k] = j
                found += 1
        used = min(found, rows - 1)
        for r in range(used):
            j = order[r]
            _vehicle_row(table, r + 1, xe[j], ye[j], heading[e, j], speed[e, j], lane[e, j])
            table[r + 1, 1] -= xe[0]
            table[r + 1, 2] -= ye[0]
            table[r + 1, 3] -= ego_vx
            table[r + 1, 4] -= ego_vy
        for r in range(used + 1):
            for f in range(4):
                low, high = ranges[f, 0], ranges[f, 1]
                value = -1 + (table[r, f + 1] - low) * (1 - -1) / (high - low)
                if not (value != value or value > -1):
                    value = -1.0
                if not (value != value or value < 1):
                    value = 1.0
                table[r, f + 1] = value
        for r in range(rows):
            for f in range(9):
                out[e, r, f] = np.float32(table[r, f])


@jit
def _vehicle_row(
    table: np.ndarray, r: int, x: float, y: float, heading: float, speed: float, lane: int
) -> None:
    """Stock `Vehicle.to_dict()` for drive's features, absolute."""
    c, s = math.cos(heading), math.sin(heading)
    table[r, 0] = 1.0
    table[r, 1] = x
    table[r, 2] = y
    table[r, 3] = speed * c
    table[r, 4] = speed * s
    table[r, 5] = c
    table[r, 6] = s
    table[r, 7] = lateral(y, lane)
    table[r, 8] = wrap_to_pi(heading - 0.0)


@jit
def rewards(
    active: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    lane: np.ndarray,
    target_lane: np.ndarray,
    crashed: np.ndarray,
    meta_actions: bool,
    lanes: int,
    weights: np.ndarray,
    speed_range: np.ndarray,
    normalize: bool,
    out: np.ndarray,
    terms: np.ndarray,
) -> None:
    """HighwayEnv `_reward` into `out` (envs,) and `_rewards` into `terms` (envs, 4): collision, right
    lane, high speed, on road. `weights` are the config's collision, right-lane and high-speed rewards."""
    for e in range(active.shape[0]):
        if not active[e]:
            continue
        ego_lane = target_lane[e, 0] if meta_actions else lane[e, 0]
        forward_speed = speed[e, 0] * math.cos(heading[e, 0])
        low, high = speed_range[0], speed_range[1]
        scaled_speed = 0 + (forward_speed - low) * (1 - 0) / (high - low)
        if not (scaled_speed != scaled_speed or scaled_speed > 0):
            scaled_speed = 0.0
        if not (scaled_speed != scaled_speed or scaled_speed < 1):
            scaled_speed = 1.0
        collision = 1.0 if crashed[e, 0] else 0.0
        right_lane = ego_lane / max(lanes - 1, 1)
        road = 1.0 if on_lane(x[e, 0], y[e, 0], lane[e, 0], 0.0) else 0.0
        terms[e, 0], terms[e, 1], terms[e, 2], terms[e, 3] = collision, right_lane, scaled_speed, road
        reward = 0 + weights[0] * collision + weights[1] * right_lane + weights[2] * scaled_speed + 0 * road
        if normalize:
            best = weights[2] + weights[1]
            reward = 0 + (reward - weights[0]) * (1 - 0) / (best - weights[0])
        out[e] = reward * road
