"""What a scripted driver reads from the kinematics observation: lanes, leaders, followers, gaps.

Decoding uses only the observation and the scenario's fixed normalisation ranges, so an expert built
on a `Scene` decides from exactly what a learner sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drive.envs import KINEMATICS_FEATURES, KINEMATICS_RANGES, LANE_WIDTH_M

VEHICLE_LENGTH_M = 5.0  # highway-env's Vehicle.LENGTH
_COL = {name: i for i, name in enumerate(KINEMATICS_FEATURES)}
# A vehicle occupies every lane whose centre is within half a lane plus half a car width (2 m wide),
# less a margin: a car straddling a lane line blocks both lanes.
OCCUPANCY_M = 0.5 * LANE_WIDTH_M + 0.8

# The scene as a fixed vector of what decides a lane's use, DeepDriving's "affordances" (Chen et al. 2015): for
# the lane left of the ego, its own and the one right of it, the gap to the leader and follower and how fast each
# closes in, then whether the lanes beside exist. Gaps are clipped where the rule stops looking, and every value
# is scaled to about [-1, 1], so an image network can be taught to read them (drive train bc --affordance-weight).
AFFORDANCES: tuple[str, ...] = tuple(
    f"{lane}_{what}"
    for lane in ("left", "own", "right")
    for what in ("leader_gap", "leader_closing", "follower_gap", "follower_closing")
) + ("left_lane", "right_lane")
_LEADER_GAP_M, _FOLLOWER_GAP_M, _CLOSING_MPS = 80.0, 30.0, 10.0


def _decode(column: np.ndarray, feature: str) -> np.ndarray:
    lo, hi = KINEMATICS_RANGES[feature]
    return lo + (column + 1.0) * 0.5 * (hi - lo)


@dataclass(frozen=True)
class Neighbour:
    """Another vehicle relative to the ego: gap bumper to bumper (m, >= 0) and its speed (m/s)."""

    gap_m: float
    speed_mps: float


@dataclass(frozen=True)
class Scene:
    """The ego and its neighbours, decoded from one kinematics observation (straight multi-lane road).

    Attributes:
        speed_mps: ego forward speed.
        y_m: ego lateral position; lane k's centre is at k * LANE_WIDTH_M.
        heading_rad: ego heading relative to the road direction.
        lat_off_m, ang_off_rad: ego offset from its current lane's centre line, and heading error.
        lane: ego's current lane index (0 = leftmost).
        lanes_count: lanes on the road.
        others: (n, 4) array of dx (m, ahead > 0), y (m, absolute), vx (m/s, absolute), vy for each present vehicle.
    """

    speed_mps: float
    y_m: float
    heading_rad: float
    lat_off_m: float
    ang_off_rad: float
    lane: int
    lanes_count: int
    others: np.ndarray

    @classmethod
    def from_observation(cls, obs: np.ndarray, lanes_count: int) -> Scene:
        obs = np.asarray(obs, dtype=np.float64)
        ego = obs[0]
        y = float(_decode(ego[_COL["y"]], "y"))
        vx = float(_decode(ego[_COL["vx"]], "vx"))
        vy = float(_decode(ego[_COL["vy"]], "vy"))
        heading = math.atan2(float(ego[_COL["sin_h"]]), float(ego[_COL["cos_h"]]))
        lane = int(min(max(round(y / LANE_WIDTH_M), 0), lanes_count - 1))
        rows = obs[1:][obs[1:, _COL["presence"]] > 0.5]
        others = (
            np.stack(
                [
                    _decode(rows[:, _COL["x"]], "x"),
                    y + _decode(rows[:, _COL["y"]], "y"),
                    vx + _decode(rows[:, _COL["vx"]], "vx"),
                    vy + _decode(rows[:, _COL["vy"]], "vy"),
                ],
                axis=1,
            )
            if len(rows)
            else np.zeros((0, 4))
        )
        return cls(
            speed_mps=math.hypot(vx, vy),
            y_m=y,
            heading_rad=heading,
            lat_off_m=float(ego[_COL["lat_off"]]),
            ang_off_rad=float(ego[_COL["ang_off"]]),
            lane=lane,
            lanes_count=lanes_count,
            others=others,
        )

    @property
    def centred(self) -> bool:
        """True when the ego is close to a lane centre, i.e. not in the middle of a lane change."""
        return abs(self.y_m - self.lane * LANE_WIDTH_M) < 1.0

    def _in_lane(self, lane: int, horizon_s: float = 0.0) -> np.ndarray:
        # The band each vehicle sweeps laterally over the horizon, against the lane's occupancy band.
        y_now = self.others[:, 1]
        y_then = y_now + self.others[:, 3] * horizon_s
        centre = lane * LANE_WIDTH_M
        return (np.minimum(y_now, y_then) < centre + OCCUPANCY_M) & (
            np.maximum(y_now, y_then) > centre - OCCUPANCY_M
        )

    def leader(self, lane: int, horizon_s: float = 0.0) -> Neighbour | None:
        """Nearest vehicle ahead of the ego's front bumper in `lane`, or None. With `horizon_s`, a vehicle
        counts as in the lane too when its lateral speed brings it there within that time."""
        mask = self._in_lane(lane, horizon_s) & (self.others[:, 0] > 0.0)
        if not mask.any():
            return None
        i = int(np.argmin(np.where(mask, self.others[:, 0], np.inf)))
        return Neighbour(max(self.others[i, 0] - VEHICLE_LENGTH_M, 0.0), float(self.others[i, 2]))

    def leaders(self, lane: int, count: int) -> list[Neighbour]:
        """The `count` nearest vehicles ahead of the ego's front bumper in `lane`, nearest first."""
        mask = self._in_lane(lane) & (self.others[:, 0] > 0.0)
        ahead = self.others[mask]
        ahead = ahead[np.argsort(ahead[:, 0], kind="stable")][:count]
        return [Neighbour(max(float(dx) - VEHICLE_LENGTH_M, 0.0), float(vx)) for dx, _, vx, _ in ahead]

    def speeds_near(self, lane: int, behind_m: float, ahead_m: float) -> np.ndarray:
        """Speeds (m/s) of the vehicles in `lane` whose centres lie between behind_m behind and ahead_m ahead."""
        dx = self.others[:, 0]
        return self.others[self._in_lane(lane) & (dx > -behind_m) & (dx < ahead_m), 2]

    def follower(self, lane: int, horizon_s: float = 0.0) -> Neighbour | None:
        """Nearest vehicle behind the ego in `lane` (alongside counts as gap 0), or None; `horizon_s` as in
        `leader`."""
        mask = self._in_lane(lane, horizon_s) & (self.others[:, 0] <= 0.0)
        if not mask.any():
            return None
        i = int(np.argmax(np.where(mask, self.others[:, 0], -np.inf)))
        return Neighbour(max(-self.others[i, 0] - VEHICLE_LENGTH_M, 0.0), float(self.others[i, 2]))

    def affordances(self) -> np.ndarray:
        """(len(AFFORDANCES),) float32: an absent leader or follower reads as the largest gap, closing at 0."""
        values = []
        for lane in (self.lane - 1, self.lane, self.lane + 1):
            exists = 0 <= lane < self.lanes_count
            leader = self.leader(lane) if exists else None
            follower = self.follower(lane) if exists else None
            values += [
                min(leader.gap_m, _LEADER_GAP_M) / _LEADER_GAP_M if leader else 1.0,
                (self.speed_mps - leader.speed_mps) / _CLOSING_MPS if leader else 0.0,
                min(follower.gap_m, _FOLLOWER_GAP_M) / _FOLLOWER_GAP_M if follower else 1.0,
                (follower.speed_mps - self.speed_mps) / _CLOSING_MPS if follower else 0.0,
            ]
        values += [float(self.lane > 0), float(self.lane < self.lanes_count - 1)]
        return np.asarray(values, dtype=np.float32)


def idm_acceleration(
    speed_mps: float,
    leader: Neighbour | None,
    desired_speed_mps: float,
    *,
    max_accel_mps2: float = 3.0,
    comfort_decel_mps2: float = 5.0,
    min_gap_m: float = 5.0,
    headway_s: float = 1.5,
    delta: float = 4.0,
) -> float:
    """Intelligent Driver Model acceleration (Treiber et al. 2000), m/s^2."""
    free = 1.0 - (max(speed_mps, 0.0) / max(desired_speed_mps, 0.1)) ** delta
    if leader is None:
        return max_accel_mps2 * free
    closing = speed_mps - leader.speed_mps
    desired_gap = min_gap_m + max(
        0.0,
        speed_mps * headway_s + speed_mps * closing / (2.0 * math.sqrt(max_accel_mps2 * comfort_decel_mps2)),
    )
    return max_accel_mps2 * (free - (desired_gap / max(leader.gap_m, 0.1)) ** 2)


def time_to_collision_s(speed_mps: float, leader: Neighbour | None) -> float:
    """Constant-speed time until the ego reaches its leader's rear bumper; inf when not closing."""
    if leader is None:
        return math.inf
    closing = speed_mps - leader.speed_mps
    return leader.gap_m / closing if closing > 1e-6 else math.inf
