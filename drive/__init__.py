"""drive: scripted experts, LeRobot demonstrations, BC/DAgger, PPO/SAC fine-tuning and safety evaluation
on highway-env."""

import logging

from drive.envs import register_envs

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
register_envs()
