"""Lane choice for the scripted drivers: MOBIL (Kesting, Treiber, Helbing 2007) with a gap/TTC check.

Shared by the `rule` (meta-action) and `pursuit` (continuous) experts so that both change lanes alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from drive.experts.scene import VEHICLE_LENGTH_M, Neighbour, Scene, idm_acceleration, time_to_collision_s


@dataclass(frozen=True)
class LaneChoiceConfig:
    """MOBIL parameters; the defaults favour safety over gain."""

    politeness: float = 0.3
    """Weight of the new follower's loss of acceleration in the incentive."""
    gain_threshold_mps2: float = 0.3
    """Acceleration advantage needed before leaving the current lane."""
    keep_right_bonus_mps2: float = 0.2
    """Bonus for moving one lane right (highway-env rewards the rightmost lanes)."""
    safe_decel_mps2: float = 2.0
    """Largest braking the change may impose on the new follower."""
    min_front_gap_s: float = 0.8
    """Smallest gap to the new leader, as time at the ego's speed."""
    min_front_gap_m: float = 5.0
    """Smallest gap to the new leader in metres, whatever the speed."""
    min_front_ttc_s: float = 4.0
    """Smallest time to collision with the new leader."""
    min_rear_gap_m: float = 4.0
    """Smallest bumper-to-bumper gap to the new follower."""
    desired_speed_mps: float = 30.0
    """Speed the ego would like to drive when the road is free."""
    merge_horizon_s: float = 0.0
    """Count a vehicle as in the target lane when its lateral speed brings it there within this time."""
    far_lane_window_m: float = 0.0
    """Refuse a lane change while a car in the lane beyond the target one is this far ahead or less (it may
    move into the target lane at the same time); 0: never."""
    far_lane_behind_m: float = 0.0
    """Refuse a lane change while a car in the lane beyond the target one is alongside or at most this far behind,
    bumper to bumper (it may move into the target lane beside the ego); 0: never."""
    follower_check: Literal["idm", "kinematic"] = "idm"
    """How the new follower's safety is judged: "idm" (its IDM braking stays above -safe_decel_mps2) or
    "kinematic" (it can stop closing in on the ego with follower_brake_mps2 after follower_reaction_s)."""
    follower_brake_mps2: float = 4.0
    """Kinematic check: the braking the new follower is assumed to manage (highway-env's IDM brakes up to 6)."""
    follower_reaction_s: float = 0.5
    """Kinematic check: time before the new follower starts braking."""

    @classmethod
    def brisk(cls) -> LaneChoiceConfig:
        """Small gains, no politeness or keep-right bonus, and the new follower judged by whether it can brake in
        time rather than by IDM's comfort: the lane choice of drivers that keep up with or pass the traffic."""
        return cls(
            follower_check="kinematic",
            gain_threshold_mps2=0.1,
            min_front_ttc_s=3.0,
            politeness=0.0,
            keep_right_bonus_mps2=0.0,
        )


def lane_change_is_safe(scene: Scene, lane: int, config: LaneChoiceConfig) -> bool:
    """True when moving into `lane` keeps safe gaps ahead and behind."""
    v = scene.speed_mps
    leader = scene.leader(lane, config.merge_horizon_s)
    if leader is not None:
        if leader.gap_m < max(config.min_front_gap_s * v, config.min_front_gap_m):
            return False
        if time_to_collision_s(v, leader) < config.min_front_ttc_s:
            return False
    far = 2 * lane - scene.lane
    if 0 <= far < scene.lanes_count:
        far_leader = scene.leader(far) if config.far_lane_window_m > 0.0 else None
        if far_leader is not None and far_leader.gap_m < config.far_lane_window_m:
            return False
        far_follower = scene.follower(far) if config.far_lane_behind_m > 0.0 else None
        if far_follower is not None and far_follower.gap_m < config.far_lane_behind_m:
            return False
    follower = scene.follower(lane, config.merge_horizon_s)
    if follower is not None:
        if follower.gap_m < config.min_rear_gap_m:
            return False
        if config.follower_check == "kinematic":
            closing = max(follower.speed_mps - v, 0.0)
            needed = (
                config.min_rear_gap_m
                + closing * config.follower_reaction_s
                + closing**2 / (2 * config.follower_brake_mps2)
            )
            return follower.gap_m >= needed
        follower_accel = idm_acceleration(
            follower.speed_mps,
            Neighbour(follower.gap_m, v),
            max(follower.speed_mps, config.desired_speed_mps),
        )
        if follower_accel < -config.safe_decel_mps2:
            return False
    return True


def choose_lane(scene: Scene, config: LaneChoiceConfig) -> int:
    """The lane the ego should head for: its own, or an adjacent one that MOBIL prefers and is safe.

    Only decides while the ego is centred in a lane, so a lane change in progress is never reversed.
    """
    current = scene.lane
    if not scene.centred:
        return current
    v = scene.speed_mps
    stay_gain = idm_acceleration(v, scene.leader(current), config.desired_speed_mps)
    best_lane, best_score = current, config.gain_threshold_mps2
    for lane in (current + 1, current - 1):  # right first: ties keep right
        if not 0 <= lane < scene.lanes_count or not lane_change_is_safe(scene, lane, config):
            continue
        gain = idm_acceleration(v, scene.leader(lane), config.desired_speed_mps) - stay_gain
        follower = scene.follower(lane)
        if follower is not None:
            desired = max(follower.speed_mps, config.desired_speed_mps)
            # Before the change the follower's leader is the ego's would-be leader, further ahead.
            ahead = scene.leader(lane)
            ahead_of_follower = (
                None
                if ahead is None
                else Neighbour(follower.gap_m + VEHICLE_LENGTH_M + ahead.gap_m, ahead.speed_mps)
            )
            before = idm_acceleration(follower.speed_mps, ahead_of_follower, desired)
            after = idm_acceleration(follower.speed_mps, Neighbour(follower.gap_m, v), desired)
            gain -= config.politeness * max(before - after, 0.0)
        if lane > current:
            gain += config.keep_right_bonus_mps2
        if gain > best_score:
            best_lane, best_score = lane, gain
    return best_lane
