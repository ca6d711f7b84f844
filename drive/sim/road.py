"""`FastRoad`: highway-env's Road with per-frame caches and pruned searches, exact to the bit.

Within one simulation frame no vehicle moves between `Road.act` and `Road.step`, nor between `Road.step`
and the observation, so a lane coordinate, a lane's member list or a neighbour search computed once holds
for the whole frame. The caches are cleared whenever vehicles may have moved (each `act` and `step`), and
the cached values come from the stock functions themselves.

Pruning: a vectorised approximation, computed for all vehicles at once, discards only candidates that it
puts further than a safety margin from deciding anything; the stock arithmetic then decides among the
rest, in stock order. Collision checks keep the pairs within stock's own spherical pre-check plus 1 m,
less those that a separating axis keeps more than 1e-6 m apart (`surely_apart`); lane membership keeps the
vehicles within 1e-6 m of a straight lane's bounds; the closest-lane search keeps the lanes within 1e-6
of the approximate minimum. The approximations are elementwise products and
sums, off from numpy's fused dot products by about 1e-12 m, so the margins cannot discard a candidate
that stock would pick.
"""

from __future__ import annotations

import bisect
import math
from typing import Any

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.objects import Landmark, RoadObject

from drive.sim.vehicles import FAST_TYPES

# Added to stock's pre-check radius before a pair is discarded, so rounding can never discard a pair stock
# would examine.
_PRUNE_MARGIN_M = 1.0
# How far the vectorised approximations may be from stock's values before a candidate is discarded.
_APPROX_MARGIN = 1e-6


def _stock_collisions(cls: Any) -> bool:
    return (
        cls.handle_collisions is RoadObject.handle_collisions
        and cls._is_colliding is RoadObject._is_colliding
    )


def surely_apart(a: Any, b: Any, dt: float) -> bool:
    """True when stock's separating-axis test is sure to find rectangles `a` and `b` apart after `dt` of their
    velocities, so that its collision handling of the pair does nothing.

    Stock (`utils.are_polygons_intersecting`) projects both rectangles on the four edge normals and stretches
    a's interval by the relative displacement. A normal with a gap between the stretched intervals has one
    between the unstretched too: the pair neither intersects nor will. The same projections are computed
    here in plain floats, relative to a's centre, and a gap counts only above _APPROX_MARGIN.
    """
    ca, sa, cb, sb = math.cos(a.heading), math.sin(a.heading), math.cos(b.heading), math.sin(b.heading)
    (ax, ay), (bx, by) = a.position.tolist(), b.position.tolist()
    dx, dy = bx - ax, by - ay
    vx, vy = (a.speed * ca - b.speed * cb) * dt, (a.speed * sa - b.speed * sb) * dt
    la, wa, lb, wb = a.LENGTH / 2, a.WIDTH / 2, b.LENGTH / 2, b.WIDTH / 2
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        radius_a = la * abs(ca * nx + sa * ny) + wa * abs(ca * ny - sa * nx)
        radius_b = lb * abs(cb * nx + sb * ny) + wb * abs(cb * ny - sb * nx)
        centre_b = dx * nx + dy * ny
        stretch = vx * nx + vy * ny
        high_a = radius_a + max(stretch, 0.0)
        low_a = -radius_a + min(stretch, 0.0)
        if centre_b - radius_b - high_a > _APPROX_MARGIN or low_a - centre_b - radius_b > _APPROX_MARGIN:
            return True
    return False


class FastRoad(Road):
    def _coordinates(self, lane: Any, obj: Any) -> tuple[float, float]:
        key = (id(lane), id(obj))
        try:
            return self._frame_coordinates[key]
        except KeyError:
            found = self._frame_coordinates[key] = lane.local_coordinates(obj.position)
            return found

    def _forget(self) -> None:
        """Start a new frame's caches (the env's reset calls this first, when it installs the road)."""
        self._frame_coordinates: dict[tuple[int, int], tuple[float, float]] = {}
        self._frame_neighbours: dict[Any, tuple[Any, Any]] = {}
        self._frame_members: dict[int, list[tuple[Any, float]]] = {}
        self._frame_sorted_members: dict[int, tuple[list[float], list[Any]]] = {}
        self._frame_objects: tuple[list[Any], np.ndarray] | None = None
        self._frame_near: np.ndarray | None = None

    def _road_objects(self) -> tuple[list[Any], np.ndarray]:
        """`self.vehicles + self.objects` and their positions (n x 2), once per frame."""
        if self._frame_objects is None:
            objects = self.vehicles + self.objects
            self._frame_objects = (
                objects,
                np.array([o.position for o in objects], dtype=float).reshape(-1, 2),
            )
        return self._frame_objects

    def _lane_table(self) -> tuple[list[Any], list[Any], list[int], np.ndarray, dict[int, int]]:
        """The network's lanes and indexes in stock's search order, the straight lanes' geometry, and each
        straight lane's row in it.

        Built once per road network (it outlives the per-frame caches of `_forget`)."""
        table = getattr(self, "_lanes_in_order", None)
        if table is None or table[0] is not self.network:
            indexes, lanes = [], []
            for _from, to_dict in self.network.graph.items():
                for _to, lanes_ in to_dict.items():
                    for _id, lane in enumerate(lanes_):
                        indexes.append((_from, _to, _id))
                        lanes.append(lane)
            straight = [i for i, lane in enumerate(lanes) if type(lane) is StraightLane]
            geometry = np.array(
                [
                    [
                        *lanes[i].start,
                        *lanes[i].direction,
                        *lanes[i].direction_lateral,
                        lanes[i].length,
                        lanes[i].heading,
                        lanes[i].width,
                        lanes[i].VEHICLE_LENGTH,
                    ]
                    for i in straight
                ],
                dtype=float,
            ).reshape(-1, 10)
            column = {id(lanes[i]): k for k, i in enumerate(straight)}  # lane -> its row in `geometry`
            table = self._lanes_in_order = (self.network, indexes, lanes, straight, geometry, column)
        return table[1:]

    def _near_straight_lanes(self) -> np.ndarray:
        """(objects x straight lanes): True where stock's on_lane with margin 1 may hold, widened by the
        approximation margin; once per frame for all lanes."""
        if self._frame_near is None:
            geometry = self._lane_table()[3]
            positions = self._road_objects()[1]
            delta = positions[:, None, :] - geometry[None, :, 0:2]
            s = delta[..., 0] * geometry[:, 2] + delta[..., 1] * geometry[:, 3]
            r = delta[..., 0] * geometry[:, 4] + delta[..., 1] * geometry[:, 5]
            length, width, vehicle_length = geometry[:, 6], geometry[:, 8], geometry[:, 9]
            self._frame_near = (
                (np.abs(r) <= width / 2 + 1 + _APPROX_MARGIN)
                & (s >= -vehicle_length - _APPROX_MARGIN)
                & (s < length + vehicle_length + _APPROX_MARGIN)
            )
        return self._frame_near

    def _update_lanes(self, vehicles: list[Any]) -> None:
        """Stock `on_state_update` (closest lane by position and heading) for many vehicles at once."""
        indexes, lanes, straight, geometry, _ = self._lane_table()
        positions = np.array([v.position for v in vehicles], dtype=float)
        headings = np.array([v.heading for v in vehicles], dtype=float)
        approx = np.full((len(vehicles), len(lanes)), -np.inf)  # -inf: always computed exactly
        if straight:
            delta = positions[:, None, :] - geometry[None, :, 0:2]
            s = delta[..., 0] * geometry[:, 2] + delta[..., 1] * geometry[:, 3]
            r = delta[..., 0] * geometry[:, 4] + delta[..., 1] * geometry[:, 5]
            angle = np.abs(wrap_to_pi(headings[:, None] - geometry[:, 7]))
            length = geometry[:, 6]
            approx[:, straight] = np.abs(r) + np.maximum(s - length, 0) + np.maximum(-s, 0) + angle
        finite = np.isfinite(approx)
        if finite.all():  # every lane straight, every vehicle somewhere: the common case, in fewer steps
            survives = approx <= approx.min(axis=1, keepdims=True) + _APPROX_MARGIN
            decided = survives.sum(axis=1) == 1
        else:
            bound = np.where(finite, approx, np.inf).min(axis=1, keepdims=True) + _APPROX_MARGIN
            survives = ~finite | (approx <= bound)
            decided = (survives.sum(axis=1) == 1) & finite[np.arange(len(vehicles)), survives.argmax(axis=1)]
        first_survivor = survives.argmax(axis=1).tolist()
        for k, (vehicle, best, decided_k) in enumerate(
            zip(vehicles, first_survivor, decided.tolist(), strict=True)
        ):
            if not decided_k:  # stock's distances and first minimum, on the survivors in stock order
                survivors = np.flatnonzero(survives[k])
                distances = [
                    lanes[i].distance_with_heading(vehicle.position, vehicle.heading) for i in survivors
                ]
                best = int(survivors[int(np.argmin(distances))])
            vehicle.lane_index = indexes[best]
            vehicle.lane = lanes[best]  # stock: network.get_lane(lane_index), the same object

    def act(self) -> None:
        self._forget()
        super().act()
        self._forget()  # acting may have created vehicles or changed lanes; be safe for the frame's step

    def step(self, dt: float) -> None:
        vehicles = self.vehicles
        if not all(_stock_collisions(type(v)) for v in vehicles):
            super().step(dt)
            self._forget()
            return
        if not self.record_history and vehicles and all(type(v) in FAST_TYPES for v in vehicles):
            # Stepping a vehicle reads only its own state, so the lane updates can wait for the last one.
            for vehicle in vehicles:
                vehicle.integrate(dt)
            self._update_lanes(vehicles)
        else:
            for vehicle in vehicles:
                vehicle.step(dt)
        if vehicles:
            positions = np.array([v.position for v in vehicles], dtype=float)
            diagonals = np.array([v.diagonal for v in vehicles], dtype=float)
            speeds = np.abs(np.array([v.speed for v in vehicles], dtype=float))
            distance = np.sqrt(((positions[:, None, :] - positions[None, :, :]) ** 2).sum(axis=-1))
            reach = (diagonals[:, None] + diagonals[None, :]) / 2 + speeds[:, None] * dt + _PRUNE_MARGIN_M
            candidates = np.triu(distance <= reach, k=1)
            if not self.objects:  # the pairs in row-major order are stock's order
                rows, columns = np.nonzero(candidates)
                for i, j in zip(rows.tolist(), columns.tolist(), strict=True):
                    if not surely_apart(vehicles[i], vehicles[j], dt):
                        vehicles[i].handle_collisions(vehicles[j], dt)
            else:
                for i, vehicle in enumerate(vehicles):
                    for j in np.flatnonzero(candidates[i]):
                        if not surely_apart(vehicle, vehicles[j], dt):
                            vehicle.handle_collisions(vehicles[j], dt)
                    for other in self.objects:
                        vehicle.handle_collisions(other, dt)
        self._forget()

    def _lane_members(self, lane: Any) -> list[tuple[Any, float]]:
        """(object, longitudinal coordinate) of every road object on `lane` (1 m margin), in road order."""
        cache = self._frame_members
        found = cache.get(id(lane))
        if found is None:
            found = []
            objects = self._road_objects()[0]
            candidates = range(len(objects))
            if type(lane) is StraightLane and len(objects):
                column = self._lane_table()[4].get(id(lane))
                if column is not None:
                    candidates = np.flatnonzero(self._near_straight_lanes()[:, column]).tolist()
            for k in candidates:
                v = objects[k]
                if isinstance(v, Landmark):
                    continue
                s_v, lat_v = self._coordinates(lane, v)
                if lane.on_lane(v.position, s_v, lat_v, margin=1):
                    found.append((v, s_v))
            cache[id(lane)] = found
        return found

    def _sorted_members(self, lane: Any) -> tuple[list[float], list[Any]]:
        """The lane's members sorted by (longitudinal coordinate, road order), NaN coordinates left out."""
        found = self._frame_sorted_members.get(id(lane))
        if found is None:
            ranked = sorted(
                ((s_v, n, v) for n, (v, s_v) in enumerate(self._lane_members(lane)) if s_v == s_v),
                key=lambda entry: (entry[0], entry[1]),
            )
            found = self._frame_sorted_members[id(lane)] = ([e[0] for e in ranked], [e[2] for e in ranked])
        return found

    def _sorted_neighbours(self, lane: Any, vehicle: Any, s: float) -> tuple[Any, Any]:
        """Stock's one-lane search by bisection: the leader is the smallest coordinate >= s (ties: the last
        in road order), the follower the largest < s (ties: the first), the vehicle itself skipped."""
        keys, members = self._sorted_members(lane)
        split = bisect.bisect_left(keys, s)
        v_front = v_rear = None
        i = split
        while i < len(keys) and v_front is None:
            end = i
            while end + 1 < len(keys) and keys[end + 1] == keys[i]:
                end += 1
            for k in range(end, i - 1, -1):
                if members[k] is not vehicle:
                    v_front = members[k]
                    break
            i = end + 1
        i = split - 1
        while i >= 0 and v_rear is None:
            start = i
            while start - 1 >= 0 and keys[start - 1] == keys[i]:
                start -= 1
            for k in range(start, i + 1):
                if members[k] is not vehicle:
                    v_rear = members[k]
                    break
            i = start - 1
        return v_front, v_rear

    def close_objects_to(
        self,
        vehicle: Any,
        distance: float,
        count: int | None = None,
        see_behind: bool = True,
        sort: bool = True,
        vehicles_only: bool = False,
    ) -> object:
        # Stock: vehicle.lane_distance_to(o) = lane.local_coordinates(o)[0] - lane.local_coordinates(vehicle)[0].
        lane = vehicle.lane

        def lane_distance(o: Any) -> float:
            if not o:
                return np.nan
            return self._coordinates(lane, o)[0] - self._coordinates(lane, vehicle)[0]

        vehicles = [
            v
            for v in self.vehicles
            if np.linalg.norm(v.position - vehicle.position) < distance
            and v is not vehicle
            and (see_behind or -2 * vehicle.LENGTH < lane_distance(v))
        ]
        obstacles = [
            o
            for o in self.objects
            if np.linalg.norm(o.position - vehicle.position) < distance
            and -2 * vehicle.LENGTH < lane_distance(o)
        ]
        objects_ = vehicles if vehicles_only else vehicles + obstacles
        if sort:
            objects_ = sorted(objects_, key=lambda o: abs(lane_distance(o)))
        if count:
            objects_ = objects_[:count]
        return objects_

    def neighbour_vehicles(self, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        cache = self._frame_neighbours
        key = (id(vehicle), lane_index, self.neighbour_vehicles_connected_lanes)
        found = cache.get(key)
        if found is None:
            found = cache[key] = self._search_neighbours(vehicle, lane_index)
        return found

    def _search_neighbours(self, vehicle: Any, lane_index: Any) -> tuple[Any, Any]:
        """Stock `Road.neighbour_vehicles`, with lane coordinates from the frame's cache."""
        lane = self.network.get_lane(lane_index)
        s = self._coordinates(lane, vehicle)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        lanes_offsets: list[tuple[Any, float]] = [(lane, 0)]
        if self.neighbour_vehicles_connected_lanes:
            _from, _to, _id = lane_index
            for next_lanes in self.network.graph.get(_to, {}).values():
                if _id < len(next_lanes):
                    lanes_offsets.append((next_lanes[_id], lane.length))
                elif next_lanes:
                    lanes_offsets.append((next_lanes[0], lane.length))
            for to_dict in self.network.graph.values():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    if _id < len(prev_lanes):
                        prev_lane = prev_lanes[_id]
                    elif prev_lanes:
                        prev_lane = prev_lanes[0]
                    else:
                        continue
                    lanes_offsets.append((prev_lane, -prev_lane.length))
        if len(lanes_offsets) == 1 and s == s:
            return self._sorted_neighbours(lane, vehicle, s)
        if len(lanes_offsets) == 1:
            # One lane: the same candidates, in the same order, as stock's loop below would visit.
            for v, s_v in self._lane_members(lane):
                if v is vehicle:
                    continue
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front = s_v
                    v_front = v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear = s_v
                    v_rear = v
            return v_front, v_rear
        for v in self.vehicles + self.objects:
            if v is vehicle or isinstance(v, Landmark):
                continue
            for search_lane, offset in lanes_offsets:
                s_v, lat_v = self._coordinates(search_lane, v)
                if not search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front = s_v
                    v_front = v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear = s_v
                    v_rear = v
                break
        return v_front, v_rear
