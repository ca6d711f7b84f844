"""The batched core's dynamics: highway-env 1.12's straight-road traffic, compiled, for many envs at once.

One call steps every active env through one policy step: the ego's meta-action or continuous command,
then per simulation frame highway-env's `Road.act` (ego control, IDM car following, MOBIL lane changes
in road order) and `Road.step` (kinematic bicycle, closest lane, rectangle collisions in pair order).
Each formula is highway-env's, operation for operation in the same order, so results are bitwise equal
to the exact core's. On highway-env's straight road every lane starts at (0, 4 k) and points along x, so
a lane's local coordinates of (x, y) are (x, y - 4 k): stock's dot products with (1, 0) and (-0, 1)
give exactly those values.

Where numpy's rounding differs from plain arithmetic, it is matched: a 2x2 @ 2x4 matrix product (a
vehicle's rectangle) is a fused multiply-add per entry, as OpenBLAS computes it; two-element dot
products and norms are plain products and sums. Transcendental functions are the C library's, as
numpy's are. numba compiles without fastmath, so no operation is contracted or reordered.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

# highway-env 1.12's constants (vehicle/kinematics.py, controller.py, behavior.py, road/lane.py).
LENGTH = 5.0
WIDTH = 2.0
HALF_LENGTH = LENGTH / 2
DIAGONAL = math.sqrt(LENGTH**2 + WIDTH**2)
MAX_SPEED = 40.0
MIN_SPEED = -40.0
LANE_WIDTH = 4.0
LANE_LENGTH = 10000.0
LANE_VEHICLE_LENGTH = 5.0  # AbstractLane.VEHICLE_LENGTH: on-lane margin at both ends
SPEED_LIMIT = 30.0
TAU_ACC = 0.6
TAU_HEADING = 0.2
TAU_LATERAL = 0.6
TAU_PURSUIT = 0.5 * TAU_HEADING
KP_A = 1 / TAU_ACC
KP_HEADING = 1 / TAU_HEADING
KP_LATERAL = 1 / TAU_LATERAL
MAX_STEERING_ANGLE = np.pi / 3
ACC_MAX = 6.0
COMFORT_ACC_MAX = 3.0
COMFORT_ACC_MIN = -5.0
DISTANCE_WANTED = 5.0 + LENGTH
TIME_WANTED = 1.5
TWO_SQRT_AB = 2 * np.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN)
POLITENESS = 0.0
LANE_CHANGE_MIN_ACC_GAIN = 0.2
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
LANE_CHANGE_DELAY = 1.0

# The ego's meta-actions (DiscreteMetaAction.ACTIONS_ALL).
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = 0, 1, 2, 3, 4

jit = numba.njit(cache=True, nogil=True)


@intrinsic
def _fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]
    """a * b + c rounded once (LLVM's fma), as OpenBLAS's small matrix products compute each term."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        double = ir.DoubleType()
        fma = builder.module.declare_intrinsic("llvm.fma", [double], ir.FunctionType(double, [double] * 3))
        return builder.call(fma, args)

    return sig, codegen


@jit
def clip(x: float, low: float, high: float) -> float:
    """np.clip on one float: max with low, then min with high; NaN passes through."""
    if not (x != x or x > low):
        x = low
    if not (x != x or x < high):
        x = high
    return x


@jit
def not_zero(x: float) -> float:
    if abs(x) > 1e-2:
        return x
    return 1e-2 if x >= 0 else -1e-2


@jit
def wrap_to_pi(x: float) -> float:
    return ((x + np.pi) % (2 * np.pi)) - np.pi


@jit
def lateral(y: float, lane: int) -> float:
    """The lateral coordinate of y on lane `lane` (stock: dot(position - start, (-0, 1)))."""
    return y - lane * LANE_WIDTH


@jit
def closest_lane(x: float, y: float, heading: float, lanes: int) -> int:
    """Stock `get_closest_lane_index`: the first lane minimising distance_with_heading."""
    best, best_distance = 0, np.inf
    angle = abs(wrap_to_pi(heading - 0.0))
    beyond_end = x - LANE_LENGTH
    before_start = 0 - x
    for k in range(lanes):
        distance = abs(lateral(y, k)) + (0.0 if 0 > beyond_end else beyond_end)
        distance = distance + (0.0 if 0 > before_start else before_start) + 1.0 * angle
        if distance < best_distance:
            best, best_distance = k, distance
    return best


@jit
def on_lane(x: float, y: float, lane: int, margin: float) -> bool:
    return (
        abs(lateral(y, lane)) <= LANE_WIDTH / 2 + margin
        and -LANE_VEHICLE_LENGTH <= x < LANE_LENGTH + LANE_VEHICLE_LENGTH
    )


@jit
def reachable(x: float, y: float, lane: int) -> bool:
    """Stock `is_reachable_from`."""
    return abs(lateral(y, lane)) <= 2 * LANE_WIDTH and 0 <= x < LANE_LENGTH + LANE_VEHICLE_LENGTH


@jit
def lane_members(x: np.ndarray, y: np.ndarray, count: int, lanes: int, out: np.ndarray) -> None:
    """out[k, j]: whether vehicle j is on lane k for the neighbour search (stock: on_lane, margin 1 m)."""
    for k in range(lanes):
        for j in range(count):
            out[k, j] = on_lane(x[j], y[j], k, 1.0)


@jit
def neighbours(x: np.ndarray, members: np.ndarray, count: int, i: int, lane: int) -> tuple[int, int]:
    """Stock `Road.neighbour_vehicles(i, lane)`: (leader, follower) indexes on that lane, -1 for none.

    The leader is the nearest at or ahead of i's coordinate (ties: the last in road order), the follower
    the nearest behind (ties: the first). `members` is `lane_members` of the frame."""
    s = x[i]
    front, rear = -1, -1
    s_front, s_rear = 0.0, 0.0
    on = members[lane]
    for j in range(count):
        if j == i or not on[j]:
            continue
        s_v = x[j]
        if s <= s_v and (front < 0 or s_v <= s_front):
            front, s_front = j, s_v
        if s_v < s and (rear < 0 or s_v > s_rear):
            rear, s_rear = j, s_v
    return front, rear


@jit
def leaders(x: np.ndarray, y: np.ndarray, lane: np.ndarray, lanes: int, out: np.ndarray) -> None:
    """out[f]: the leader of vehicle 0 on its lane `lane[f]` in frame f of (frames, vehicles) positions,
    -1 for none: `neighbours` of each frame, as the frame source asks it."""
    frames, count = x.shape
    members = np.empty((lanes, count), dtype=np.bool_)
    for f in range(frames):
        lane_members(x[f], y[f], count, lanes, members)
        out[f] = neighbours(x[f], members, count, 0, lane[f])[0]


@jit
def desired_gap(speed: np.ndarray, cos_h: np.ndarray, sin_h: np.ndarray, ego: int, front: int) -> float:
    """Stock `IDMVehicle.desired_gap`, projected: dv = (v_ego - v_front) . direction_ego. `cos_h`, `sin_h`
    are the vehicles' heading cosines and sines of the frame."""
    c, s = cos_h[ego], sin_h[ego]
    dvx = speed[ego] * c - speed[front] * cos_h[front]
    dvy = speed[ego] * s - speed[front] * sin_h[front]
    dv = dvx * c + dvy * s
    return DISTANCE_WANTED + speed[ego] * TIME_WANTED + speed[ego] * dv / TWO_SQRT_AB


@jit
def idm_acceleration(
    x: np.ndarray,
    speed: np.ndarray,
    cos_h: np.ndarray,
    sin_h: np.ndarray,
    target_speed: np.ndarray,
    has_target: np.ndarray,
    delta: float,
    ego: int,
    front: int,
) -> float:
    """Stock `IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`, with the caller's delta."""
    if ego < 0:
        return 0.0
    ego_target_speed = clip(target_speed[ego], 0.0, SPEED_LIMIT) if has_target[ego] else 0.0
    ego_speed = 0.0 if 0 > speed[ego] else speed[ego]
    acceleration = COMFORT_ACC_MAX * (1 - (ego_speed / abs(not_zero(ego_target_speed))) ** delta)
    if front >= 0:
        d = x[front] - x[ego]
        ratio = desired_gap(speed, cos_h, sin_h, ego, front) / not_zero(d)
        acceleration -= COMFORT_ACC_MAX * (ratio * ratio)
    return acceleration


@jit
def steering_control(x: float, y: float, heading: float, speed: float, target_lane: int) -> float:
    """Stock `ControlledVehicle.steering_control` on a straight lane (heading 0)."""
    lane_lateral = lateral(y, target_lane)
    lateral_speed_command = -KP_LATERAL * lane_lateral
    heading_command = math.asin(clip(lateral_speed_command / not_zero(speed), -1.0, 1.0))
    heading_ref = 0.0 + clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - heading)
    slip_angle = math.asin(clip(HALF_LENGTH / not_zero(speed) * heading_rate_command, -1.0, 1.0))
    steering_angle = math.atan(2 * math.tan(slip_angle))
    return clip(steering_angle, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


@jit
def speed_to_index(speed: float, target_speeds: np.ndarray) -> int:
    n = target_speeds.size
    fraction = (speed - target_speeds[0]) / (target_speeds[n - 1] - target_speeds[0])
    return int(clip(np.rint(fraction * (n - 1)), 0.0, n - 1.0))


@jit
def mobil(
    x: np.ndarray,
    members: np.ndarray,
    speed: np.ndarray,
    cos_h: np.ndarray,
    sin_h: np.ndarray,
    target_speed: np.ndarray,
    has_target: np.ndarray,
    lane: np.ndarray,
    count: int,
    i: int,
    delta: float,
    candidate: int,
) -> bool:
    """Stock `IDMVehicle.mobil(candidate)` for a vehicle with no route."""
    new_preceding, new_following = neighbours(x, members, count, i, candidate)
    new_following_a = idm_acceleration(
        x, speed, cos_h, sin_h, target_speed, has_target, delta, new_following, new_preceding
    )
    new_following_pred_a = idm_acceleration(
        x, speed, cos_h, sin_h, target_speed, has_target, delta, new_following, i
    )
    if new_following_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED:
        return False
    old_preceding, old_following = neighbours(x, members, count, i, lane[i])
    self_pred_a = idm_acceleration(x, speed, cos_h, sin_h, target_speed, has_target, delta, i, new_preceding)
    self_a = idm_acceleration(x, speed, cos_h, sin_h, target_speed, has_target, delta, i, old_preceding)
    old_following_a = idm_acceleration(
        x, speed, cos_h, sin_h, target_speed, has_target, delta, old_following, i
    )
    old_following_pred_a = idm_acceleration(
        x, speed, cos_h, sin_h, target_speed, has_target, delta, old_following, old_preceding
    )
    jerk = (
        self_pred_a
        - self_a
        + POLITENESS * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
    )
    return not jerk < LANE_CHANGE_MIN_ACC_GAIN


@jit
def change_lane_policy(
    x: np.ndarray,
    y: np.ndarray,
    members: np.ndarray,
    speed: np.ndarray,
    cos_h: np.ndarray,
    sin_h: np.ndarray,
    target_speed: np.ndarray,
    has_target: np.ndarray,
    lane: np.ndarray,
    target_lane: np.ndarray,
    timer: np.ndarray,
    count: int,
    lanes: int,
    i: int,
    delta: float,
) -> None:
    """Stock `IDMVehicle.change_lane_policy`; `has_target` marks ControlledVehicles."""
    if lane[i] != target_lane[i]:
        # Abort when another vehicle is already changing into the same lane just ahead.
        for j in range(count):
            if j != i and lane[j] != target_lane[i] and has_target[j] and target_lane[j] == target_lane[i]:
                d = x[j] - x[i]
                d_star = desired_gap(speed, cos_h, sin_h, i, j)
                if 0 < d < d_star:
                    target_lane[i] = lane[i]
                    break
        return
    if not LANE_CHANGE_DELAY < timer[i]:
        return
    timer[i] = 0.0
    for side in (lane[i] - 1, lane[i] + 1):
        if side < 0 or side > lanes - 1:
            continue
        if not reachable(x[i], y[i], side):
            continue
        if abs(speed[i]) < 1:
            continue
        if mobil(x, members, speed, cos_h, sin_h, target_speed, has_target, lane, count, i, delta, side):
            target_lane[i] = side


@jit
def rectangle(x: float, y: float, heading: float, out: np.ndarray) -> None:
    """Stock `RoadObject.polygon()`: the 4 corners (and the first again), rotation @ corners + position."""
    c, s = math.cos(heading), math.sin(heading)
    for k in range(4):
        px = -HALF_LENGTH if k < 2 else HALF_LENGTH
        py = -WIDTH / 2 if k == 0 or k == 3 else WIDTH / 2
        out[k, 0] = _fma(-s, py, c * px) + x  # type: ignore[call-arg]
        out[k, 1] = _fma(c, py, s * px) + y  # type: ignore[call-arg]
    out[4, 0] = out[0, 0]
    out[4, 1] = out[0, 1]


@jit
def _project(polygon: np.ndarray, nx: float, ny: float) -> tuple[float, float]:
    low = high = polygon[0, 0] * nx + polygon[0, 1] * ny
    for k in range(1, polygon.shape[0]):
        p = polygon[k, 0] * nx + polygon[k, 1] * ny
        if p < low:
            low = p
        if p > high:
            high = p
    return low, high


@jit
def _interval_distance(min_a: float, max_a: float, min_b: float, max_b: float) -> float:
    return min_b - max_a if min_a < min_b else min_a - max_b


@jit
def polygons_intersecting(
    a: np.ndarray, b: np.ndarray, dax: float, day: float, dbx: float, dby: float
) -> tuple[bool, bool, float, float]:
    """Stock `utils.are_polygons_intersecting`: (intersecting, will intersect, translation x, y)."""
    intersecting = will_intersect = True
    min_distance = np.inf
    axis_x = axis_y = 0.0
    for which in range(2):
        polygon = a if which == 0 else b
        for k in range(4):
            nx = -polygon[k + 1, 1] + polygon[k, 1]
            ny = polygon[k + 1, 0] - polygon[k, 0]
            norm = math.sqrt(nx * nx + ny * ny)
            nx /= norm
            ny /= norm
            min_a, max_a = _project(a, nx, ny)
            min_b, max_b = _project(b, nx, ny)
            if _interval_distance(min_a, max_a, min_b, max_b) > 0:
                intersecting = False
            velocity_projection = nx * (dax - dbx) + ny * (day - dby)
            if velocity_projection < 0:
                min_a += velocity_projection
            else:
                max_a += velocity_projection
            distance = _interval_distance(min_a, max_a, min_b, max_b)
            if distance > 0:
                will_intersect = False
            if not intersecting and not will_intersect:
                break
            if abs(distance) < min_distance:
                min_distance = abs(distance)
                cx = (((a[0, 0] + a[1, 0]) + a[2, 0]) + a[3, 0]) / 4 - (
                    ((b[0, 0] + b[1, 0]) + b[2, 0]) + b[3, 0]
                ) / 4
                cy = (((a[0, 1] + a[1, 1]) + a[2, 1]) + a[3, 1]) / 4 - (
                    ((b[0, 1] + b[1, 1]) + b[2, 1]) + b[3, 1]
                ) / 4
                if cx * nx + cy * ny > 0:
                    axis_x, axis_y = nx, ny
                else:
                    axis_x, axis_y = -nx, -ny
    if will_intersect:
        return intersecting, True, min_distance * axis_x, min_distance * axis_y
    return intersecting, False, 0.0, 0.0


@jit
def _collide(
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    crashed: np.ndarray,
    impact: np.ndarray,
    has_impact: np.ndarray,
    i: int,
    j: int,
    dt: float,
    a: np.ndarray,
    b: np.ndarray,
) -> None:
    """Stock `RoadObject.handle_collisions(i, j)` between two vehicles, past its spherical pre-check."""
    rectangle(x[i], y[i], heading[i], a)
    rectangle(x[j], y[j], heading[j], b)
    intersecting, will_intersect, tx, ty = polygons_intersecting(
        a,
        b,
        speed[i] * math.cos(heading[i]) * dt,
        speed[i] * math.sin(heading[i]) * dt,
        speed[j] * math.cos(heading[j]) * dt,
        speed[j] * math.sin(heading[j]) * dt,
    )
    if will_intersect:
        impact[i, 0], impact[i, 1] = tx / 2, ty / 2
        impact[j, 0], impact[j, 1] = -tx / 2, -ty / 2
        has_impact[i] = has_impact[j] = True
    if intersecting:
        crashed[i] = crashed[j] = True


@jit
def _integrate(
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    steering: np.ndarray,
    acceleration: np.ndarray,
    crashed: np.ndarray,
    impact: np.ndarray,
    has_impact: np.ndarray,
    i: int,
    dt: float,
) -> None:
    """Stock `Vehicle.step` before its lane update: clip_actions, then the kinematic bicycle."""
    if crashed[i]:
        steering[i] = 0.0
        acceleration[i] = -1.0 * speed[i]
    if speed[i] > MAX_SPEED:
        limit = 1.0 * (MAX_SPEED - speed[i])
        if limit < acceleration[i]:
            acceleration[i] = limit
    elif speed[i] < MIN_SPEED:
        limit = 1.0 * (MIN_SPEED - speed[i])
        if limit > acceleration[i]:
            acceleration[i] = limit
    beta = math.atan(1 / 2 * math.tan(steering[i]))
    x[i] += speed[i] * math.cos(heading[i] + beta) * dt
    y[i] += speed[i] * math.sin(heading[i] + beta) * dt
    if has_impact[i]:
        x[i] += impact[i, 0]
        y[i] += impact[i, 1]
        crashed[i] = True
        has_impact[i] = False
    heading[i] += speed[i] * math.sin(beta) / HALF_LENGTH * dt
    speed[i] += acceleration[i] * dt


@jit
def place_vehicles(
    e: int,
    lanes_drawn: np.ndarray,
    uniforms: np.ndarray,
    lanes: int,
    spacing_factor: float,
    ego_spacing: float,
    traffic_spacing: float,
    meta_actions: bool,
    target_speeds: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    speed: np.ndarray,
    lane: np.ndarray,
    target_lane: np.ndarray,
    target_speed: np.ndarray,
    has_target: np.ndarray,
    speed_index: np.ndarray,
    timer: np.ndarray,
    delta: np.ndarray,
) -> None:
    """HighwayEnv._create_vehicles for env e from its draws: per vehicle the lane (`lanes_drawn`) and the
    uniforms of Vehicle.create_random (speed, gap) and IDMVehicle.randomize_behavior (delta); the ego draws
    only its gap (uniforms[0, 1]). `spacing_factor` is stock's np.exp(-5 / 40 * lanes)."""
    furthest = 0.0
    for i in range(lanes_drawn.size):
        k = lanes_drawn[i]
        if i == 0:
            v = 25.0  # the ego's spawn speed
        else:
            v = 0.7 * SPEED_LIMIT + (0.8 * SPEED_LIMIT - 0.7 * SPEED_LIMIT) * uniforms[i, 0]
        spacing = ego_spacing if i == 0 else traffic_spacing
        offset = spacing * (12 + 1.0 * v) * spacing_factor
        x0 = 3 * offset if i == 0 else furthest
        x0 += offset * (0.9 + (1.1 - 0.9) * uniforms[i, 1])
        # lane.position(x0, 0) = start + x0 * (1, 0) + 0 * (-0, 1)
        px = 0.0 + x0 * 1.0 + 0 * -0.0
        py = k * LANE_WIDTH + x0 * 0.0 + 0 * 1.0
        furthest = px if i == 0 or px > furthest else furthest
        x[e, i], y[e, i], speed[e, i] = px, py, v
        lane[e, i] = target_lane[e, i] = closest_lane(px, py, 0.0, lanes)
        if i == 0:
            if meta_actions:  # MDPVehicle: the set-point nearest the spawn speed
                index = speed_to_index(v, target_speeds)
                speed_index[e] = index
                target_speed[e, 0] = target_speeds[index]
                has_target[e, 0] = True
        else:  # IDMVehicle.__init__, then randomize_behavior
            target_speed[e, i] = v
            has_target[e, i] = True
            timer[e, i] = ((px + py) * np.pi) % LANE_CHANGE_DELAY
            delta[e, i] = 3.5 + (4.5 - 3.5) * uniforms[i, 2]


@jit
def simulate(
    active: np.ndarray,
    meta_actions: np.ndarray,
    commands: np.ndarray,
    continuous: bool,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    lane: np.ndarray,
    target_lane: np.ndarray,
    target_speed: np.ndarray,
    has_target: np.ndarray,
    speed_index: np.ndarray,
    timer: np.ndarray,
    delta: np.ndarray,
    steering: np.ndarray,
    acceleration: np.ndarray,
    crashed: np.ndarray,
    impact: np.ndarray,
    has_impact: np.ndarray,
    count: np.ndarray,
    lanes: int,
    target_speeds: np.ndarray,
    frames: int,
    dt: float,
    traffic_collides: bool,
    trace: np.ndarray,
) -> None:
    """One policy step of every active env: `frames` simulation frames, the ego's action on the first.

    Arrays are (envs, vehicles), the ego at index 0 and traffic after it in road order; `count[e]` vehicles
    exist in env e. `meta_actions` (envs,) are meta-actions, `commands` (envs, 2) continuous
    (acceleration, steering) already mapped to m/s^2 and rad. `traffic_collides` is False on highway-fast,
    where only the ego checks collisions. When `trace` (envs, frames, vehicles, 6) has frames, each frame's
    x, y, heading, speed, lane and crashed flag land in it once the frame's collisions are checked."""
    a = np.empty((5, 2))
    b = np.empty((5, 2))
    members = np.empty((lanes, x.shape[1]), dtype=np.bool_)
    cos_h, sin_h = np.empty(x.shape[1]), np.empty(x.shape[1])
    for e in range(active.shape[0]):
        if not active[e]:
            continue
        n = count[e]
        xe, ye, he, ve = x[e], y[e], heading[e], speed[e]
        lane_e, target_lane_e, target_speed_e, has_target_e = (
            lane[e],
            target_lane[e],
            target_speed[e],
            has_target[e],
        )
        timer_e, delta_e, steering_e, acceleration_e = timer[e], delta[e], steering[e], acceleration[e]
        crashed_e, impact_e, has_impact_e = crashed[e], impact[e], has_impact[e]
        for frame in range(frames):
            # The ego's action (ActionType.act), first frame only.
            if frame == 0:
                if continuous:
                    acceleration_e[0] = commands[e, 0]
                    steering_e[0] = commands[e, 1]
                else:
                    action = meta_actions[e]
                    if action == FASTER or action == SLOWER:
                        index = speed_to_index(ve[0], target_speeds) + (1 if action == FASTER else -1)
                        index = int(clip(index, 0, target_speeds.size - 1))
                        speed_index[e] = index
                        target_speed_e[0] = target_speeds[index]
                    elif action == LANE_LEFT or action == LANE_RIGHT:
                        side = target_lane_e[0] + (1 if action == LANE_RIGHT else -1)
                        side = int(clip(side, 0, lanes - 1))
                        if reachable(xe[0], ye[0], side):
                            target_lane_e[0] = side
            # Road.act: the ego's low-level control, then traffic in road order. Nobody moves while acting,
            # so lane membership holds for the whole phase.
            if not continuous:
                steering_e[0] = clip(
                    steering_control(xe[0], ye[0], he[0], ve[0], target_lane_e[0]),
                    -MAX_STEERING_ANGLE,
                    MAX_STEERING_ANGLE,
                )
                acceleration_e[0] = KP_A * (target_speed_e[0] - ve[0])
            lane_members(xe, ye, n, lanes, members)
            for i in range(n):
                cos_h[i], sin_h[i] = math.cos(he[i]), math.sin(he[i])
            for i in range(1, n):
                if crashed_e[i]:
                    continue
                change_lane_policy(
                    xe, ye, members, ve, cos_h, sin_h, target_speed_e, has_target_e, lane_e, target_lane_e, timer_e,
                    n, lanes, i, delta_e[i],
                )  # fmt: skip
                steer = steering_control(xe[i], ye[i], he[i], ve[i], target_lane_e[i])
                steering_e[i] = clip(steer, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
                front, _ = neighbours(xe, members, n, i, lane_e[i])
                acc = idm_acceleration(
                    xe, ve, cos_h, sin_h, target_speed_e, has_target_e, delta_e[i], i, front
                )
                if lane_e[i] != target_lane_e[i]:
                    front, _ = neighbours(xe, members, n, i, target_lane_e[i])
                    target_acc = idm_acceleration(
                        xe, ve, cos_h, sin_h, target_speed_e, has_target_e, delta_e[i], i, front
                    )
                    if target_acc < acc:
                        acc = target_acc
                acceleration_e[i] = clip(acc, -ACC_MAX, ACC_MAX)
            # Road.step: every vehicle moves and finds its lane, then collisions in pair order.
            for i in range(n):
                if i > 0:
                    timer_e[i] += dt
                _integrate(
                    xe, ye, he, ve, steering_e, acceleration_e, crashed_e, impact_e, has_impact_e, i, dt
                )
                lane_e[i] = closest_lane(xe[i], ye[i], he[i], lanes)
            for i in range(n if traffic_collides else 1):
                reach = (DIAGONAL + DIAGONAL) / 2 + ve[i] * dt
                for j in range(i + 1, n):
                    # Stock's spherical pre-check; |dx| beyond it by 1 m is surely beyond, without the root.
                    dx, dy = xe[j] - xe[i], ye[j] - ye[i]
                    if abs(dx) > reach + 1.0 or math.sqrt(dx * dx + dy * dy) > reach:
                        continue
                    _collide(xe, ye, he, ve, crashed_e, impact_e, has_impact_e, i, j, dt, a, b)
            if trace.shape[1]:
                for i in range(n):
                    trace[e, frame, i, 0], trace[e, frame, i, 1] = xe[i], ye[i]
                    trace[e, frame, i, 2], trace[e, frame, i, 3] = he[i], ve[i]
                    trace[e, frame, i, 4], trace[e, frame, i, 5] = lane_e[i], crashed_e[i]
