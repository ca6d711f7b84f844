"""drive: scripted experts, LeRobot demonstrations, BC/DAgger, PPO/SAC fine-tuning and safety evaluation
on highway-env."""

import logging

from drive.numerics import pin_numeric_paths

pin_numeric_paths()  # before numpy and torch load: they read it once

from drive.envs import register_envs  # noqa: E402

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
register_envs()
