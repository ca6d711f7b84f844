"""`pursuit`: continuous-action driver. IDM for acceleration, MOBIL lane choice, Stanley steering.

Its IDM follows at a short headway and wants highway-env's top speed, capped while it passes the next
lanes' traffic; it changes lanes with the brisk lane choice and holds a change once begun. With IDM's
textbook parameters and the cautious lane choice it drove 22.2 m/s on highway-fast, below the 24 m/s it
should keep (docs/RESULTS.md has both).

Stanley's lateral law (Thrun et al. 2006): steer = heading error + atan(k * cross-track error / speed),
tracking the centre line of the chosen lane. Acceleration and steering are rate-limited for smooth
controls. Reads only the kinematics observation; its one memory, the previous command, is carried in
SB3's `state` so the interface stays that of an SB3 policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drive.envs import LANE_WIDTH_M
from drive.experts.lane_choice import LaneChoiceConfig, choose_lane
from drive.experts.scene import Scene, idm_acceleration

# highway-env's ContinuousAction ranges: actions in [-1, 1] map to these.
ACCEL_RANGE_MPS2 = (-5.0, 5.0)
STEER_RANGE_RAD = (-math.pi / 4, math.pi / 4)


@dataclass(frozen=True)
class PursuitConfig:
    """Gains and limits of the continuous driver."""

    lane_choice: LaneChoiceConfig = field(default_factory=LaneChoiceConfig.brisk)
    desired_speed_mps: float = 40.0
    """IDM's desired speed: highway-env's top speed, so that the driver keeps accelerating past the traffic."""
    idm_headway_s: float = 0.5
    """IDM's time headway behind a leader."""
    idm_min_gap_m: float = 3.0
    """IDM's standstill gap (bumper to bumper)."""
    idm_max_accel_mps2: float = 5.0
    """IDM's largest acceleration (the top of highway-env's acceleration range)."""
    passing_margin_mps: float = 14.0
    """Pass vehicles in the next lanes at most this much faster: highway-env's traffic changes lanes in front
    of a vehicle it has just been passed by, and a large speed difference leaves no room to react."""
    passing_window_m: tuple[float, float] = (10.0, 40.0)
    """Vehicles in the next lanes count for the passing margin from this far behind to this far ahead (m)."""
    stanley_gain: float = 1.0
    """Cross-track gain k of Stanley's law (1/s)."""
    max_steer_rad: float = 0.12
    """Largest steering angle the driver commands."""
    max_steer_rate_radps: float = 0.3
    """Largest change of steering angle per second."""
    max_jerk_mps3: float = 8.0
    """Largest change of commanded acceleration per second."""
    max_brake_mps2: float = 5.0
    """Hardest braking commanded."""


class PursuitExpert:
    """Continuous (acceleration, steering) driver; see the module docstring."""

    def __init__(self, lanes_count: int, policy_dt_s: float, config: PursuitConfig | None = None):
        self.lanes_count = lanes_count
        self.policy_dt_s = policy_dt_s
        self.config = config or PursuitConfig()

    def act(self, obs: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Normalised [accel, steer] in [-1, 1] from one observation and the previous command (same units)."""
        cfg = self.config
        scene = Scene.from_observation(obs, self.lanes_count)
        target_lane = choose_lane(scene, cfg.lane_choice) if scene.centred else self._lane_in_progress(scene)
        idm = {
            "headway_s": cfg.idm_headway_s,
            "min_gap_m": cfg.idm_min_gap_m,
            "max_accel_mps2": cfg.idm_max_accel_mps2,
        }
        desired = self._passing_speed(scene)
        accel = idm_acceleration(scene.speed_mps, scene.leader(scene.lane), desired, **idm)
        if target_lane != scene.lane:
            accel = min(accel, idm_acceleration(scene.speed_mps, scene.leader(target_lane), desired, **idm))
        accel = float(np.clip(accel, -cfg.max_brake_mps2, ACCEL_RANGE_MPS2[1]))

        cross_track_m = scene.y_m - target_lane * LANE_WIDTH_M
        steer = -scene.heading_rad - math.atan2(cfg.stanley_gain * cross_track_m, max(scene.speed_mps, 1.0))
        steer = float(np.clip(steer, -cfg.max_steer_rad, cfg.max_steer_rad))

        prev_accel = previous[0] * ACCEL_RANGE_MPS2[1]
        prev_steer = previous[1] * STEER_RANGE_RAD[1]
        # Braking hard for safety is never rate-limited; everything else is smoothed.
        if accel > -cfg.max_brake_mps2 + 1e-6:
            step = cfg.max_jerk_mps3 * self.policy_dt_s
            accel = float(np.clip(accel, prev_accel - step, prev_accel + step))
        steer_step = cfg.max_steer_rate_radps * self.policy_dt_s
        steer = float(np.clip(steer, prev_steer - steer_step, prev_steer + steer_step))
        return np.array([accel / ACCEL_RANGE_MPS2[1], steer / STEER_RANGE_RAD[1]], dtype=np.float32)

    def _passing_speed(self, scene: Scene) -> float:
        """The desired speed, capped at passing_margin_mps above the slowest vehicle in the window of either next lane."""
        cfg = self.config
        speed = cfg.desired_speed_mps
        for lane in (scene.lane - 1, scene.lane + 1):
            if 0 <= lane < scene.lanes_count:
                near = scene.speeds_near(lane, *cfg.passing_window_m)
                if len(near):
                    speed = min(speed, float(near.min()) + cfg.passing_margin_mps)
        return speed

    def _lane_in_progress(self, scene: Scene) -> int:
        """Between lanes: the lane the ego is heading for. Lane choice only decides while the ego is centred
        and would answer with the nearest lane, which half-way through a change is the one being left."""
        offset = scene.y_m - scene.lane * LANE_WIDTH_M
        if offset * scene.heading_rad > 0:  # moving away from the nearest centre line: towards the next lane
            return int(min(max(scene.lane + (1 if offset > 0 else -1), 0), self.lanes_count - 1))
        return scene.lane

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's PolicyPredictor interface for one observation; `state` holds the previous command."""
        restart = state is None or (episode_start is not None and bool(np.asarray(episode_start).any()))
        previous = np.zeros(2, dtype=np.float32) if restart else np.asarray(state, dtype=np.float32)
        action = self.act(np.asarray(observation), previous)
        return action, action.copy()
