"""Control steps per second from Python, beside the Rust figure, in one run.

    python examples/bench.py [--episodes 200] [--hvacrl target/release/hvacrl] [--json FILE]

Workload: uniformly random joint actions on the training days (drawn beforehand, as
``hvacrl bench sim`` draws them), hydraulics and comfort included. Measured:
- ``Office7Env`` stepped directly (``step`` returns obs, reward, flags and the info dict);
- the same through ``gymnasium.make`` (Gymnasium's checker and order wrappers);
- ``VectorEnv(8)``, with ``copy=False`` (the arrays Rust writes) and ``copy=True``;
- the Rust single-core rate, ``hvacrl bench sim --json`` (its random-actions workload).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np

import hvacrl


def single(env, episodes: int, rng) -> float:
    steps = env.unwrapped.steps_per_episode
    actions = rng.integers(0, 4, size=(episodes, steps, 7))
    env.reset(seed=0)
    t = time.perf_counter()
    n = 0
    for e in range(episodes):
        env.reset()
        step = env.step
        for a in actions[e]:
            step(a)
        n += steps
    return n / (time.perf_counter() - t)


def vector(n_envs: int, episodes: int, copy: bool, rng) -> float:
    vec = hvacrl.VectorEnv(n_envs, copy=copy)
    per_env_steps = episodes * vec._core.steps_per_episode // n_envs
    actions = rng.integers(0, 4, size=(per_env_steps, n_envs, 7))
    vec.reset(seed=0)
    step = vec.step
    t = time.perf_counter()
    for a in actions:
        step(a)
    return per_env_steps * n_envs / (time.perf_counter() - t)


def rust(binary: str, episodes: int):
    out = subprocess.run(
        [binary, "bench", "sim", "--episodes", str(episodes), "--json"],
        capture_output=True, text=True, check=True,
        env={**os.environ, "RAYON_NUM_THREADS": "1"},
    ).stdout
    data = json.loads(out)
    rows = data if isinstance(data, list) else data.get("workloads", data)
    return {r["workload"]: r["control_steps_per_s"] for r in rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=500, help="episodes per measurement")
    ap.add_argument("--rounds", type=int, default=5, help="rounds, each measuring everything once")
    ap.add_argument("--hvacrl", default="target/release/hvacrl", help="the CLI, for its figure")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    threads = hvacrl.VectorEnv(8)._core.threads
    work = {
        "office7env": lambda: single(hvacrl.Office7Env(), args.episodes, rng),
        "gym_make": lambda: single(gym.make("hvacrl/Office7-v0"), args.episodes, rng),
        "vector8_nocopy": lambda: vector(8, args.episodes, False, rng),
        "vector8_copy": lambda: vector(8, args.episodes, True, rng),
    }
    if os.path.exists(args.hvacrl):
        work["rust_single_core"] = lambda: rust(args.hvacrl, args.episodes)["random"]
    else:
        print(f"(no {args.hvacrl}: build it with cargo build --release for the Rust figure)")
    # Interleaved rounds: a machine whose speed drifts affects every figure alike.
    runs = {k: [] for k in work}
    for _ in range(args.rounds):
        for k, f in work.items():
            runs[k].append(f())
    med = {k: float(np.median(v)) for k, v in runs.items()}
    top = {k: float(np.max(v)) for k, v in runs.items()}
    print(
        f"hvacrl {hvacrl.__version__}, Python {sys.version.split()[0]}; VectorEnv(8) on "
        f"{threads} threads; {args.rounds} rounds of {args.episodes} episodes; median (best)"
    )
    names = {
        "office7env": "Office7Env.step",
        "gym_make": "gymnasium.make(...).step",
        "vector8_nocopy": "VectorEnv(8, copy=False).step",
        "vector8_copy": "VectorEnv(8, copy=True).step",
        "rust_single_core": "Rust, hvacrl bench sim (1 core)",
    }
    for k in work:
        line = f"  {names[k]:<32} {med[k]:>10,.0f} ({top[k]:,.0f}) steps/s"
        if k.startswith("vector8"):
            line += f"   per core {med[k] / threads:,.0f} ({top[k] / threads:,.0f})"
        print(line)
    if "rust_single_core" in runs:
        # The machine's speed drifts between rounds: compare within each round.
        print("  per round, against the same round's Rust figure (median; every round):")
        for k in work:
            if k == "rust_single_core":
                continue
            per = threads if k.startswith("vector8") else 1
            ratios = [v / per / r for v, r in zip(runs[k], runs["rust_single_core"])]
            what = "per core" if per > 1 else "one env"
            print(
                f"    {names[k]:<32} {what} {100 * float(np.median(ratios)):.0f} % "
                f"({', '.join(f'{100 * x:.0f}' for x in ratios)})"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": threads, "episodes": args.episodes, "runs": runs}, f, indent=2)


if __name__ == "__main__":
    main()
