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


def observation_space() -> spaces.Box:
    """The 5-step window, oldest step first, as one float32 vector of ``OBS_DIM``."""
    low = np.empty(_hvacrl.STEP_DIM, dtype=np.float32)
    high = np.empty(_hvacrl.STEP_DIM, dtype=np.float32)
    for name, offset, length in _hvacrl.STEP_FIELDS:
        lo, hi = _BOUNDS[name]
        low[offset : offset + length] = lo
        high[offset : offset + length] = hi
    return spaces.Box(
        low=np.tile(low, _hvacrl.WINDOW), high=np.tile(high, _hvacrl.WINDOW), dtype=np.float32
    )


def action_space() -> spaces.MultiDiscrete:
    """Seven fan levels, 0 off .. 3 high, FCU_1 first."""
    return spaces.MultiDiscrete([_hvacrl.N_LEVELS] * _hvacrl.N_ZONES)
