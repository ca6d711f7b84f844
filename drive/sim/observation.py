"""`FastKinematicObservation`: highway-env's kinematics observation assembled with numpy instead of pandas.

The values are the stock ones: each vehicle's `to_dict` (relative to the ego, whose own dict is computed
once instead of once per neighbour), the same linear map `y0 + (v - x0) * (y1 - y0) / (x1 - x0)` and clip
applied elementwise in float64, zero rows to fill, then the cast to the observation's dtype.
"""

from __future__ import annotations

import numpy as np
from highway_env.envs.common.observation import KinematicObservation
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.kinematics import Vehicle

_RELATIVE = ("x", "y", "vx", "vy")


class FastKinematicObservation(KinematicObservation):
    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape)
        ego = self.observer_vehicle
        ego_dict = ego.to_dict()
        rows = [ego_dict]
        close_vehicles = self.env.road.close_objects_to(
            ego,
            self.env.PERCEPTION_DISTANCE,
            count=self.vehicles_count - 1,
            see_behind=self.see_behind,
            sort=self.order == "sorted",
            vehicles_only=not self.include_obstacles,
        )
        if close_vehicles:
            relative = not self.absolute
            for v in close_vehicles[-self.vehicles_count + 1 :]:
                d = v.to_dict(None, observe_intentions=self.observe_intentions)
                if relative:  # stock: to_dict(origin) subtracts the origin's own to_dict values
                    for key in _RELATIVE:
                        d[key] -= ego_dict[key]
                rows.append(d)
        # Obstacles' dicts lack the lane-offset keys; pandas fills those cells with NaN, and so does this.
        table = np.array([[row.get(f, np.nan) for f in self.features] for row in rows], dtype=np.float64)
        if self.normalize:
            table = self._normalize(table)
        if len(table) < self.vehicles_count:
            table = np.concatenate([table, np.zeros((self.vehicles_count - len(table), len(self.features)))])
        if self.order == "shuffled":
            self.env.np_random.shuffle(table[1:])
        return table.astype(self.space().dtype)

    def _normalize(self, table: np.ndarray) -> np.ndarray:
        if not self.features_range:  # type: ignore[has-type]  # set by highway-env
            side_lanes = self.env.road.network.all_side_lanes(self.observer_vehicle.lane_index)
            self.features_range = {
                "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
                "y": [
                    -AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                    AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                ],
                "vx": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
                "vy": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
            }
        for feature, f_range in self.features_range.items():
            if feature in self.features:
                j = self.features.index(feature)
                column = -1 + (table[:, j] - f_range[0]) * (1 - -1) / (f_range[1] - f_range[0])
                table[:, j] = np.clip(column, -1, 1) if self.clip else column
        return table
