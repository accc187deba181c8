"""``VectorEnv``: n offices stepped in Rust across cores, the GIL released."""

from __future__ import annotations

from typing import Any, Optional

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv as _GymVectorEnv
from gymnasium.vector.utils import batch_space

from . import _hvacrl, _spaces
from .env import _check_seed, _day_option


class VectorEnv(_GymVectorEnv):
    """``num_envs`` copies of :class:`hvacrl.Office7Env` (same arguments), stepped together
    in Rust on a team of threads (``RAYON_NUM_THREADS``, default every core) with the GIL
    released. Between steps the other threads spin for ``HVACRL_SPIN_US`` (whole µs,
    default 50; any other value is a ``ValueError``) and then sleep; a step that comes
    later than that (a policy computing between steps) runs on the calling thread alone,
    unless it is long enough to be worth waking them.
    Also ``gymnasium.make_vec("hvacrl/Office7-v0", num_envs=n,
    vectorization_mode="vector_entry_point")``.

    Results are written by Rust into NumPy arrays allocated once. With ``copy=True`` (the
    default, as Gymnasium's own vector envs) ``step`` returns copies; with ``copy=False``
    it returns those arrays themselves, overwritten by the next step (no Python object is
    made per step). ``info`` is a dict of arrays: ``ppd``, ``abs_pmv``, ``zone_temp_c``
    (n, 7), ``power_kw`` (n, 4: fans, pump, plant, total), ``minute`` and ``day`` (n,;
    ``day`` indexes :attr:`dates`).

    Autoreset is Gymnasium's "next step": the step after an episode ends resets that
    environment (its action ignored), returning the new episode's first observation with
    reward 0. A step that raises names the environment that failed; the others have
    stepped, and the one that failed starts a new episode at the next step.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        task: Optional[str] = None,
        days: Any = None,
        mask: Optional[str] = None,
        config: Any = None,
        data: Optional[str] = None,
        copy: bool = True,
    ):
        n = num_envs
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"num_envs = {n!r}: expected a positive number of environments")
        self._core = _hvacrl.VecCore(
            int(n), task=task, days=days, mask=mask, config=config, data=data
        )
        self.num_envs = int(n)
        self.single_observation_space = _spaces.observation_space()
        self.single_action_space = _spaces.action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._copy = copy

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """Reset every environment; environment ``i`` gets ``seed + i``."""
        _check_seed(seed)
        self._core.reset(seed=seed, day=_day_option(options))
        obs, _, _, _, info = self._core.copies() if self._copy else self._core.buffers()
        return obs, {"day": info["day"], "minute": info["minute"]}

    def step(self, actions):
        return self._core.step(actions, self._copy)

    def action_masks(self) -> np.ndarray:
        """(n, 28) booleans: every environment's feasible levels."""
        return self._core.action_masks()

    @property
    def dates(self) -> list:
        return self._core.dates

    def close_extras(self, **kwargs):
        pass
