"""The observation and action spaces, shared by ``Office7Env`` and ``VectorEnv``."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from . import _hvacrl

# Physical bounds of each named span of a step's features (see hvacrl.STEP_FIELDS): wide
# enough for any building's record, narrow enough to be bounds.
_BOUNDS = {
    "zone_temp_c": (-50.0, 100.0),
    "occupancy": (0.0, 1000.0),
    "outdoor_temp_c": (-60.0, 70.0),
    "prev_levels": (0.0, float(_hvacrl.N_LEVELS - 1)),
    "time_sin_cos": (-1.0, 1.0),
    "plant_supply_c_pump_hz": (-50.0, 1000.0),
}
# The same for the blocks after the steps (see hvacrl.WINDOW_BLOCKS).
_BLOCK_BOUNDS = {
    "mass_estimate": (-50.0, 100.0),
    "forecast": (-60.0, 2000.0),
}


def observation_space() -> spaces.Box:
    """The 5-step window, oldest step first, then the state estimate, as one float32
    vector of ``OBS_DIM``."""
    step_low = np.empty(_hvacrl.STEP_DIM, dtype=np.float32)
    step_high = np.empty(_hvacrl.STEP_DIM, dtype=np.float32)
    for name, offset, length in _hvacrl.STEP_FIELDS:
        step_low[offset : offset + length], step_high[offset : offset + length] = _BOUNDS[name]
    low = np.empty(_hvacrl.OBS_DIM, dtype=np.float32)
    high = np.empty(_hvacrl.OBS_DIM, dtype=np.float32)
    steps = _hvacrl.STEP_DIM * _hvacrl.WINDOW
    low[:steps] = np.tile(step_low, _hvacrl.WINDOW)
    high[:steps] = np.tile(step_high, _hvacrl.WINDOW)
    for name, offset, length in _hvacrl.WINDOW_BLOCKS:
        low[offset : offset + length], high[offset : offset + length] = _BLOCK_BOUNDS[name]
    return spaces.Box(low=low, high=high, dtype=np.float32)


def action_space() -> spaces.MultiDiscrete:
    """Seven fan levels, 0 off .. 3 high, FCU_1 first."""
    return spaces.MultiDiscrete([_hvacrl.N_LEVELS] * _hvacrl.N_ZONES)
