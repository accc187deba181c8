"""``JointDiscrete``: the 16,384 joint actions as one ``Discrete`` action."""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _hvacrl


class JointDiscrete(gymnasium.ActionWrapper):
    """Take ``Discrete(16384)`` actions (index = Σ level_z · 4^z, FCU_1 lowest, as
    ``hvacrl.joint_index``) and give the 16,384-way masks from :meth:`action_masks`."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self.action_space = spaces.Discrete(_hvacrl.N_ACTIONS)
        self._levels = np.array(
            [[(i >> (2 * z)) & 3 for z in range(_hvacrl.N_ZONES)] for i in range(_hvacrl.N_ACTIONS)],
            dtype=np.int64,
        )

    def action(self, action):
        i = int(action)
        if not 0 <= i < _hvacrl.N_ACTIONS:
            raise ValueError(
                f"action {action!r} is out of range: expected a joint index 0..{_hvacrl.N_ACTIONS}"
            )
        return self._levels[i]

    def action_masks(self) -> np.ndarray:
        return self.env.unwrapped.action_masks_joint()
