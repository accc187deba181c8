"""A random policy for one held-out day, through gymnasium.make: the reward, comfort and
energy it gets, beside the all-off policy.

    python examples/random_rollout.py [--day 2021-08-17] [--seed 0]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import hvacrl  # noqa: F401  (registers hvacrl/Office7-v0)
from _episode import episode


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--day", default="2021-08-17")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    env = gym.make("hvacrl/Office7-v0", days="heldout")
    env.action_space.seed(args.seed)
    for name, policy in (
        ("random", lambda o: env.action_space.sample()),
        ("all off", lambda o: np.zeros(7, dtype=np.int64)),
    ):
        total, ppd, kwh = episode(env, args.day, args.seed, policy)
        print(f"{name:>8}: reward {total:9.1f}  mean PPD {ppd:5.1f} %  HVAC energy {kwh:6.2f} kWh")


if __name__ == "__main__":
    main()
