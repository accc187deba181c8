"""The episode loop the examples share (run them from any directory: Python puts this
folder on the path)."""

from __future__ import annotations

import numpy as np


def episode(env, day, seed, policy) -> tuple:
    """One episode on `day` from ``env.reset(seed=seed)``, acting ``policy(obs)`` each step:
    the reward, the mean PPD (%) and the HVAC energy (kWh) it got."""
    obs, _ = env.reset(seed=seed, options={"day": day})
    total, ppd, kwh = 0.0, [], 0.0
    while True:
        obs, r, term, trunc, info = env.step(policy(obs))
        total += r
        ppd.append(info["ppd_mean"])
        kwh += info["energy_kwh"]
        if term or trunc:
            return total, float(np.mean(ppd)), kwh
