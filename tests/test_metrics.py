"""Metrics on hand-made frame arrays with known answers."""

import math

import numpy as np
import pytest

from drive.metrics import (
    MetricsConfig,
    autonomy_triggers,
    collision_details,
    count_interventions,
    episode_metrics,
    graded_comfort_pct,
    lane_changes,
    ping_pong_times,
    savgol_derivative,
    time_headway,
    time_to_collision,
)
from drive.sim.frames import EGO_FRAME_SIGNALS, N_NEIGHBOURS, NEIGHBOUR_FRAME_SIGNALS

CONFIG = MetricsConfig()
DT = 0.1


def straight_frames(n: int = 100, speed: float = 20.0, dt: float = DT) -> dict[str, np.ndarray]:
    """The ego alone on lane 1 of a straight road at constant speed, heading +x."""
    t = np.arange(n) * dt
    frames = {name: np.zeros(n) for name in EGO_FRAME_SIGNALS}
    frames.update(
        t_s=t,
        x_m=speed * t,
        speed_mps=np.full(n, speed),
        length_m=np.full(n, 5.0),
        width_m=np.full(n, 2.0),
        lane=np.ones(n, dtype=np.int64),
        segment=np.zeros(n, dtype=np.int64),
        ds_m=np.r_[0.0, np.full(n - 1, speed * dt)],
        speed_limit_mps=np.full(n, 30.0),
        target_speed_mps=np.full(n, speed),
        on_road=np.ones(n, bool),
        spans_lanes=np.zeros(n, bool),
        changing_lane=np.zeros(n, bool),
        leader_gap_m=np.full(n, np.inf),
        leader_speed_mps=np.full(n, np.nan),
        traffic_speed_mps=np.full(n, speed),
        crashed=np.zeros(n, bool),
    )
    for name in NEIGHBOUR_FRAME_SIGNALS:
        frames[name] = np.full((n, N_NEIGHBOURS), np.nan)
    frames["nb_id"] = np.full((n, N_NEIGHBOURS), -1, dtype=np.int64)
    return frames


def add_vehicle(frames, slot: int, x: np.ndarray, y: float, speed: float, vehicle_id: int = 1) -> None:
    n = len(frames["t_s"])
    frames["nb_id"][:, slot] = vehicle_id
    frames["nb_x_m"][:, slot] = x
    frames["nb_y_m"][:, slot] = y
    frames["nb_heading_rad"][:, slot] = 0.0
    frames["nb_speed_mps"][:, slot] = speed
    frames["nb_length_m"][:, slot] = 5.0
    frames["nb_width_m"][:, slot] = 2.0
    frames["nb_crashed"][:, slot] = np.zeros(n)


def test_follower_at_constant_speed_and_gap_has_known_headway_and_ttc():
    frames = straight_frames(n=5, speed=20.0)
    gap = 20.0
    add_vehicle(frames, 0, frames["x_m"] + gap + 5.0, 0.0, speed=20.0)  # same speed: the gap never closes
    frames["leader_gap_m"][:] = gap
    assert np.allclose(time_headway(frames), gap / 20.0)
    assert np.isinf(time_to_collision(frames, CONFIG)).all()
    # A leader 10 m/s slower closes the 20 m gap in 2 s.
    add_vehicle(frames, 0, frames["x_m"][0] + gap + 5.0 + 10.0 * frames["t_s"], 0.0, speed=10.0)
    ttc = time_to_collision(frames, CONFIG)
    assert ttc[0] == pytest.approx(2.0, abs=CONFIG.ttc_step_s + 1e-9)


def test_no_leader_gives_infinite_ttc_and_headway():
    frames = straight_frames()
    assert np.isinf(time_to_collision(frames, CONFIG)).all()
    assert np.isinf(time_headway(frames)).all()
    metrics = episode_metrics(
        frames, DT, episode_duration_s=10.0, episode_return=1.0, reference_distance_m=None, config=CONFIG
    )
    assert metrics["min_ttc_s"] == CONFIG.ttc_horizon_s and metrics["ttc_pass"]
    assert metrics["tailgating_share"] == 0.0


def test_a_vehicle_behind_does_not_count_for_ttc():
    frames = straight_frames(n=5)
    add_vehicle(frames, 0, frames["x_m"] - 10.0, 0.0, speed=30.0)  # closing in from behind
    assert np.isinf(time_to_collision(frames, CONFIG)).all()


def test_lane_change_of_known_duration_has_known_lateral_acceleration():
    duration, width, speed = 4.0, 4.0, 20.0
    frames = straight_frames(n=int(8.0 / DT), speed=speed)
    t = frames["t_s"]
    phase = np.clip((t - 2.0) / duration, 0.0, 1.0)
    y = width / 2 * (1 - np.cos(np.pi * phase))
    vy = np.where((phase > 0) & (phase < 1), width / 2 * np.pi / duration * np.sin(np.pi * phase), 0.0)
    frames["y_m"] = y
    frames["heading_rad"] = np.arctan2(vy, speed)
    frames["x_m"] = np.concatenate([[0.0], np.cumsum(speed * np.cos(frames["heading_rad"][:-1]) * DT)])
    metrics = episode_metrics(
        frames, DT, episode_duration_s=8.0, episode_return=0.0, reference_distance_m=None, config=CONFIG
    )
    peak = width / 2 * (np.pi / duration) ** 2  # max of y''
    assert metrics["max_abs_lat_accel_mps2"] == pytest.approx(peak, rel=0.15)
    assert metrics["comfort"]  # 1.2 m/s^2 is well inside nuPlan's bounds


def test_constant_speed_is_comfortable_and_a_hard_brake_is_not():
    frames = straight_frames()
    metrics = episode_metrics(
        frames, DT, episode_duration_s=10.0, episode_return=0.0, reference_distance_m=None, config=CONFIG
    )
    assert metrics["comfort"] and metrics["comfort_pct"] == 100.0
    assert metrics["max_abs_lon_accel_mps2"] == pytest.approx(0.0, abs=1e-9)
    braking = straight_frames()
    braking["speed_mps"] = np.maximum(20.0 - 8.0 * np.clip(braking["t_s"] - 5.0, 0, None), 0.0)
    metrics = episode_metrics(
        braking, DT, episode_duration_s=10.0, episode_return=0.0, reference_distance_m=None, config=CONFIG
    )
    assert not metrics["comfort"] and metrics["comfort_pct"] < 100.0
    assert metrics["max_abs_lon_accel_mps2"] == pytest.approx(8.0, rel=0.1)


def test_savgol_derivative_of_a_quadratic_is_exact():
    t = np.arange(30) * 0.1
    values = 3.0 * t**2 - 2.0 * t + 1.0
    assert np.allclose(savgol_derivative(values, 7, 0.1), 6.0 * t - 2.0)


def test_graded_comfort_taints_three_seconds_per_violation():
    t = np.arange(101) * 0.1  # 10 s
    violations = np.zeros(101, bool)
    violations[0] = True
    assert graded_comfort_pct(t, violations, 3.0) == pytest.approx(100 * (1 - 3.0 / 13.0))


def test_speed_compliance_is_zero_at_the_normalising_excess():
    frames = straight_frames(speed=30.0 + 2.23)
    metrics = episode_metrics(
        frames, DT, episode_duration_s=10.0, episode_return=0.0, reference_distance_m=None, config=CONFIG
    )
    assert metrics["speed_compliance"] == pytest.approx(0.0, abs=1e-9)


def test_progress_ratio_against_the_reference():
    frames = straight_frames(speed=20.0)  # 99 frames of 2 m
    metrics = episode_metrics(
        frames, DT, episode_duration_s=10.0, episode_return=0.0, reference_distance_m=396.0, config=CONFIG
    )
    assert metrics["progress_ratio"] == pytest.approx(0.5)
    assert metrics["making_progress"]


def _crash(
    frames, at: int, partner_x: np.ndarray, partner_speed: float, changing_lane: bool = False, y: float = 0.0
):
    add_vehicle(frames, 0, partner_x, y, partner_speed, vehicle_id=7)
    frames["crashed"][at:] = True
    frames["nb_crashed"][at:, 0] = 1.0
    frames["changing_lane"][:] = changing_lane
    return {k: v[: at + 1] for k, v in frames.items()}


def test_rear_ending_the_leader_is_at_fault_and_being_rear_ended_is_not():
    frames = straight_frames(n=20, speed=20.0)
    ahead = _crash(frames, 10, frames["x_m"] + 5.5, 10.0)  # a slower car just ahead
    details = collision_details(ahead, CONFIG)
    assert details["collision"] and details["at_fault_collision"] and details["collision_kind"] == "front"
    assert details["collision_severity_mps"] == pytest.approx(10.0)
    frames = straight_frames(n=20, speed=20.0)
    behind = _crash(frames, 10, frames["x_m"] - 5.5, 35.0)
    details = collision_details(behind, CONFIG)
    assert details["collision"] and not details["at_fault_collision"] and details["collision_kind"] == "rear"


def test_side_contact_is_at_fault_only_while_changing_lane():
    for changing, expected in ((True, True), (False, False)):
        frames = straight_frames(n=20, speed=20.0)
        side = _crash(frames, 10, frames["x_m"].copy(), 20.0, changing_lane=changing, y=2.5)
        details = collision_details(side, CONFIG)
        assert details["collision_kind"] == "lateral" and details["at_fault_collision"] is expected


def test_lane_changes_and_ping_pong():
    frames = straight_frames(n=100)
    frames["lane"][20:] = 2
    frames["lane"][50:] = 1  # back within 3 s: a ping-pong
    frames["lane"][90:] = 0
    changes = lane_changes(frames)
    assert [(a, b) for _, a, b in changes] == [(1, 2), (2, 1), (1, 0)]
    assert ping_pong_times(changes, 4.0) == [pytest.approx(5.0)]


def test_interventions_charge_six_seconds_and_absorb_triggers_inside():
    triggers = [(0.0, "a"), (3.0, "b"), (6.0, "c"), (20.0, "d")]
    assert [kind for _, kind in count_interventions(triggers, 6.0)] == ["a", "c", "d"]


def test_stall_and_lane_keeping_triggers():
    frames = straight_frames(n=100, speed=5.0)  # far below half the 30 m/s limit, free road, 10 s
    kinds = [kind for _, kind in autonomy_triggers(frames, DT, CONFIG)]
    assert kinds == ["stall"]
    frames = straight_frames(n=100)
    frames["target_lane_offset_m"][:] = 1.5  # off-centre for 10 s
    triggers = autonomy_triggers(frames, DT, CONFIG)
    assert [kind for _, kind in triggers] == ["lane_keeping"]
    assert triggers[0][0] == pytest.approx(3.1, abs=DT + 1e-9)


def test_a_crash_without_warning_is_a_collision_trigger():
    frames = straight_frames(n=20, speed=20.0)
    frames["crashed"][15:] = True
    triggers = autonomy_triggers(frames, DT, CONFIG)
    assert triggers == [(pytest.approx(1.5), "collision")]
    assert not math.isnan(triggers[0][0])


def _ttc_of_every_pair(frames, config):
    """Box TTC projecting every neighbour, as the metric is defined (no pruning)."""
    from drive.metrics import _box_corners, bearing_deg, boxes_overlap

    taus = np.arange(0.0, config.ttc_horizon_s + 1e-9, config.ttc_step_s)
    speed, heading = frames["speed_mps"][:, None], frames["heading_rad"][:, None]
    ego_x = frames["x_m"][:, None] + speed * np.cos(heading) * taus
    ego_y = frames["y_m"][:, None] + speed * np.sin(heading) * taus
    shape = ego_x.shape
    ego = _box_corners(
        ego_x, ego_y, np.broadcast_to(heading, shape),
        np.broadcast_to(frames["length_m"][:, None], shape), np.broadcast_to(frames["width_m"][:, None], shape),
    )  # fmt: skip
    nb_speed, nb_heading = frames["nb_speed_mps"][..., None], frames["nb_heading_rad"][..., None]
    nb_x = frames["nb_x_m"][..., None] + nb_speed * np.cos(nb_heading) * taus
    nb_y = frames["nb_y_m"][..., None] + nb_speed * np.sin(nb_heading) * taus
    shape = nb_x.shape
    others = _box_corners(
        nb_x, nb_y, np.broadcast_to(nb_heading, shape),
        np.broadcast_to(frames["nb_length_m"][..., None], shape),
        np.broadcast_to(frames["nb_width_m"][..., None], shape),
    )  # fmt: skip
    with np.errstate(invalid="ignore"):
        hit = boxes_overlap(ego[:, None], others) & (bearing_deg(frames) < 150)[..., None]
    return np.where(hit.any(-1), taus[np.argmax(hit, axis=-1)], np.inf).min(axis=1)


def test_ttc_equals_projecting_every_pair():
    """TTC projects only pairs that can meet within the horizon; on crowded random scenes (near misses,
    head-on, crossing, NaN padding) it gives what projecting every pair gives."""
    from drive.metrics import MetricsConfig, time_to_collision

    rng = np.random.default_rng(0)
    n, k = 4000, 8
    frames = {
        "x_m": rng.uniform(0, 50, n),
        "y_m": rng.uniform(0, 12, n),
        "heading_rad": rng.normal(0, 0.3, n),
        "speed_mps": rng.uniform(0, 35, n),
        "length_m": np.full(n, 5.0),
        "width_m": np.full(n, 2.0),
        "nb_x_m": rng.uniform(-40, 120, (n, k)),
        "nb_y_m": rng.uniform(-4, 16, (n, k)),
        "nb_heading_rad": rng.normal(0, 1.0, (n, k)),
        "nb_speed_mps": rng.uniform(0, 35, (n, k)),
        "nb_length_m": np.full((n, k), 5.0),
        "nb_width_m": np.full((n, k), 2.0),
    }
    padding = rng.random((n, k)) < 0.2
    for name in ("nb_x_m", "nb_y_m", "nb_heading_rad", "nb_speed_mps", "nb_length_m", "nb_width_m"):
        frames[name][padding] = np.nan
    config = MetricsConfig()
    expected = _ttc_of_every_pair(frames, config)
    assert 0.05 < np.isfinite(expected).mean() < 0.95  # both kinds of frame are well represented
    assert np.array_equal(time_to_collision(frames, config), expected)


@pytest.mark.parametrize(
    "only_first, only_second, p",
    [
        (1, 9, 22 / 1024),  # statsmodels mcnemar(exact=True): 2 * binom.cdf(1, 10, 0.5)
        (5, 5, 1.0),
        (0, 0, 1.0),
        (0, 12, 2 / 4096),
        (
            30,
            45,
            2
            * sum(math.exp(math.lgamma(76) - math.lgamma(k + 1) - math.lgamma(76 - k)) for k in range(31))
            / 2**75,
        ),
    ],
)
def test_mcnemars_exact_test_matches_the_binomial_tail(only_first, only_second, p):
    from drive.stats import mcnemar_p

    assert mcnemar_p(only_first, only_second) == pytest.approx(p, rel=1e-12)
    assert mcnemar_p(only_second, only_first) == pytest.approx(p, rel=1e-12)


def test_episodes_to_separate_two_rates_gives_the_power_asked_for():
    from drive.stats import episodes_to_separate

    # The textbook case: 10% against 20% at 80% power needs 197 per group without continuity correction.
    assert episodes_to_separate(0.1, 0.2) == 197
    # Simulated: two-proportion z-tests on that many episodes per policy reject about 80% of the time.
    n = episodes_to_separate(0.006, 0.014)
    rng = np.random.default_rng(0)
    a, b = rng.binomial(n, 0.006, 20_000) / n, rng.binomial(n, 0.014, 20_000) / n
    z = (b - a) / np.sqrt((a * (1 - a) + b * (1 - b)) / n)
    assert abs(np.mean(np.abs(z) > 1.959964) - 0.8) < 0.02


def test_the_paired_bootstrap_tells_a_real_difference_from_noise():
    from drive.stats import paired_bootstrap

    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 1.0, 2000)
    low, high, p_shifted = paired_bootstrap(noise + 0.2, rng=rng)
    assert 0.1 < low < 0.2 < high < 0.3 and p_shifted < 0.001
    low, high, p_none = paired_bootstrap(noise - noise.mean(), rng=rng)
    assert low < 0 < high and p_none > 0.5


def test_paired_differences_count_the_seeds_where_only_one_crashed():
    from drive.metrics import paired_differences

    def rows(crashes):
        return [
            {"seed": s, "collision": c, "at_fault_collision": c, "score": 1.0 - c, "return": 10.0 - c,
             "mean_speed_mps": 25.0, "min_ttc_s": 3.0, "comfort_pct": 100.0}
            for s, c in enumerate(crashes)
        ]  # fmt: skip

    base = rows([0] * 40 + [1] * 2 + [0] * 8)
    this = rows([0] * 40 + [0] * 2 + [1] * 8)
    out = paired_differences(this, base, np.random.default_rng(0))
    assert (out["collision_only_this"], out["collision_only_base"]) == (8, 2)
    assert out["collision_diff"] == pytest.approx(6 / 50)
    assert out["collision_diff_p"] == pytest.approx(2 * (1 + 10 + 45) / 1024)
    assert out["seeds"] == 50


def test_difficulty_buckets_give_each_policys_rate_where_the_expert_or_bc_crashes():
    from drive.metrics import difficulty_buckets

    crashes = {
        "rule": [1, 0, 0, 0, 0, 0, 0, 0],
        "bc": [1, 1, 1, 0, 0, 0, 0, 0],
        "ppo": [0, 1, 0, 0, 0, 0, 0, 1],
    }
    parts = {k: [{"seed": s, "collision": c} for s, c in enumerate(v)] for k, v in crashes.items()}
    buckets = {b["bucket"]: b for b in difficulty_buckets(parts, ["rule", "bc"])}
    assert buckets["seeds where rule crashes"]["seeds"] == 1
    assert buckets["seeds where bc crashes"]["collision_rate"] == {"rule": 1 / 3, "bc": 1.0, "ppo": 1 / 3}
    rest = buckets["the rest"]
    assert rest["seeds"] == 5 and rest["collision_rate"]["ppo"] == pytest.approx(1 / 5)
    assert rest["collision_rate"]["rule"] == 0.0
