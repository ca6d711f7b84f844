"""`rule`: IDM car following, MOBIL lane choice and a gap/TTC check, mapped to highway-env meta-actions.

Decides from the kinematics observation alone (no simulator state, no memory), so its action is a
function of what a learner sees and can be imitated exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from drive.envs import LANE_WIDTH_M
from drive.experts.lane_choice import LaneChoiceConfig, choose_lane, lane_change_is_safe
from drive.experts.scene import Neighbour, Scene, idm_acceleration, time_to_collision_s

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = 0, 1, 2, 3, 4
# A slowest set-point at or above this cannot follow highway-fast's traffic (about 20.5 m/s on average).
BRISK_BELOW_MPS = 20.0
# A lane change is under way while the ego is this far from its lane's centre, or heading this far off the road.
SETTLED_OFFSET_M = 0.3
SETTLED_HEADING_RAD = 0.02
# `rule-far-lane` waits while a car in the lane beyond the target one is alongside or this close behind: at 5 Hz,
# 100 interventions in 1,000 validation episodes against 199 (autonomy 98.0% against 96.1%) at 0.7% less speed.
FAR_LANE_BEHIND_M = 5.0


def anticipated(leader: Neighbour, beyond: Neighbour, horizon_s: float, min_brake_mps2: float) -> Neighbour:
    """The leader at the speed it will have after `horizon_s`, when highway-env's IDM (gaps between centres, 10 m
    at a standstill, braking at most 6 m/s^2) makes it brake harder than `min_brake_mps2` for the car beyond it.
    Its desired speed is taken to be its speed now, as for traffic cruising at its own set-point."""
    between = Neighbour(beyond.gap_m - leader.gap_m, beyond.speed_mps)  # centre to centre: equal lengths
    accel = max(idm_acceleration(leader.speed_mps, between, leader.speed_mps, min_gap_m=10.0), -6.0)
    if accel > -min_brake_mps2:
        return leader
    return Neighbour(leader.gap_m, max(leader.speed_mps + accel * horizon_s, 0.0))


def holds_lane_changes(decision_period_s: float) -> bool:
    """Whether the rule lets a lane change settle before it asks for another.

    highway-env moves a lane change's target from the lane being driven to, so a driver without memory that
    decides again before a lane change is over asks for a second lane. Deciding faster than once a second, the
    rule waits for the first to settle: at 5 Hz in dense traffic, 15% collisions without it, 0.6% with it
    (docs/RESULTS.md). At highway-env's 1 Hz it keeps its tuned behaviour."""
    return decision_period_s < 1.0


@dataclass(frozen=True)
class RuleConfig:
    """Thresholds of the rule driver. The defaults are the cautious set; `brisk()` the one for set-points
    below the traffic's speed, `brisk_floored()` the one for set-points that cannot slow below it, and
    `for_set_points` picks between the last two."""

    lane_choice: LaneChoiceConfig = field(default_factory=LaneChoiceConfig)
    brake_ttc_s: float = 5.0
    """Slow down when the time to collision with the leader falls below this."""
    brake_headway_s: float = 1.0
    """Slow down when the gap to the leader, as time at the ego's speed, falls below this."""
    speed_up_headway_s: float = 1.2
    """Speed up only if, at the next set-point, the gap would still be at least this long."""
    escape_ttc_s: float = 15.0
    """At the slowest set-point, look for another lane once the leader is this close in time."""
    emergency_ttc_s: float = 5.0
    """At the slowest set-point, accept the emergency margins once the leader is this close in time."""
    dead_end_ttc_s: float = 0.0
    """Slow to the slowest set-point, and stop speeding up, once a leader slower than it is this close in time
    and an adjacent lane has a slower car the ego would otherwise draw level with (0: never)."""
    dead_end_neighbour_m: float = float("inf")
    """How close ahead that adjacent car must be."""
    emergency_lane_choice: LaneChoiceConfig = field(
        default_factory=lambda: LaneChoiceConfig(
            min_front_gap_s=0.3, min_front_ttc_s=2.0, min_rear_gap_m=1.0, safe_decel_mps2=5.0
        )
    )
    """Margins accepted for a lane change when staying means a collision within emergency_ttc_s."""
    anticipation_s: float = 0.0
    """The braking and speed-up checks see the leader at the speed it will have this much later, when IDM
    (highway-env's traffic) has it brake hard for the car ahead of it: in a tight platoon the leader brakes before
    its speed shows it (0: the leader's speed now)."""
    anticipated_brake_mps2: float = 2.0
    """How hard the leader must be about to brake for `anticipation_s` to count it."""

    @classmethod
    def brisk(cls) -> RuleConfig:
        """Short headways, small lane-change gains, and new followers judged by whether they can brake in time
        rather than by IDM's comfort. On highway-fast with set-points of 10-30 m/s it drove 24.1 m/s without a
        collision over 600 validation episodes, against 22.8 m/s for the cautious set (docs/RESULTS.md).

        It reads the leader a second ahead, as IDM brakes it for its own leader: in dense traffic (density 2)
        at 1 Hz, 33 collisions in 800 validation episodes against 139, for 0.03 m/s on highway-fast's own
        traffic (docs/RESULTS.md)."""
        # A car moving into the target lane, or just ahead in the lane beyond it (it may move into the target
        # lane at the same moment), waits the lane change: 0 collisions in 600 validation episodes, against 3.
        lane_choice = replace(LaneChoiceConfig.brisk(), merge_horizon_s=1.0, far_lane_window_m=10.0)
        return cls(
            lane_choice=lane_choice,
            brake_ttc_s=4.0,
            brake_headway_s=0.7,
            speed_up_headway_s=0.8,
            emergency_ttc_s=4.0,
            anticipation_s=1.0,
        )

    @classmethod
    def brisk_floored(cls) -> RuleConfig:
        """The brisk set for a slowest set-point at or above the traffic's speed (highway-env's 20, 25, 30).

        There a leader slower than the floor is a dead end: the brisk set, before its merge checks, crashed in
        5.4% of 500 held-out highway-fast episodes, nearly all boxed in beside a car in the next lane. So a
        slower car in the next lane that the ego would draw level with makes it slow to the floor early and
        stay behind that car; and stuck at the floor, it accepts the emergency margins from 15 s before a
        collision, with the new follower judged by whether it can brake in time and a new leader that pulls
        away allowed 1 m ahead. Over 1,200 fresh validation episodes: 0.5% collisions at 24.0 m/s
        (docs/RESULTS.md)."""
        brisk = cls.brisk()
        emergency = LaneChoiceConfig(
            min_front_gap_s=0.05,
            min_front_gap_m=1.0,
            min_front_ttc_s=2.0,
            min_rear_gap_m=1.0,
            follower_check="kinematic",
            merge_horizon_s=1.0,
        )
        return replace(
            brisk,
            emergency_lane_choice=emergency,
            speed_up_headway_s=0.6,
            emergency_ttc_s=15.0,
            dead_end_ttc_s=15.0,
            dead_end_neighbour_m=30.0,
            anticipation_s=0.0,  # braking early for a platoon only adds time at a floor above the traffic
        )

    def watching_far_lane(self) -> RuleConfig:
        """These thresholds, with lane changes refused while a car in the lane beyond the target one is alongside
        or just behind. Such a car may move into the target lane beside the ego, and the ego's lane change heads
        for its lane: the safety driver's box TTC (METRICS.md) falls below 1 s in most of the rule's
        interventions at 5 Hz that way (docs/RESULTS.md)."""
        return replace(self, lane_choice=replace(self.lane_choice, far_lane_behind_m=FAR_LANE_BEHIND_M))

    @classmethod
    def for_set_points(cls, target_speeds_mps: np.ndarray) -> RuleConfig:
        """`brisk` when the ego can slow below the traffic; `brisk_floored` when its slowest set-point is 20 m/s
        or more."""
        return cls.brisk_floored() if float(np.min(target_speeds_mps)) >= BRISK_BELOW_MPS else cls.brisk()


class RuleExpert:
    """Meta-action driver (discrete actions) built on IDM and MOBIL; see the module docstring."""

    def __init__(
        self,
        lanes_count: int,
        target_speeds_mps: np.ndarray,
        config: RuleConfig | None = None,
        decision_period_s: float = 1.0,
    ):
        self.lanes_count = lanes_count
        self.target_speeds_mps = np.asarray(target_speeds_mps, dtype=float)
        self.floor_mps = float(self.target_speeds_mps.min())
        self.config = config or RuleConfig.for_set_points(self.target_speeds_mps)
        self.hold_lane_changes = holds_lane_changes(decision_period_s)

    def _changing_lane(self, scene: Scene) -> bool:
        offset = abs(scene.y_m - scene.lane * LANE_WIDTH_M)
        return offset > SETTLED_OFFSET_M or abs(scene.heading_rad) > SETTLED_HEADING_RAD

    def act(self, obs: np.ndarray) -> int:
        """One meta-action index for one (rows, features) kinematics observation."""
        scene = Scene.from_observation(obs, self.lanes_count)
        action = self._decide(scene)
        if action in (LANE_LEFT, LANE_RIGHT) and self.hold_lane_changes and self._changing_lane(scene):
            return IDLE
        return action

    def _decide(self, scene: Scene) -> int:
        cfg = self.config
        v = scene.speed_mps
        leader = scene.leader(scene.lane)
        set_point = int(np.argmin(np.abs(self.target_speeds_mps - v)))
        ahead = scene.leaders(scene.lane, 2) if cfg.anticipation_s > 0.0 else []
        if len(ahead) == 2:
            leader = anticipated(ahead[0], ahead[1], cfg.anticipation_s, cfg.anticipated_brake_mps2)
        ttc = time_to_collision_s(v, leader)
        too_close = leader is not None and (ttc < cfg.brake_ttc_s or leader.gap_m < cfg.brake_headway_s * v)

        target_lane = choose_lane(scene, cfg.lane_choice)
        # At the slowest set-point behind a slower leader a crash is only a matter of time: leave the lane,
        # with the usual margins while there is time, with emergency margins when there is not.
        stuck = set_point == 0 and leader is not None and ttc < cfg.escape_ttc_s
        if stuck and target_lane == scene.lane and scene.centred:
            margins = [cfg.lane_choice] + ([cfg.emergency_lane_choice] if ttc < cfg.emergency_ttc_s else [])
            for lane_config in margins:
                lanes = [
                    lane
                    for lane in (scene.lane + 1, scene.lane - 1)
                    if 0 <= lane < self.lanes_count and lane_change_is_safe(scene, lane, lane_config)
                ]
                if lanes:
                    target_lane = lanes[0]
                    break
        # Braking from a higher set-point towards a leader slower than the slowest one, the ego would draw level
        # with the slower car in the next lane and stay beside it, boxed in: slow early and stay behind it.
        dead_end = (
            leader is not None
            and leader.speed_mps < self.floor_mps
            and ttc < cfg.dead_end_ttc_s
            and any(
                (side := scene.leader(lane)) is not None
                and side.gap_m < cfg.dead_end_neighbour_m
                and side.speed_mps < v
                for lane in (scene.lane - 1, scene.lane + 1)
                if 0 <= lane < self.lanes_count
            )
        )
        if dead_end and set_point > 0 and target_lane == scene.lane:
            return SLOWER
        urgent = set_point > 0 and ttc < 0.5 * cfg.brake_ttc_s  # brake now rather than change lane
        if too_close and (target_lane == scene.lane or urgent):
            return SLOWER
        if target_lane < scene.lane:
            return LANE_LEFT
        if target_lane > scene.lane:
            return LANE_RIGHT
        if set_point + 1 < len(self.target_speeds_mps) and not dead_end:
            faster = float(self.target_speeds_mps[set_point + 1])
            if leader is None or (
                leader.gap_m >= cfg.speed_up_headway_s * faster
                and time_to_collision_s(faster, leader) >= cfg.brake_ttc_s
            ):
                return FASTER
        return IDLE

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's PolicyPredictor interface; accepts one observation or a batch."""
        obs = np.asarray(observation)
        if obs.ndim == 3:
            return np.array([self.act(o) for o in obs], dtype=np.int64), state
        return np.int64(self.act(obs)), state
