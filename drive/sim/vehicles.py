"""Fast vehicles: highway-env's IDM, MDP and kinematic vehicles with the same arithmetic and less overhead.

Each method below is the stock highway-env 1.12 method, operation for operation, except for changes
that cannot alter a bit:
- `np.clip` on one float is numpy's own max-then-min comparison written out (`clip_like_numpy`); no
  arithmetic happens in a clip, only ufunc dispatch, which costs more than the rest of the line.
- The bicycle-model step updates the two position components as scalars: the same products and sums,
  in the same order, as stock's two-element array expressions.
- Values recomputed from unchanged inputs are reused: `direction` and `velocity` per heading and speed,
  the square root of a constant, lane coordinates from the road's per-frame cache when the road is a
  `FastRoad`. The lane update that ends a step can be left to the road, which finds every vehicle's
  closest lane at once.
Transcendental functions and dot products stay numpy calls: `math` or hand-written sums round
differently (numpy's two-element dot is a fused multiply-add here).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

_FLOATS = (float, np.float64)


def clip_like_numpy(x: Any, low: float, high: float) -> Any:
    """`np.clip(x, low, high)` for one float: numpy's max(x, low) then min(., high), NaN passing through."""
    if type(x) not in _FLOATS:
        return np.clip(x, low, high)
    if not (x != x or x > low):
        x = low
    if not (x != x or x < high):
        x = high
    return np.float64(x)


def _coordinates(vehicle: Vehicle, lane: Any) -> tuple[float, float]:
    frame_cached = getattr(vehicle.road, "_coordinates", None)  # a FastRoad's per-frame cache
    if frame_cached is None:
        return lane.local_coordinates(vehicle.position)
    return frame_cached(lane, vehicle)


def integrate(vehicle: Vehicle, dt: float) -> None:
    """Stock `Vehicle.step` up to, not including, its closing `on_state_update`."""
    vehicle.clip_actions()
    delta_f = vehicle.action["steering"]
    beta = np.arctan(1 / 2 * np.tan(delta_f))
    speed = vehicle.speed
    # Stock: position += (speed * [cos, sin]) * dt, elementwise.
    position = vehicle.position
    position[0] += speed * np.cos(vehicle.heading + beta) * dt
    position[1] += speed * np.sin(vehicle.heading + beta) * dt
    if vehicle.impact is not None:
        vehicle.position += vehicle.impact
        vehicle.crashed = True
        vehicle.impact = None
    vehicle.heading += speed * np.sin(beta) / (vehicle.LENGTH / 2) * dt
    vehicle.speed += vehicle.action["acceleration"] * dt


def _not_zero(x: Any) -> Any:
    """`utils.not_zero(x)`, without the call."""
    return x if abs(x) > 1e-2 else (1e-2 if x >= 0 else -1e-2)


@functools.cache
def _np_sqrt(x: float) -> np.float64:
    return np.sqrt(x)


class FastVehicle(Vehicle):
    """The continuous-action ego.

    `direction` and `velocity` are computed once per heading (and speed) and handed out read-only: stock
    builds a fresh array on every access, and highway-env never writes into them.
    """

    @property
    def direction(self) -> np.ndarray:
        heading = self.heading
        cached = self.__dict__.get("_direction_cache")
        if cached is None or cached[0] is not heading:
            direction = np.array([np.cos(heading), np.sin(heading)])
            direction.flags.writeable = False
            cached = self.__dict__["_direction_cache"] = (heading, direction)
        return cached[1]

    @property
    def velocity(self) -> np.ndarray:
        speed, heading = self.speed, self.heading
        cached = self.__dict__.get("_velocity_cache")
        if cached is None or cached[0] is not speed or cached[1] is not heading:
            velocity = speed * self.direction
            velocity.flags.writeable = False
            cached = self.__dict__["_velocity_cache"] = (speed, heading, velocity)
        return cached[2]

    def integrate(self, dt: float) -> None:
        integrate(self, dt)

    def step(self, dt: float) -> None:
        integrate(self, dt)
        self.on_state_update()

    def lane_distance_to(self, other: Any, lane: Any = None) -> float:
        if not other:
            return np.nan
        if not lane:
            lane = self.lane
        return _coordinates(other, lane)[0] - _coordinates(self, lane)[0]


class _FastControlledVehicle(FastVehicle, ControlledVehicle):
    """ControlledVehicle's lane following with the frame's cached lane coordinates and written-out clips."""

    def follow_road(self) -> None:
        lane = self.road.network.get_lane(self.target_lane_index)  # type: ignore[has-type]  # set by highway-env
        if type(lane).after_end is AbstractLane.after_end:
            after_end = lane.after_end(self.position, *_coordinates(self, lane))
        else:
            after_end = lane.after_end(self.position)
        if after_end:
            self.target_lane_index = self.road.network.next_lane(
                self.target_lane_index,  # type: ignore[has-type]  # set by highway-env
                route=self.route,
                position=self.position,
                np_random=self.road.np_random,
            )

    def steering_control(self, target_lane_index: Any) -> float:
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = _coordinates(self, target_lane)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(clip_like_numpy(lateral_speed_command / _not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + clip_like_numpy(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(
            clip_like_numpy(self.LENGTH / 2 / _not_zero(self.speed) * heading_rate_command, -1, 1)
        )
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        steering_angle = clip_like_numpy(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        return float(steering_angle)


class FastMDPVehicle(_FastControlledVehicle, MDPVehicle):
    """The discrete-action (meta-action) ego."""


class FastIDMVehicle(_FastControlledVehicle, IDMVehicle):
    """highway-env's traffic: IDM car following and MOBIL lane changes."""

    def integrate(self, dt: float) -> None:
        self.timer += dt  # stock IDMVehicle.step, before Vehicle.step
        integrate(self, dt)

    def step(self, dt: float) -> None:
        self.integrate(dt)
        self.on_state_update()

    def act(self, action: Any = None) -> None:
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = self.steering_control(self.target_lane_index)
        action["steering"] = clip_like_numpy(
            action["steering"], -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE
        )
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(
            ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
        )
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(
                ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
            )
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = clip_like_numpy(action["acceleration"], -self.ACC_MAX, self.ACC_MAX)
        Vehicle.act(self, action)

    def acceleration(self, ego_vehicle: Any, front_vehicle: Any = None, rear_vehicle: Any = None) -> float:
        if not ego_vehicle or (type(ego_vehicle) not in FAST_TYPES and not isinstance(ego_vehicle, Vehicle)):
            return 0
        # Stock, with `not_zero` and `lane_distance_to` written out.
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        lane = ego_vehicle.lane
        if lane and lane.speed_limit is not None:
            ego_target_speed = clip_like_numpy(ego_target_speed, 0, lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(_not_zero(ego_target_speed)), self.DELTA)
        )
        if front_vehicle:
            if type(ego_vehicle) in FAST_TYPES and lane:
                d = _coordinates(front_vehicle, lane)[0] - _coordinates(ego_vehicle, lane)[0]
            else:
                d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / _not_zero(d), 2
            )
        return acceleration

    def desired_gap(self, ego_vehicle: Any, front_vehicle: Any = None, projected: bool = True) -> float:
        d0 = self.DISTANCE_WANTED
        tau = self.TIME_WANTED
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        dv = (
            np.dot(ego_vehicle.velocity - front_vehicle.velocity, ego_vehicle.direction)
            if projected
            else ego_vehicle.speed - front_vehicle.speed
        )
        return d0 + ego_vehicle.speed * tau + ego_vehicle.speed * dv / (2 * _np_sqrt(ab))


# Exact stock class -> its fast counterpart. Subclasses of these keep their own (unknown) code.
FAST_VEHICLE_CLASSES: dict[type, type] = {
    Vehicle: FastVehicle,
    MDPVehicle: FastMDPVehicle,
    IDMVehicle: FastIDMVehicle,
}
# The fast classes: known to be vehicles, and to leave their lane update to FastRoad when it asks.
FAST_TYPES = frozenset(FAST_VEHICLE_CLASSES.values())
