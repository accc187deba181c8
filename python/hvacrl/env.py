"""``Office7Env``: one calibrated 7-zone office, one recorded day per episode."""

from __future__ import annotations

from typing import Any, Optional

import gymnasium
import numpy as np

from . import _hvacrl, _spaces


def _check_seed(seed) -> None:
    if seed is None:
        return
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed = {seed!r}: expected an integer 0..2**64 or None")
    if not 0 <= int(seed) < 2**64:
        raise ValueError(f"seed = {seed} is out of range: expected 0..2**64")


def _from_core(name: str, doc: str) -> property:
    """A read-only property that reads the Rust core's ``name``."""
    return property(lambda self: getattr(self._core, name), doc=doc)


def _day_option(options: Optional[dict]) -> Optional[str]:
    """The day of ``reset(options=...)``; any other option is refused by name."""
    if not options:
        return None
    unknown = set(options) - {"day"}
    if unknown:
        raise KeyError(f"reset options {sorted(unknown)}: the only option is 'day'")
    return options.get("day")


class Office7Env(gymnasium.Env):
    """The 7-zone fan-coil office of hvacrl, driven by the building's August 2021 record.

    An episode is one working day in 5-minute control steps; it *terminates* at the end of
    the day (19:00) under the task presets that make the day's end terminal (``hvac``,
    ``paper``) and is *truncated* there otherwise (``[episodes] terminal_at_end = false``).

    Args:
        task: the task preset (``"hvac"``, the default, or ``"paper"``), as ``--task-preset``.
        days: the days an episode without ``options={"day": ...}`` is drawn from:
            ``"train"`` (default), ``"heldout"``, ``"all"``, one date or a list of dates.
        mask: the mask source of :meth:`action_masks` (``"knn"``, ``"llm"``, ``"cache+llm"``,
            ``"full"``, ``"fixed"``), as ``[mask_service] source``; default the config's.
        config: a TOML file of overrides, or a dict of sections
            (``{"reward": {"lambda_p": 0.05}}``), as ``--config``.
        data: a building record directory, as ``--data`` (default: the embedded record).

    Observations are the 5-step window (``OBS_DIM`` float32, oldest step first; see
    ``hvacrl.STEP_FIELDS``) followed by the state observer's estimate of the zones' mass
    temperatures (``hvacrl.WINDOW_BLOCKS``); actions are seven fan levels (0 off .. 3 high), FCU_1 first.
    ``info`` has per-zone ``ppd`` (%), ``abs_pmv``, ``zone_temp_c``, ``occupancy``,
    ``levels``; ``power_kw`` by component (``fans``, ``pump``, ``plant``, ``total``);
    ``ppd_mean``, ``pmv_abs_mean``, ``energy_kwh``, ``cooling_kw``, ``day`` and ``minute``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: Optional[str] = None,
        days: Any = None,
        mask: Optional[str] = None,
        config: Any = None,
        data: Optional[str] = None,
        render_mode: Optional[str] = None,
    ):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r}: Office7Env does not render")
        self._core = _hvacrl.Core(task=task, days=days, mask=mask, config=config, data=data)
        self.observation_space = _spaces.observation_space()
        self.action_space = _spaces.action_space()
        self.render_mode = None

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        _check_seed(seed)
        super().reset(seed=seed)
        obs = self._core.reset(seed=seed, day=_day_option(options))
        return obs, {"day": self._core.day, "minute": self._core.minute}

    def step(self, action):
        return self._core.step(action)

    def action_masks(self) -> np.ndarray:
        """The feasible levels of the current state: 28 booleans, FCU_1's levels 0..3
        first (what sb3-contrib's ``MaskablePPO`` takes for ``MultiDiscrete([4] * 7)``)."""
        return self._core.action_masks()

    def action_masks_joint(self) -> np.ndarray:
        """The same over the 16,384 joint actions (``hvacrl.joint_index`` order)."""
        return self._core.action_masks_joint()

    def masks_for(self, states: np.ndarray) -> np.ndarray:
        """The masks of many observations, ``(n, OBS_DIM)`` -> ``(n, 28)`` booleans."""
        return self._core.masks_for(np.ascontiguousarray(states, dtype=np.float32))

    def record_action(self) -> np.ndarray:
        """The recorded operators' levels for the coming step (``hvacrl sim --policy record``;
        call it every step, as it carries the last logged level of a silent zone)."""
        return self._core.record_action()

    day = _from_core("day", "The current episode's day, ``YYYY-MM-DD``.")
    minute = _from_core("minute", "The current minute of the day.")
    steps_per_episode = _from_core("steps_per_episode", "Control steps in an episode.")
    pool = _from_core("pool", "The days an episode without an explicit day is drawn from.")
    dates = _from_core("dates", "Every day of the record.")
    split = _from_core("split", "``(training days, held-out days)`` of the configuration.")
    task = _from_core("task", "``(preset, lambda_P, energy term)`` of the effective configuration.")
