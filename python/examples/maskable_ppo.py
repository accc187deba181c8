"""MaskablePPO (sb3-contrib) inside the kNN feasible-action masks, trained on the training
days and scored on the held-out days beside masked-random and the all-off policy.

    pip install sb3-contrib        # brings torch; not needed by hvacrl itself
    python examples/maskable_ppo.py [--steps 100000] [--seed 0] [--mask knn] [--out runs/python/ppo]

The masks are ``Office7Env.action_masks()``: 28 booleans, the per-FCU form MaskablePPO takes
for ``MultiDiscrete([4] * 7)``. Observations and rewards are normalised (VecNormalize).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from sb3_contrib import MaskablePPO
from sb3_contrib.common.wrappers import ActionMasker
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import hvacrl
from _episode import episode


def make(days, mask, seed):
    def thunk():
        env = hvacrl.Office7Env(days=days, mask=mask)
        env.reset(seed=seed)
        return ActionMasker(Monitor(env), lambda e: e.unwrapped.action_masks())

    return thunk


def evaluate(policy, env: hvacrl.Office7Env, seeds=(0, 1, 2)) -> dict:
    runs = [
        episode(env, day, seed, lambda obs: policy(obs, env))
        for day in env.split[1]
        for seed in seeds
    ]
    totals, ppd, kwh = zip(*runs)
    return {
        "reward_per_day": float(np.mean(totals)),
        "reward_sd": float(np.std(totals, ddof=1)),
        "mean_ppd": float(np.mean(ppd)),
        "kwh_per_day": float(np.mean(kwh)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mask", default="knn")
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--out", default="runs/python/maskable-ppo")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    venv = VecNormalize(
        DummyVecEnv([make("train", args.mask, args.seed + i) for i in range(args.envs)]),
        gamma=0.99,
    )
    model = MaskablePPO(
        "MlpPolicy", venv, n_steps=512, batch_size=256, gamma=0.99, seed=args.seed, verbose=0
    )
    t = time.perf_counter()
    model.learn(total_timesteps=args.steps, progress_bar=False)
    train_s = time.perf_counter() - t
    model.save(os.path.join(args.out, "model"))
    venv.save(os.path.join(args.out, "vecnormalize.pkl"))
    venv.training = False

    def ppo(obs, env):
        o = venv.normalize_obs(obs[None, :])
        a, _ = model.predict(o, action_masks=env.action_masks()[None, :], deterministic=True)
        return a[0]

    rng = np.random.default_rng(args.seed)

    def masked_random(obs, env):
        m = env.action_masks().reshape(7, 4)
        return np.array([rng.choice(np.flatnonzero(row)) for row in m])

    env = hvacrl.Office7Env(days="heldout", mask=args.mask)
    results = {
        "maskable_ppo": evaluate(ppo, env),
        "masked_random": evaluate(masked_random, env),
        "all_off": evaluate(lambda o, e: np.zeros(7, dtype=np.int64), env),
        "recorded_operators": evaluate(lambda o, e: e.record_action(), env),
        "steps": args.steps,
        "train_seconds": train_s,
        "heldout_days": env.split[1],
    }
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    print(f"MaskablePPO, {args.steps:,} steps in {train_s:.0f} s; held-out days {env.split[1]}, 3 seeds each")
    print(f"{'controller':<20} {'reward/day':>11} {'sd':>7} {'mean PPD %':>11} {'kWh/day':>8}")
    for k in ("maskable_ppo", "masked_random", "all_off", "recorded_operators"):
        r = results[k]
        print(
            f"{k:<20} {r['reward_per_day']:>11.1f} {r['reward_sd']:>7.1f} "
            f"{r['mean_ppd']:>11.1f} {r['kwh_per_day']:>8.2f}"
        )


if __name__ == "__main__":
    main()
