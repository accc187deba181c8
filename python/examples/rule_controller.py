"""A rule controller written in Python, scored on the held-out days beside all-off, all-high
and the recorded operators.

    python examples/rule_controller.py [--setpoint 26.0]

The rule: an occupied zone's fan runs one level per degree above the setpoint (low from
the setpoint, mid one degree above, high two above); an empty zone is off. It reads the
newest step of the observation window (see hvacrl.STEP_FIELDS).
"""

from __future__ import annotations

import argparse

import numpy as np

import hvacrl
from _episode import episode

FIELDS = {name: (offset, length) for name, offset, length in hvacrl.STEP_FIELDS}


def newest(obs: np.ndarray, field: str) -> np.ndarray:
    offset, length = FIELDS[field]
    base = (hvacrl.WINDOW - 1) * hvacrl.STEP_DIM
    return obs[base + offset : base + offset + length]


def rule(obs: np.ndarray, setpoint: float) -> np.ndarray:
    temp = newest(obs, "zone_temp_c")
    occupied = newest(obs, "occupancy") > 0
    level = np.clip(np.floor(temp - setpoint) + 1, 0, 3).astype(np.int64)
    return np.where(occupied, level, 0)


def score(env, policy) -> tuple:
    runs = [episode(env, day, 0, policy) for day in env.split[1]]
    totals, ppd, kwh = zip(*runs)
    return float(np.mean(totals)), float(np.mean(ppd)), float(np.mean(kwh))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--setpoint", type=float, default=26.0)
    ap.add_argument("--task", default="hvac")
    args = ap.parse_args()
    env = hvacrl.Office7Env(task=args.task, days="heldout")
    preset, lam, term = env.task
    print(f"task {preset}: reward = -PPD - {lam} x {term} power (kW); held-out days {env.split[1]}")
    rows = [
        (f"rule @ {args.setpoint} °C", lambda o: rule(o, args.setpoint)),
        ("all off", lambda o: np.zeros(7, dtype=np.int64)),
        ("all high", lambda o: np.full(7, 3, dtype=np.int64)),
        ("recorded operators", lambda o: env.record_action()),
    ]
    print(f"{'controller':<22} {'reward/day':>11} {'mean PPD %':>11} {'kWh/day':>8}")
    for name, policy in rows:
        total, ppd, kwh = score(env, policy)
        print(f"{name:<22} {total:>11.1f} {ppd:>11.1f} {kwh:>8.2f}")


if __name__ == "__main__":
    main()
