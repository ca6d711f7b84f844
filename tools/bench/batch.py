"""Speed of the batched core beside stock highway-env and the exact core, per CPU core, in one process.

    python tools/bench/batch.py --seconds 20

For highway-fast and highway: env steps per second of stock highway-env and of the exact core (one env,
random meta-actions, `reset` and `step` timed, observation built), then of the batched core's
`VectorEnv` with N = 1, 64, 256 and 1,024 envs (random meta-actions, autoresets included). All figures
are this process's CPU time on one thread, so they are per core. Then, per scenario: memory per env, the
split of a step's time at N = 1,024 (dynamics kernel, observation, reward, spawning of new episodes, the
Python around them), the cost of the C library's transcendental functions that bound the dynamics, and
the compile time on first use with numba's cache cold and warm (fresh processes). Appends to
docs/RESULTS.md (--no-write to print).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import drive  # noqa: E402, F401, I001  (before numpy and torch: it pins their CPU paths)
import numpy as np  # noqa: E402
from results_file import append, heading  # noqa: E402

from drive.envs import ScenarioConfig, make_env, make_vector_env, register_envs  # noqa: E402

SIZES = (1, 64, 256, 1024)
ROWS = {
    "highway-fast": ScenarioConfig(name="highway-fast"),
    "highway": ScenarioConfig(name="highway"),
    "highway-fast-image": ScenarioConfig(name="highway-fast", observation="image"),
}


def single_env_rate(scenario: ScenarioConfig, seconds: float) -> float:
    """Steps per CPU second of one env (reset and step timed) over whole episodes, at least `seconds`."""
    env = make_env(scenario)
    rng = np.random.default_rng(0)
    spent, steps, seed = 0.0, 0, 0
    while spent < seconds:
        start = time.process_time()
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            steps += 1
            done = terminated or truncated
        spent += time.process_time() - start
        seed += 1
    return steps / spent


def vector_rate(scenario: ScenarioConfig, num_envs: int, seconds: float) -> float:
    venv = make_vector_env(scenario.replace(sim="batch"), num_envs)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    venv.step(rng.integers(0, 5, num_envs))  # compiled before the clock starts
    spent, steps = 0.0, 0
    while spent < seconds:
        actions = rng.integers(0, 5, num_envs)
        start = time.process_time()
        venv.step(actions)
        spent += time.process_time() - start
        steps += num_envs
    return steps / spent


class _Timed:
    """Calls `function`, adding its CPU time to `totals[name]`."""

    def __init__(self, function: object, totals: dict[str, float], name: str) -> None:
        self.function, self.totals, self.name = function, totals, name

    def __call__(self, *args: object, **kwargs: object) -> object:
        start = time.process_time()
        try:
            return self.function(*args, **kwargs)  # type: ignore[operator]
        finally:
            self.totals[self.name] += time.process_time() - start


def profile(scenario: ScenarioConfig, num_envs: int, calls: int) -> dict[str, float]:
    """Microseconds per env step in each part of the vector env's step at `num_envs` (timed in the same
    calls), and the bytes of state per env."""
    venv = make_vector_env(scenario.replace(sim="batch"), num_envs)
    core = venv.core
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    venv.step(rng.integers(0, 5, num_envs))
    parts = {"dynamics": 0.0, "observation": 0.0, "reward": 0.0, "spawning": 0.0, "total": 0.0}
    kernels = types.SimpleNamespace(**vars(core._dynamics))
    kernels.simulate = _Timed(core._dynamics.simulate, parts, "dynamics")
    core._dynamics = kernels
    core.observe = _Timed(core.observe, parts, "observation")  # type: ignore[method-assign]
    core.rewards = _Timed(core.rewards, parts, "reward")  # type: ignore[method-assign]
    core._spawn = _Timed(core._spawn, parts, "spawning")  # type: ignore[method-assign]
    for _ in range(calls):
        actions = rng.integers(0, 5, num_envs)
        start = time.process_time()
        venv.step(actions)
        parts["total"] += time.process_time() - start
    steps = num_envs * calls
    out = {name: seconds / steps * 1e6 for name, seconds in parts.items()}
    out["python"] = out["total"] - out["dynamics"] - out["observation"] - out["reward"] - out["spawning"]
    arrays = [value for value in vars(core).values() if isinstance(value, np.ndarray)]
    out["bytes_per_env"] = sum(a.nbytes for a in arrays) / num_envs + core.rows * 9 * 4
    return out


def libm_cost_ns() -> float:
    """Nanoseconds per call of the C library's sin, cos, tan, atan, asin and pow, as the kernels call them."""
    from drive.sim.batch.dynamics import jit

    @jit
    def calls(values: np.ndarray) -> float:
        total = 0.0
        for v in values:
            total += math.sin(v) + math.cos(v) + math.tan(v) + math.atan(v) + math.asin(v * 0.5) + v**3.7
        return total

    values = np.random.default_rng(0).uniform(0.01, 1.0, 1_000_000)
    calls(values[:10])
    start = time.process_time()
    calls(values)
    return (time.process_time() - start) / (6 * len(values)) * 1e9


def compile_seconds(cache_dir: str) -> float:
    """Wall seconds from a fresh process's start to its first batched step, with numba's cache in `cache_dir`."""
    code = (
        "import time; t = time.time()\n"
        "from drive.envs import ScenarioConfig, make_vector_env\n"
        "v = make_vector_env(ScenarioConfig(sim='batch'), 4); v.reset(seed=0); v.step([1, 1, 1, 1])\n"
        "print(time.time() - t)\n"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=20.0, help="CPU seconds per measurement")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS), help="which scenarios")
    parser.add_argument("--no-profile", action="store_true", help="skip the time split and compile time")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    register_envs()
    lines = [
        heading("Batched core: env steps per CPU second beside stock and the exact core"),
        "",
        f"`python tools/bench/batch.py --seconds {args.seconds:g} --rows {' '.join(args.rows)}"
        f"{' --no-profile' if args.no_profile else ''}` (random meta-actions, observation built,",
        "one thread: per core; ratios are to stock measured in the same process)",
        "",
        "| scenario | stock | exact core | " + " | ".join(f"batch N={n}" for n in SIZES) + " |",
        "|---|---|---|" + "---|" * len(SIZES),
    ]
    profiles = {}
    for name in args.rows:
        scenario = ROWS[name]
        stock = single_env_rate(scenario.replace(sim="stock"), args.seconds)
        exact = single_env_rate(scenario, args.seconds)
        cells = [f"{stock:.1f}", f"{exact:.1f} ({exact / stock:.1f}x)"]
        for n in SIZES:
            rate = vector_rate(scenario, n, args.seconds)
            cells.append(f"{rate:.0f} ({rate / stock:.0f}x)")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if not args.no_profile and scenario.observation == "kinematics":
            profiles[name] = profile(scenario, 1024, 20 if name == "highway-fast" else 6)
        print("\n".join(lines), flush=True)
    if args.no_profile:
        print("\n".join(lines))
        if not args.no_write:
            append(lines)
        return
    lines += ["", "Where a step's time goes at N = 1,024 (microseconds per env step):", ""]
    lines += [
        "| scenario | total | dynamics | observation | reward | spawning | Python around | state per env |"
    ]
    lines += ["|---|---|---|---|---|---|---|---|"]
    for name, p in profiles.items():
        lines.append(
            f"| {name} | {p['total']:.1f} | {p['dynamics']:.1f} | {p['observation']:.2f} | {p['reward']:.2f} | "
            f"{p['spawning']:.1f} | {p['python']:.1f} | {p['bytes_per_env'] / 1024:.1f} KiB |"
        )
    lines += [
        "",
        f"- C library transcendental call (sin, cos, tan, atan, asin, pow): {libm_cost_ns():.1f} ns each",
    ]
    with tempfile.TemporaryDirectory() as cache:
        cold, warm = compile_seconds(cache), compile_seconds(cache)
    lines.append(
        f"- first use in a fresh process, to the first step: {cold:.1f} s with numba's cache cold, {warm:.1f} s warm"
    )
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
