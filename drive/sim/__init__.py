"""drive's exact fast simulation core: drop-in subclasses of highway-env's road and observation code.

`fast_env_class(base)` returns a subclass of a highway-env environment class that swaps in `FastRoad`,
the fast vehicles and `FastKinematicObservation` after each reset. They compute the very same floating-point operations as
stock highway-env 1.12, in the same order, and skip only repeated work: lane coordinates are computed
once per object and lane per simulation frame, neighbour searches once per vehicle and lane per frame,
and the kinematics observation is assembled with numpy instead of pandas. Trajectories stay bitwise
identical (tests/test_sim.py compares full episodes of every scenario).

`drive.sim.batch` is the second core: the straight-road scenarios as arrays, many envs in lockstep,
compiled with numba (`--sim batch`), with the same bits again (tests/test_batch.py).
"""

from __future__ import annotations

import functools
from typing import Any

# The cores import highway-env, which takes seconds: they load on first use, so that importing the frame
# source (drive.sim.frames) or `drive --help` does not pay for them.


def __getattr__(name: str) -> Any:
    if name == "FastKinematicObservation":
        from drive.sim.observation import FastKinematicObservation

        return FastKinematicObservation
    if name == "FastRoad":
        from drive.sim.road import FastRoad

        return FastRoad
    raise AttributeError(f"module 'drive.sim' has no attribute {name!r}")


@functools.cache
def fast_env_class(base: type) -> type:
    """`base` with the fast core installed at every reset."""
    from highway_env.envs.common.observation import KinematicObservation
    from highway_env.road.road import Road

    from drive.sim.observation import FastKinematicObservation
    from drive.sim.road import FastRoad
    from drive.sim.vehicles import FAST_VEHICLE_CLASSES

    class FastEnv(base):  # type: ignore[misc, valid-type]
        def _reset(self) -> None:
            super()._reset()
            if type(self.road) is Road:
                self.road.__class__ = FastRoad
                self.road._forget()
            for vehicle in self.road.vehicles:
                vehicle.__class__ = FAST_VEHICLE_CLASSES.get(type(vehicle), type(vehicle))

        def define_spaces(self) -> None:
            super().define_spaces()
            if type(self.observation_type) is KinematicObservation:
                self.observation_type.__class__ = FastKinematicObservation

    FastEnv.__name__ = FastEnv.__qualname__ = f"Fast{base.__name__}"
    return FastEnv


__all__ = ["FastKinematicObservation", "FastRoad", "fast_env_class"]
