import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import hashlib  # noqa: I001  (drive before numpy: it pins numpy's and torch's CPU paths first)
from pathlib import Path

import drive  # noqa: F401  (and registers the gymnasium ids)
import numpy as np
import pytest
from drive.envs import ScenarioConfig

# A short highway-fast episode keeps tests quick while exercising the full stack.
TINY = ScenarioConfig(name="highway-fast", duration_s=8)


@pytest.fixture
def tiny_scenario() -> ScenarioConfig:
    return TINY


def frames_digest(path: Path) -> str:
    """Hash of every frame's content (all columns, in order) of a dataset."""
    from drive.dataset import load_demonstrations

    demos = load_demonstrations(path)
    h = hashlib.sha256()
    for array in (demos.observations, demos.actions, demos.seeds, demos.rewards, demos.dones, demos.crashed):
        h.update(np.ascontiguousarray(array).tobytes())
    for name in sorted(demos.ego):
        h.update(np.ascontiguousarray(demos.ego[name]).tobytes())
    return h.hexdigest()
