"""hvacrl: the calibrated 7-zone fan-coil office as a Gymnasium environment.

``Office7Env`` is one environment (registered as ``hvacrl/Office7-v0``), ``VectorEnv`` many,
stepped in Rust across cores. Both take the CLI's task presets, days, noise and seeds, and
give the feasible-action masks of the CLI's mask sources (``knn``, ``llm``, ``full``).
"""

from __future__ import annotations

import gymnasium

from . import _hvacrl
from ._hvacrl import (
    N_ACTIONS,
    N_LEVELS,
    N_ZONES,
    OBS_DIM,
    SCHEMA_FINGERPRINT,
    SCHEMA_VERSION,
    STEP_DIM,
    STEP_FIELDS,
    TASK_PRESETS,
    WINDOW,
    WINDOW_BLOCKS,
    joint_index,
    joint_levels,
    parse_mask,
    read_labels,
)
from .env import Office7Env
from .vector import VectorEnv
from .wrappers import JointDiscrete

__version__ = _hvacrl.__version__

__all__ = [
    "Office7Env",
    "VectorEnv",
    "JointDiscrete",
    "joint_index",
    "joint_levels",
    "parse_mask",
    "read_labels",
    "N_ZONES",
    "N_LEVELS",
    "N_ACTIONS",
    "OBS_DIM",
    "STEP_DIM",
    "WINDOW",
    "STEP_FIELDS",
    "WINDOW_BLOCKS",
    "TASK_PRESETS",
    "SCHEMA_FINGERPRINT",
    "SCHEMA_VERSION",
    "__version__",
]

ENV_ID = "hvacrl/Office7-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="hvacrl.env:Office7Env",
        vector_entry_point="hvacrl.vector:VectorEnv",
    )
