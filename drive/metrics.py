"""drive's safety and comfort metric suite (../shared/METRICS.md), as pure functions of recorded frames.

Inputs are the per-simulation-frame arrays of `drive.sim.frames`; nothing here touches a simulator. Sources:
nuPlan's closed-loop metrics, CARLA's driving score, and the autonomy figure of Bojarski et al. 2016
(arXiv 1604.07316). `episode_metrics` gives one row per episode; `summarize_policy` pools the rows of one
policy with Wilson intervals for rates and bootstrap intervals over episodes for means.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from drive.stats import bootstrap_interval, mcnemar_p, paired_bootstrap, wilson_interval

Frames = dict[str, np.ndarray]


@dataclass(frozen=True)
class MetricsConfig:
    """Thresholds of the metric suite; the defaults are METRICS.md's, and every report states the values used."""

    ttc_horizon_s: float = 3.0
    ttc_step_s: float = 0.1
    ttc_pass_s: float = 0.95
    headway_tailgating_s: float = 0.9
    headway_safe_s: float = 2.0
    headway_cap_s: float = 10.0
    severe_collision_mps: float = 11.0
    speed_excess_norm_mps: float = 2.23
    making_progress_ratio: float = 0.2
    comfort_rate_hz: float = 10.0
    lon_accel_bounds_mps2: tuple[float, float] = (-4.05, 2.40)
    max_lat_accel_mps2: float = 4.89
    max_yaw_rate_radps: float = 0.95
    max_yaw_accel_radps2: float = 1.93
    max_lon_jerk_mps3: float = 4.13
    max_jerk_mps3: float = 8.37
    comfort_taint_s: float = 3.0
    ping_pong_s: float = 4.0
    intervention_s: float = 6.0
    lane_keeping_offset_m: float = 1.0
    lane_keeping_grace_s: float = 3.0
    imminent_ttc_s: float = 1.0
    erratic_window_s: float = 10.0
    stall_speed_fraction: float = 0.5
    stall_free_road_m: float = 50.0
    stall_s: float = 5.0
    traffic_radius_m: float = 100.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------- signals


def savgol_derivative(values: np.ndarray, window: int, dt_s: float) -> np.ndarray:
    """First derivative by a Savitzky-Golay filter (polynomial 2), fitting the edge windows as scipy's 'interp'."""
    n = len(values)
    if n < 3:
        return np.zeros(n)
    window = min(window, n if n % 2 else n - 1)
    half = window // 2
    offsets = np.arange(-half, half + 1, dtype=float)
    vandermonde = np.vander(offsets, 3, increasing=True)  # columns 1, x, x^2
    pinv = np.linalg.pinv(vandermonde)  # rows: coefficients c0, c1, c2
    out = np.empty(n)
    padded = np.lib.stride_tricks.sliding_window_view(values, window)  # (n - window + 1, window)
    out[half : n - half] = padded @ pinv[1] / dt_s
    for i in list(range(half)) + list(range(n - half, n)):  # edges: derivative of the first/last window's fit
        start = 0 if i < half else n - window
        c = pinv @ values[start : start + window]
        x = i - (start + half)
        out[i] = (c[1] + 2 * c[2] * x) / dt_s
    return out


def resample(frames: Frames, rate_hz: float) -> dict[str, np.ndarray]:
    """Ego pose and speed linearly resampled to `rate_hz` (headings unwrapped first)."""
    t = frames["t_s"]
    t_new = np.arange(t[0], t[-1] + 1e-9, 1.0 / rate_hz) if len(t) > 1 else t.copy()
    return {
        "t_s": t_new,
        "x_m": np.interp(t_new, t, frames["x_m"]),
        "y_m": np.interp(t_new, t, frames["y_m"]),
        "speed_mps": np.interp(t_new, t, frames["speed_mps"]),
        "heading_rad": np.interp(t_new, t, np.unwrap(frames["heading_rad"])),
    }


def comfort_signals(frames: Frames, config: MetricsConfig) -> dict[str, np.ndarray]:
    """Accelerations, yaw rates and jerks at `comfort_rate_hz`, by Savitzky-Golay derivatives (nuPlan's windows)."""
    r = resample(frames, config.comfort_rate_hz)
    dt = 1.0 / config.comfort_rate_hz
    lon_accel = savgol_derivative(r["speed_mps"], 7, dt)
    vx, vy = savgol_derivative(r["x_m"], 7, dt), savgol_derivative(r["y_m"], 7, dt)
    course = np.unwrap(np.arctan2(vy, vx)) if len(vx) else vx
    lat_accel = r["speed_mps"] * savgol_derivative(course, 7, dt)
    yaw_rate = savgol_derivative(r["heading_rad"], 7, dt)
    lon_jerk = savgol_derivative(lon_accel, 15, dt)
    lat_jerk = savgol_derivative(lat_accel, 15, dt)
    return {
        "t_s": r["t_s"],
        "lon_accel_mps2": lon_accel,
        "lat_accel_mps2": lat_accel,
        "yaw_rate_radps": yaw_rate,
        "yaw_accel_radps2": savgol_derivative(yaw_rate, 15, dt),
        "lon_jerk_mps3": lon_jerk,
        "jerk_mps3": np.hypot(lon_jerk, lat_jerk),
    }


def comfort_violations(signals: dict[str, np.ndarray], config: MetricsConfig) -> np.ndarray:
    """(n,) bool: samples outside any of nuPlan's comfort bounds."""
    low, high = config.lon_accel_bounds_mps2
    return (
        (signals["lon_accel_mps2"] < low)
        | (signals["lon_accel_mps2"] > high)
        | (np.abs(signals["lat_accel_mps2"]) > config.max_lat_accel_mps2)
        | (np.abs(signals["yaw_rate_radps"]) > config.max_yaw_rate_radps)
        | (np.abs(signals["yaw_accel_radps2"]) > config.max_yaw_accel_radps2)
        | (np.abs(signals["lon_jerk_mps3"]) > config.max_lon_jerk_mps3)
        | (signals["jerk_mps3"] > config.max_jerk_mps3)
    )


def _box_corners(
    x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """(..., 4, 2) corners of oriented boxes."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    dl = np.array([0.5, 0.5, -0.5, -0.5]) * length[..., None]
    dw = np.array([0.5, -0.5, -0.5, 0.5]) * width[..., None]
    return np.stack([x[..., None] + dl * c - dw * s, y[..., None] + dl * s + dw * c], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for oriented rectangles given as (..., 4, 2) corners; (...) bool."""
    overlap = np.ones(np.broadcast_shapes(a.shape, b.shape)[:-2], dtype=bool)
    for box in (a, b):
        for edge in (box[..., 1, :] - box[..., 0, :], box[..., 3, :] - box[..., 0, :]):
            axis = edge[..., None, :]
            pa, pb = (a * axis).sum(-1), (b * axis).sum(-1)
            overlap &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return overlap


def bearing_deg(frames: Frames) -> np.ndarray:
    """(F, K) absolute bearing of each neighbour in the ego frame, 0 = straight ahead, 180 = behind."""
    dx = frames["nb_x_m"] - frames["x_m"][:, None]
    dy = frames["nb_y_m"] - frames["y_m"][:, None]
    h = frames["heading_rad"][:, None]
    forward = dx * np.cos(h) + dy * np.sin(h)
    left = -dx * np.sin(h) + dy * np.cos(h)
    return np.abs(np.degrees(np.arctan2(left, forward)))


def time_to_collision(frames: Frames, config: MetricsConfig) -> np.ndarray:
    """(F,) box TTC in s: ego and neighbour boxes projected at constant velocity every `ttc_step_s` up to the
    horizon; the first overlap. inf when none. Neighbours behind the ego (bearing >= 150 deg) are left out:
    the ego cannot avoid a car running into it from behind (nuPlan counts only ego-at-fault cases)."""
    taus = np.arange(0.0, config.ttc_horizon_s + 1e-9, config.ttc_step_s)
    n_frames, n_neighbours = frames["nb_x_m"].shape
    first = np.full((n_frames, n_neighbours), np.inf)
    # Only pairs whose boxes can meet within the horizon are projected: centres further apart than their
    # relative velocity closes in the horizon, plus both half-diagonals and a metre (far more than rounding),
    # never overlap. The pairs left are computed exactly as all pairs would be.
    with np.errstate(invalid="ignore"):
        ego_heading, nb_heading = frames["heading_rad"][:, None], frames["nb_heading_rad"]
        ego_speed, nb_speed = frames["speed_mps"][:, None], frames["nb_speed_mps"]
        closing = np.hypot(
            nb_speed * np.cos(nb_heading) - ego_speed * np.cos(ego_heading),
            nb_speed * np.sin(nb_heading) - ego_speed * np.sin(ego_heading),
        )
        reach = (
            config.ttc_horizon_s * closing
            + np.hypot(frames["length_m"], frames["width_m"])[:, None] / 2
            + np.hypot(frames["nb_length_m"], frames["nb_width_m"]) / 2
            + 1.0
        )
        distance = np.hypot(
            frames["nb_x_m"] - frames["x_m"][:, None], frames["nb_y_m"] - frames["y_m"][:, None]
        )
        candidate = (distance <= reach) & (bearing_deg(frames) < 150)  # NaN padding is never one
    f, k = np.nonzero(candidate)
    if len(f) == 0:
        return first.min(axis=1) if n_neighbours else np.full(n_frames, np.inf)
    speed, heading = frames["speed_mps"][f, None], frames["heading_rad"][f, None]
    ego_x = frames["x_m"][f, None] + speed * np.cos(heading) * taus  # (C, T)
    ego_y = frames["y_m"][f, None] + speed * np.sin(heading) * taus
    ego = _box_corners(
        ego_x,
        ego_y,
        np.broadcast_to(heading, ego_x.shape),
        *(np.broadcast_to(frames[name][f, None], ego_x.shape) for name in ("length_m", "width_m")),
    )  # (C, T, 4, 2)
    nb_speed, nb_heading = frames["nb_speed_mps"][f, k, None], frames["nb_heading_rad"][f, k, None]
    nb_x = frames["nb_x_m"][f, k, None] + nb_speed * np.cos(nb_heading) * taus  # (C, T)
    nb_y = frames["nb_y_m"][f, k, None] + nb_speed * np.sin(nb_heading) * taus
    others = _box_corners(
        nb_x,
        nb_y,
        np.broadcast_to(nb_heading, nb_x.shape),
        *(np.broadcast_to(frames[name][f, k, None], nb_x.shape) for name in ("nb_length_m", "nb_width_m")),
    )  # (C, T, 4, 2)
    hit = boxes_overlap(ego, others)  # (C, T)
    first[f, k] = np.where(hit.any(-1), taus[np.argmax(hit, axis=-1)], np.inf)
    return first.min(axis=1)


def time_headway(frames: Frames) -> np.ndarray:
    """(F,) bumper-to-bumper gap to the leader divided by the ego's speed, in s; inf without a leader."""
    with np.errstate(divide="ignore", invalid="ignore"):
        headway = frames["leader_gap_m"] / frames["speed_mps"]
    return np.where(np.isfinite(headway) & (frames["speed_mps"] > 0.1), np.maximum(headway, 0.0), np.inf)


def lane_changes(frames: Frames) -> list[tuple[float, int, int]]:
    """(time s, from lane, to lane) for every lane change within a road segment."""
    lane, segment, t = frames["lane"], frames["segment"], frames["t_s"]
    changed = np.flatnonzero((lane[1:] != lane[:-1]) & (segment[1:] == segment[:-1])) + 1
    return [(float(t[i]), int(lane[i - 1]), int(lane[i])) for i in changed]


def ping_pong_times(changes: list[tuple[float, int, int]], window_s: float) -> list[float]:
    """Times of lane changes that reverse the previous one within `window_s`."""
    return [
        t for (t0, a, b), (t, c, d) in zip(changes, changes[1:]) if c == b and d == a and t - t0 <= window_s
    ]


def _run_exceeds(condition: np.ndarray, t: np.ndarray, duration_s: float) -> list[int]:
    """Frames where `condition` has held continuously for more than `duration_s` (first frame of each run)."""
    out: list[int] = []
    start = None
    for i, c in enumerate(condition):
        if not c:
            start = None
            continue
        if start is None:
            start = i
        if t[i] - t[start] > duration_s and (not out or out[-1] < start):
            out.append(i)
    return out


def backward_progress(frames: Frames, dt_s: float, window_s: float = 1.0) -> np.ndarray:
    """(F,) metres travelled backwards over the `window_s` ending at each frame (0 when moving forward)."""
    n = max(1, round(window_s / dt_s))
    cumulative = np.concatenate([[0.0], np.cumsum(frames["ds_m"])])
    ends = np.arange(1, len(cumulative))
    window = cumulative[ends] - cumulative[np.maximum(ends - n, 0)]
    return np.maximum(-window, 0.0)


def autonomy_triggers(
    frames: Frames, dt_s: float, config: MetricsConfig, ttc: np.ndarray | None = None
) -> list[tuple[float, str]]:
    """Every (time s, kind) at which METRICS.md's safety driver would intervene, in time order."""
    t = frames["t_s"]
    if ttc is None:
        ttc = time_to_collision(frames, config)
    triggers: list[tuple[float, str]] = []
    off_centre = np.abs(frames["target_lane_offset_m"]) > config.lane_keeping_offset_m
    triggers += [
        (float(t[i]), "lane_keeping") for i in _run_exceeds(off_centre, t, config.lane_keeping_grace_s)
    ]
    triggers += [(float(t[i]), "imminent_collision") for i in np.flatnonzero(ttc < config.imminent_ttc_s)]
    departure = (
        ~frames["on_road"]
        | (np.abs(frames["heading_error_rad"]) > math.pi / 2)
        | (backward_progress(frames, dt_s) >= 2.0)
    )
    triggers += [(float(t[i]), "road_departure") for i in np.flatnonzero(departure)]
    pings = ping_pong_times(lane_changes(frames), config.ping_pong_s)
    triggers += [(b, "erratic_lateral") for a, b in zip(pings, pings[1:]) if b - a <= config.erratic_window_s]
    stalled = (frames["speed_mps"] < config.stall_speed_fraction * frames["speed_limit_mps"]) & (
        frames["leader_gap_m"] > config.stall_free_road_m
    )
    triggers += [(float(t[i]), "stall") for i in _run_exceeds(stalled, t, config.stall_s)]
    triggers.sort()
    crashed = np.flatnonzero(frames["crashed"])
    if len(crashed):
        t_crash = float(t[crashed[0]])
        if not any(t_crash - config.intervention_s <= tt <= t_crash for tt, _ in triggers):
            triggers.append((t_crash, "collision"))
    return triggers


def count_interventions(triggers: list[tuple[float, str]], hold_s: float) -> list[tuple[float, str]]:
    """The triggers that count: each charges `hold_s`, and triggers inside that time are not counted again."""
    counted: list[tuple[float, str]] = []
    for t, kind in triggers:
        if not counted or t >= counted[-1][0] + hold_s:
            counted.append((t, kind))
    return counted


# ------------------------------------------------------------------------------------------ per episode


def collision_details(frames: Frames, config: MetricsConfig) -> dict[str, Any]:
    """Collision, at-fault and severity, judged on the frame before contact (METRICS.md, after nuPlan)."""
    crashed = np.flatnonzero(frames["crashed"])
    none = {
        "collision": False,
        "at_fault_collision": False,
        "collision_kind": "",
        "collision_severity_mps": math.nan,
        "severe_collision": False,
    }
    if not len(crashed):
        return none
    c = int(crashed[0])
    partners = np.flatnonzero(frames["nb_crashed"][c] == 1.0)
    if not len(partners):  # ran off into an obstacle or a crash the recording cannot attribute: the ego's own
        return {**none, "collision": True, "at_fault_collision": True, "collision_kind": "unknown"}
    partner_id = frames["nb_id"][c, partners[0]]  # neighbours are stored nearest first
    before = max(c - 1, 0)
    slots = np.flatnonzero(frames["nb_id"][before] == partner_id)
    frame, k = (before, int(slots[0])) if len(slots) else (c, int(partners[0]))
    bearing = bearing_deg(frames)[frame, k]
    kind = "front" if bearing <= 30 else "rear" if bearing >= 150 else "lateral"
    partner_speed = frames["nb_speed_mps"][frame, k]
    ego_velocity = frames["speed_mps"][frame] * np.array(
        [math.cos(frames["heading_rad"][frame]), math.sin(frames["heading_rad"][frame])]
    )
    partner_velocity = partner_speed * np.array(
        [math.cos(frames["nb_heading_rad"][frame, k]), math.sin(frames["nb_heading_rad"][frame, k])]
    )
    severity = float(np.linalg.norm(ego_velocity - partner_velocity))
    at_fault = (
        kind == "front"
        or partner_speed < 0.5
        or (kind == "lateral" and bool(frames["changing_lane"][frame] or frames["spans_lanes"][frame]))
    )
    return {
        "collision": True,
        "at_fault_collision": bool(at_fault),
        "collision_kind": kind,
        "collision_severity_mps": severity,
        "severe_collision": severity >= config.severe_collision_mps,
    }


def direction_multiplier(frames: Frames, dt_s: float) -> float:
    """nuPlan's driving-direction compliance: worst 1 s of backward progress < 2 m -> 1, < 6 m -> 0.5, else 0."""
    if (np.abs(frames["heading_error_rad"]) > math.pi / 2).any():
        return 0.0
    worst = float(backward_progress(frames, dt_s).max(initial=0.0))
    return 1.0 if worst < 2.0 else 0.5 if worst < 6.0 else 0.0


def graded_comfort_pct(t: np.ndarray, violations: np.ndarray, taint_s: float) -> float:
    """100 * (1 - tainted time / (T + taint)), where each violating sample taints the following `taint_s`."""
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    intervals = sorted((float(x), float(x) + taint_s) for x in t[violations])
    tainted, end = 0.0, -math.inf
    for a, b in intervals:
        if b > end:
            tainted += b - max(a, end)
            end = b
    return 100.0 * (1.0 - tainted / (duration + taint_s))


def episode_metrics(
    frames: Frames,
    dt_s: float,
    *,
    episode_duration_s: float | None,
    episode_return: float,
    reference_distance_m: float | None,
    config: MetricsConfig,
    triggers: list[tuple[float, str]] | None = None,
) -> dict[str, Any]:
    """One episode's metrics (METRICS.md) from its frame recording.

    Args:
        frames: the per-frame arrays of `drive.sim.frames.FrameRecorder`.
        dt_s: seconds between frames.
        episode_duration_s: the scenario's full episode length (for completion); None where the road's end
            ends the episode, and completion is then the progress ratio.
        episode_return: the environment's summed reward.
        reference_distance_m: distance the reference driver (`rule`) covered on the same seed; None -> ratio 1.
        config: thresholds.
        triggers: autonomy triggers to count instead of recomputing them (takeover mode passes its own).
    """
    t = frames["t_s"]
    n = len(t)
    elapsed_s = n * dt_s
    ttc = time_to_collision(frames, config)
    headway = time_headway(frames)
    collision = collision_details(frames, config)
    distance_m = float(frames["ds_m"].sum())
    progress = (
        1.0
        if not reference_distance_m or reference_distance_m <= 0
        else min(1.0, max(0.0, distance_m / reference_distance_m))
    )
    excess = np.maximum(0.0, frames["speed_mps"] - frames["speed_limit_mps"]).sum() * dt_s
    speed_compliance = max(0.0, 1.0 - excess / (config.speed_excess_norm_mps * elapsed_s))
    signals = comfort_signals(frames, config)
    violations = comfort_violations(signals, config)
    comfort = not violations.any()
    comfort_pct = graded_comfort_pct(signals["t_s"], violations, config.comfort_taint_s)
    changes = lane_changes(frames)
    pings = ping_pong_times(changes, config.ping_pong_s)
    target = frames["target_speed_mps"]
    setpoint_changes = int(np.count_nonzero(np.diff(target[~np.isnan(target)]) != 0))
    traffic = frames["traffic_speed_mps"]
    traffic_mean = float(np.nanmean(traffic)) if np.isfinite(traffic).any() else math.nan
    mean_speed = float(frames["speed_mps"].mean())
    speed_ratio = mean_speed / traffic_mean if traffic_mean and np.isfinite(traffic_mean) else 1.0
    min_speed_factor = 1.0 if speed_ratio >= 1.0 else 0.7 + 0.3 * max(0.0, speed_ratio)
    drivable = bool(frames["on_road"].all())
    direction = direction_multiplier(frames, dt_s)
    ttc_pass = bool(ttc.min() > config.ttc_pass_s)
    making_progress = progress >= config.making_progress_ratio
    if episode_duration_s is None:
        completion = progress
    else:
        completion = min(1.0, elapsed_s / episode_duration_s) if collision["collision"] else 1.0
    gate = float(not collision["at_fault_collision"]) * float(drivable) * direction * float(making_progress)
    score = gate * (5 * progress + 5 * ttc_pass + 4 * speed_compliance + 2 * comfort) / 16
    score_graded = gate * (5 * progress + 5 * ttc_pass + 4 * speed_compliance + 2 * comfort_pct / 100) / 16
    if triggers is None:
        triggers = autonomy_triggers(frames, dt_s, config, ttc)
    interventions = count_interventions(triggers, config.intervention_s)
    km = distance_m / 1000.0
    return {
        **collision,
        "drivable_area_ok": drivable,
        "direction_multiplier": direction,
        "min_ttc_s": float(min(ttc.min(), config.ttc_horizon_s)),
        "ttc_pass": ttc_pass,
        "time_ttc_below_1_5_s": float((ttc < 1.5).sum() * dt_s),
        "time_ttc_below_3_s": float((ttc < 3.0).sum() * dt_s),
        "min_headway_s": float(min(headway.min(), config.headway_cap_s)),
        "tailgating_share": float((headway < config.headway_tailgating_s).mean()),
        "headway_below_2_s_share": float((headway < config.headway_safe_s).mean()),
        "speed_compliance": float(speed_compliance),
        "distance_m": distance_m,
        "progress_ratio": float(progress),
        "making_progress": bool(making_progress),
        "completion": float(completion),
        "mean_speed_mps": mean_speed,
        "traffic_speed_mps": traffic_mean,
        "speed_vs_traffic": float(speed_ratio),
        "max_abs_lon_accel_mps2": float(np.abs(signals["lon_accel_mps2"]).max(initial=0.0)),
        "max_abs_lat_accel_mps2": float(np.abs(signals["lat_accel_mps2"]).max(initial=0.0)),
        "max_abs_yaw_rate_radps": float(np.abs(signals["yaw_rate_radps"]).max(initial=0.0)),
        "max_abs_yaw_accel_radps2": float(np.abs(signals["yaw_accel_radps2"]).max(initial=0.0)),
        "max_abs_lon_jerk_mps3": float(np.abs(signals["lon_jerk_mps3"]).max(initial=0.0)),
        "max_jerk_mps3": float(signals["jerk_mps3"].max(initial=0.0)),
        "comfort": comfort,
        "comfort_pct": float(comfort_pct),
        "lane_changes": len(changes),
        "lane_changes_per_km": len(changes) / km if km > 0 else 0.0,
        "ping_pongs": len(pings),
        "setpoint_changes_per_min": setpoint_changes / (elapsed_s / 60.0),
        "interventions": len(interventions),
        "intervention_kinds": ",".join(kind for _, kind in interventions),
        "elapsed_s": float(elapsed_s),
        "score": float(score),
        "score_graded": float(score_graded),
        "driving_score": float(completion * 0.6 ** int(collision["collision"]) * min_speed_factor),
        "return": float(episode_return),
    }


# ------------------------------------------------------------------------------------------- per policy

# Per-episode booleans reported as rates with Wilson intervals: name in the summary -> column.
RATES: dict[str, str] = {
    "collision_rate": "collision",
    "at_fault_collision_rate": "at_fault_collision",
    "severe_collision_rate": "severe_collision",
    "drivable_area_violation_rate": "drivable_area_violation",
    "ttc_pass_rate": "ttc_pass",
    "making_progress_rate": "making_progress",
    "comfort_rate": "comfort",
}
# Per-episode numbers reported as means with bootstrap intervals: name in the summary -> column.
MEANS: dict[str, str] = {
    "return_mean": "return",
    "score": "score",
    "score_graded": "score_graded",
    "driving_score": "driving_score",
    "mean_speed_mps": "mean_speed_mps",
    "speed_vs_traffic": "speed_vs_traffic",
    "progress_ratio": "progress_ratio",
    "completion": "completion",
    "speed_compliance": "speed_compliance",
    "direction_multiplier": "direction_multiplier",
    "min_ttc_s": "min_ttc_s",
    "time_ttc_below_1_5_s": "time_ttc_below_1_5_s",
    "time_ttc_below_3_s": "time_ttc_below_3_s",
    "min_headway_s": "min_headway_s",
    "tailgating_share": "tailgating_share",
    "headway_below_2_s_share": "headway_below_2_s_share",
    "comfort_pct": "comfort_pct",
    "max_abs_lon_accel_mps2": "max_abs_lon_accel_mps2",
    "max_abs_lat_accel_mps2": "max_abs_lat_accel_mps2",
    "max_abs_yaw_rate_radps": "max_abs_yaw_rate_radps",
    "max_abs_lon_jerk_mps3": "max_abs_lon_jerk_mps3",
    "lane_changes_per_km": "lane_changes_per_km",
    "ping_pongs": "ping_pongs",
    "setpoint_changes_per_min": "setpoint_changes_per_min",
}
# Where a higher value is better; used to mark the better policy and to read gates.
HIGHER_IS_BETTER: dict[str, bool] = {
    **{name: name in ("ttc_pass_rate", "making_progress_rate", "comfort_rate") for name in RATES},
    **{
        name: name
        in (
            "return_mean",
            "score",
            "score_graded",
            "driving_score",
            "mean_speed_mps",
            "speed_vs_traffic",
            "progress_ratio",
            "completion",
            "speed_compliance",
            "direction_multiplier",
            "min_ttc_s",
            "min_headway_s",
            "comfort_pct",
        )
        for name in MEANS
    },
    "autonomy_pct": True,
    "autonomy_takeover_pct": True,
    "collisions_per_1000_km": False,
    "interventions_per_100_km": False,
}


def _autonomy(rows: list[dict[str, Any]], hold_s: float) -> float:
    elapsed = sum(r["elapsed_s"] for r in rows)
    return (
        100.0 * (1.0 - sum(r["interventions"] for r in rows) * hold_s / elapsed) if elapsed > 0 else math.nan
    )


def summarize_policy(
    rows: list[dict[str, Any]],
    *,
    rng: np.random.Generator,
    config: MetricsConfig,
    takeover_rows: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Pool one policy's episode rows: rates with Wilson intervals, means with bootstrap intervals, autonomy.

    `takeover_rows` are the same seeds driven in takeover mode (the fallback drives after each trigger).
    """
    n = len(rows)
    out: dict[str, Any] = {"episodes": n}
    for name, column in RATES.items():
        if column == "drivable_area_violation":
            hits = sum(not r["drivable_area_ok"] for r in rows)
        else:
            hits = sum(bool(r[column]) for r in rows)
        out[name] = hits / n if n else math.nan
        out[f"{name}_ci"] = list(wilson_interval(hits, n))
    for name, column in MEANS.items():
        values = np.array([r[column] for r in rows], dtype=float)
        out[name] = float(values.mean()) if n else math.nan
        out[f"{name}_ci"] = list(bootstrap_interval(values, rng=rng))
    total_km = sum(r["distance_m"] for r in rows) / 1000.0
    interventions = sum(r["interventions"] for r in rows)
    out["distance_km"] = total_km
    out["collisions_per_1000_km"] = (
        1000.0 * sum(r["collision"] for r in rows) / total_km if total_km > 0 else math.nan
    )
    out["autonomy_pct"] = _autonomy(rows, config.intervention_s)
    resamples = (
        [_autonomy([rows[i] for i in rng.integers(0, n, n)], config.intervention_s) for _ in range(500)]
        if n
        else []
    )
    out["autonomy_pct_ci"] = (
        [float(np.quantile(resamples, 0.025)), float(np.quantile(resamples, 0.975))] if n else [math.nan] * 2
    )
    out["interventions"] = interventions
    out["interventions_per_100_km"] = 100.0 * interventions / total_km if total_km > 0 else math.nan
    out["km_per_intervention"] = total_km / interventions if interventions else None
    if takeover_rows:
        out["autonomy_takeover_pct"] = _autonomy(takeover_rows, config.intervention_s)
        out["takeover_interventions"] = sum(r["interventions"] for r in takeover_rows)
        out["takeover_collision_rate"] = sum(r["collision"] for r in takeover_rows) / len(takeover_rows)
    return out


# Per-episode metrics compared seed by seed in reports; the yes/no ones get McNemar's test.
PAIRED_METRICS = (
    "score",
    "return",
    "collision",
    "at_fault_collision",
    "mean_speed_mps",
    "min_ttc_s",
    "comfort_pct",
)
BINARY_METRICS = ("collision", "at_fault_collision")


def paired_differences(
    rows: list[dict[str, Any]], baseline: list[dict[str, Any]], rng: np.random.Generator
) -> dict[str, Any]:
    """Per-seed differences to a baseline policy on the same seeds: the mean, a bootstrap interval over
    seeds and a p-value for "no difference" (McNemar's exact test for the yes/no metrics, with the counts of
    seeds where only one of the two crashed; the paired bootstrap for the others)."""
    base = {r["seed"]: r for r in baseline}
    shared = [r for r in rows if r["seed"] in base]
    out: dict[str, Any] = {"seeds": len(shared)}
    for metric in PAIRED_METRICS:
        diffs = np.array([float(r[metric]) - float(base[r["seed"]][metric]) for r in shared])
        low, high, p = paired_bootstrap(diffs, rng=rng)
        out[f"{metric}_diff"] = float(diffs.mean()) if len(diffs) else math.nan
        out[f"{metric}_diff_ci"] = [low, high]
        if metric in BINARY_METRICS:
            only_this = int(sum(bool(r[metric]) and not bool(base[r["seed"]][metric]) for r in shared))
            only_base = int(sum(bool(base[r["seed"]][metric]) and not bool(r[metric]) for r in shared))
            out[f"{metric}_only_this"], out[f"{metric}_only_base"] = only_this, only_base
            p = mcnemar_p(only_this, only_base)
        out[f"{metric}_diff_p"] = p
    return out


def difficulty_buckets(parts: dict[str, list[dict[str, Any]]], by: Sequence[str]) -> list[dict[str, Any]]:
    """Every policy's collision rate on seeds grouped by who crashes there, as the driving literature reports
    by difficulty: one bucket per policy in `by` (the shared seeds where it crashes; buckets may overlap),
    then the rest (the seeds where none of them does). Rates come with Wilson intervals."""
    crashed = {label: {r["seed"]: bool(r["collision"]) for r in rows} for label, rows in parts.items()}
    seeds = sorted(set.intersection(*(set(c) for c in crashed.values()))) if crashed else []
    groups = [(f"seeds where {b} crashes", [s for s in seeds if crashed[b][s]]) for b in by]
    groups.append(
        ("the rest" if by else "all seeds", [s for s in seeds if not any(crashed[b][s] for b in by)])
    )
    buckets = []
    for name, group in groups:
        hits = {label: sum(crashed[label][s] for s in group) for label in parts}
        buckets.append(
            {
                "bucket": name,
                "seeds": len(group),
                "collision_rate": {k: (v / len(group) if group else None) for k, v in hits.items()},
                "collision_ci": {k: list(wilson_interval(v, len(group))) for k, v in hits.items()},
            }
        )
    return buckets


def summarize_report(
    meta: dict[str, Any],
    parts: dict[str, dict[str, list[dict[str, Any]]]],
    config: MetricsConfig,
    seed: int = 0,
    bucket_by: Sequence[str] | None = None,
) -> dict[str, Any]:
    """summary.json's content: `meta`, then per policy its pooled metrics and paired differences to the first,
    and the collision rates by difficulty bucket.

    Args:
        parts: policy label -> mode ("counting" / "takeover") -> episode rows.
        bucket_by: the policies whose crashes define the difficulty buckets (default: the first policy).
    """
    rng = np.random.default_rng(seed)
    labels = list(parts)
    policies: dict[str, Any] = {}
    for label in labels:
        counting, takeover = parts[label].get("counting"), parts[label].get("takeover")
        main = counting or takeover
        assert main is not None, f"{label} has no episodes"
        summary = summarize_policy(main, rng=rng, config=config, takeover_rows=takeover if counting else None)
        if not counting:
            summary["autonomy_takeover_pct"] = summary["autonomy_pct"]
        if label != labels[0]:
            base = parts[labels[0]].get("counting") or parts[labels[0]].get("takeover")
            assert base is not None, f"{labels[0]} has no episodes"
            summary["paired_vs"] = labels[0]
            summary.update({f"paired_{k}": v for k, v in paired_differences(main, base, rng).items()})
        policies[label] = summary
    main_rows = {label: parts[label].get("counting") or parts[label]["takeover"] for label in labels}
    by = list(labels[:1] if bucket_by is None else bucket_by)
    unknown = [b for b in by if b not in parts]
    if unknown:
        raise ValueError(
            f"no policy labelled {', '.join(unknown)} to bucket by: choose from {', '.join(labels)}"
        )
    return {**meta, "policies": policies, "buckets": difficulty_buckets(main_rows, by)}
