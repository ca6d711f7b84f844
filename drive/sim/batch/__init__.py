"""drive's batched simulation core: many straight-road highway episodes as arrays, compiled with numba.

`BatchCore` (core.py) holds the state and spawns episodes; `dynamics` and `observe` are the compiled
kernels; `vector` offers it as a gymnasium `VectorEnv` and an SB3 `VecEnv`.
"""
