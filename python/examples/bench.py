"""Control steps per second from Python, beside the Rust figure, in one run.

    python examples/bench.py [--episodes 200] [--rounds 15] [--num-envs 8]
                             [--hvacrl target/release/hvacrl] [--json FILE]
                             [--policy-us 200]

Workload: uniformly random joint actions on the training days, drawn beforehand as
``hvacrl bench sim`` draws them (one NumPy array per step, as a policy hands one over),
hydraulics and comfort included. Each round measures:
- the Rust single-core rate, twice (before and after the vector env): the code of
  ``hvacrl bench sim`` (its random workload) run in this process with the GIL released,
  so that it is measured within a fraction of a second of what it is compared with;
- ``VectorEnv(8)`` (``--num-envs``), with ``copy=False`` (the arrays Rust writes) and
  ``copy=True``, and the same env's step run by a Rust loop with no Python in it
  (``VecCore.rust_loop_steps_per_s``): what Python's loop and call cost;
- the Rust rate with one copy per core running at once, per copy: what one core of this
  machine does while every core is busy, as they are under ``VectorEnv`` (cores that share
  caches, memory bandwidth or a power budget are slower each then);
- the same with each copy stepping its share of the vector env's environments in turn
  (8 on 2 threads: 4 each), sharing solved hydraulic states as the vector env's do: the
  vector env's threads with nothing of the vector env (no Python, no synchronisation, no
  arrays): the mean of the copies' rates, and the slowest copy's. A vector env's step waits
  for its slowest thread, so the slowest copy's rate is the most its steps could reach per
  core on this machine at that moment;
- ``Office7Env`` stepped directly (``step`` returns obs, reward, flags and the info dict),
  and the same through ``gymnasium.make`` (Gymnasium's checker and order wrappers);
- ``hvacrl bench sim --json`` itself, the CLI in a process of its own, for reference.

The vector env's rounds are then grouped by the machine's own ceiling in them (the slowest
copy's rate against the single-core figure: under 85 %, 85–95 %, 95 % and over), so that
a spell in which the machine's two busy cores could not keep up shows as such.

With ``--policy-us T``, it then times ``VectorEnv.step`` alone when T µs of Python work
(a busy loop, as a policy's forward pass) come before every step, on the team of threads
and on one thread (``RAYON_NUM_THREADS=1`` when the env is made): whether the threads
still pay when steps come sparsely.

The environments are made once and warmed up (as ``hvacrl bench sim`` warms its own up with
one episode); every measurement goes on from where the last one stopped. This machine's
speed drifts between and within rounds, so each round's Python figures are compared with
the same round's Rust figure, and the medians over rounds are reported.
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


def singles(env, episodes: int, rng):
    """A measurement of ``episodes`` episodes of ``env``, each call."""
    steps = env.unwrapped.steps_per_episode
    env.reset(seed=0)

    def measure() -> float:
        actions = [list(e) for e in rng.integers(0, 4, size=(episodes, steps, 7))]
        step, reset = env.step, env.reset
        t = time.perf_counter()
        for episode in actions:
            reset()
            for a in episode:
                step(a)
        return episodes * steps / (time.perf_counter() - t)

    measure()  # warm-up
    return measure


def vectors(vec, episodes: int, rng):
    """A measurement of ``episodes`` episodes' worth of steps of ``vec``, each call."""
    n = vec.num_envs
    rounds = episodes * vec._core.steps_per_episode // n
    vec.reset(seed=0)

    def measure() -> float:
        actions = list(rng.integers(0, 4, size=(rounds, n, 7)))
        step = vec.step
        t = time.perf_counter()
        for a in actions:
            step(a)
        return rounds * n / (time.perf_counter() - t)

    measure()  # warm-up
    return measure


def gapped(n: int, policy_us: float, rounds: int, rng) -> None:
    """µs per ``VectorEnv(n).step`` with ``policy_us`` of Python work before each, on the
    team and on one thread, measured in alternation; medians of ``rounds``."""
    team = hvacrl.VectorEnv(n, copy=False)
    saved = os.environ.get("RAYON_NUM_THREADS")
    os.environ["RAYON_NUM_THREADS"] = "1"  # read when an env is made
    try:
        alone = hvacrl.VectorEnv(n, copy=False)
    finally:
        if saved is None:
            del os.environ["RAYON_NUM_THREADS"]
        else:
            os.environ["RAYON_NUM_THREADS"] = saved
    envs = {"team": team, "one thread": alone}
    for vec in envs.values():
        vec.reset(seed=0)
    actions = list(rng.integers(0, 4, size=(1000, n, 7)))
    clock = time.perf_counter

    def measure(vec) -> float:
        step, spent = vec.step, 0.0
        for a in actions:
            end = clock() + policy_us * 1e-6
            while clock() < end:
                pass
            t = clock()
            step(a)
            spent += clock() - t
        return spent / len(actions) * 1e6

    times = {k: [] for k in envs}
    for vec in envs.values():
        measure(vec)  # warm-up
    for _ in range(rounds):
        for name, vec in envs.items():
            times[name].append(measure(vec))
    print(f"  with {policy_us:g} µs of Python before every step, µs per VectorEnv({n}).step "
          f"(median of {rounds} rounds of 1,000 steps):")
    for name, vec in envs.items():
        print(f"    on {vec._core.threads} thread(s) ({name}): {np.median(times[name]):.1f}")


def by_ceiling(runs: dict, threads: int) -> None:
    """The vector env's rounds grouped by what the machine itself allowed in them: the
    slowest of the Rust copies stepping their share of the environments with no
    synchronisation, against the same round's single-core figure."""
    ceiling = [s / r for s, r in zip(runs["rust_lockstep"], runs["rust_single_core"])]
    print(
        f"  rounds by this machine's own ceiling in them (the slowest of {threads} Rust "
        "copies, no synchronisation, vs 1 core):"
    )
    for lo, hi in ((0.0, 0.85), (0.85, 0.95), (0.95, float("inf"))):
        rounds = [i for i, c in enumerate(ceiling) if lo <= c < hi]
        label = f"ceiling {100 * lo:.0f}–{100 * hi:.0f} %"
        if hi == float("inf"):
            label = f"ceiling ≥ {100 * lo:.0f} %"
        if not rounds:
            print(f"    {label:<18} no rounds")
            continue
        row = []
        for k, name in (
            ("vector_nocopy", "VectorEnv copy=False"),
            ("vector_rust_loop", "its Rust loop"),
        ):
            ratios = [runs[k][i] / threads / runs["rust_single_core"][i] for i in rounds]
            row.append(f"{name} {100 * float(np.median(ratios)):.0f} %")
        print(f"    {label:<18} {len(rounds):>3} rounds: per core, median: {', '.join(row)}")


def cli(binary: str, episodes: int) -> float:
    """The random workload's rate of ``hvacrl bench sim`` in a process of its own."""
    out = subprocess.run(
        [binary, "bench", "sim", "--episodes", str(episodes), "--json"],
        capture_output=True, text=True,
        env={**os.environ, "RAYON_NUM_THREADS": "1"},
    )
    if out.returncode != 0:
        raise SystemExit(f"{binary} bench sim failed ({out.returncode}): {out.stderr.strip()}")
    data = json.loads(out.stdout)
    rows = data if isinstance(data, list) else data.get("workloads", data)
    return {r["workload"]: r["control_steps_per_s"] for r in rows}["random"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200, help="episodes per measurement")
    ap.add_argument("--rounds", type=int, default=15, help="rounds, each measuring everything once")
    ap.add_argument("--num-envs", type=int, default=8, help="environments of the vector env")
    ap.add_argument("--hvacrl", default="target/release/hvacrl", help="the CLI, for its figure")
    ap.add_argument("--json", help="also write every round's figures here")
    ap.add_argument(
        "--policy-us", type=float,
        help="also time steps with this much Python work before each (µs)",
    )
    args = ap.parse_args()
    if min(args.episodes, args.rounds, args.num_envs) < 1:
        raise SystemExit("--episodes, --rounds and --num-envs: expected at least 1")
    rng = np.random.default_rng(0)
    n = args.num_envs
    nocopy = hvacrl.VectorEnv(n, copy=False)
    threads = nocopy._core.threads
    core = nocopy._core
    per_thread = max(1, n // threads)

    def rust(copies: int, envs: int = 1, slowest: bool = False):
        return lambda: core.rust_steps_per_s(args.episodes, copies, envs, slowest)

    # In this order within a round: the vector env sits between the two single-core figures.
    work = {
        "rust_1": rust(1),
        "vector_nocopy": vectors(nocopy, args.episodes, rng),
        "vector_rust_loop": lambda: core.rust_loop_steps_per_s(
            args.episodes * core.steps_per_episode // n
        ),
        "vector_copy": vectors(hvacrl.VectorEnv(n, copy=True), args.episodes, rng),
        "rust_1_after": rust(1),
        "rust_all_cores": rust(threads),
        "rust_parallel": rust(threads, per_thread),
        "rust_lockstep": rust(threads, per_thread, slowest=True),
        "office7env": singles(hvacrl.Office7Env(), args.episodes, rng),
        "gym_make": singles(gym.make("hvacrl/Office7-v0"), args.episodes, rng),
    }
    if os.path.exists(args.hvacrl):
        work["cli"] = lambda: cli(args.hvacrl, args.episodes)
    else:
        print(f"(no {args.hvacrl}: build it with cargo build --release for the CLI's figure)")
    runs = {k: [] for k in work}
    for _ in range(args.rounds):
        for k, f in work.items():
            runs[k].append(f())
    # The round's single-core reference: the mean of the figures before and after.
    runs["rust_single_core"] = [(a + b) / 2 for a, b in zip(runs["rust_1"], runs["rust_1_after"])]
    names = {
        "rust_single_core": "Rust, 1 core (in process)",
        "rust_all_cores": f"Rust, {threads} at once, each",
        "rust_parallel": f"Rust, {threads} at once x {per_thread} envs, each",
        "rust_lockstep": f"  the same, the slowest of the {threads}",
        "cli": "hvacrl bench sim (CLI, 1 core)",
        "vector_nocopy": f"VectorEnv({n}, copy=False).step",
        "vector_rust_loop": "  the same step, a Rust loop",
        "vector_copy": f"VectorEnv({n}, copy=True).step",
        "office7env": "Office7Env.step",
        "gym_make": "gymnasium.make(...).step",
    }
    print(
        f"hvacrl {hvacrl.__version__}, Python {sys.version.split()[0]}; VectorEnv({n}) on "
        f"{threads} threads; {args.rounds} rounds of {args.episodes} episodes; median (best)"
    )
    for k, name in names.items():
        if k not in runs:
            continue
        v = runs[k]
        line = f"  {name:<32} {np.median(v):>10,.0f} ({np.max(v):,.0f}) steps/s"
        if k.startswith("vector"):
            line += f"   per core {np.median(v) / threads:,.0f}"
        print(line)
    singles_too = ("vector_nocopy", "vector_rust_loop", "vector_copy", "office7env", "gym_make")
    for ref, against, rows in (
        (
            "rust_single_core",
            "the Rust single-core figure",
            singles_too + ("rust_all_cores", "rust_parallel", "rust_lockstep"),
        ),
        ("rust_all_cores", f"Rust with {threads} at once", singles_too),
        (
            "rust_parallel",
            f"Rust with {threads} at once, {per_thread} envs each",
            ("vector_nocopy", "vector_rust_loop", "vector_copy"),
        ),
        (
            "rust_lockstep",
            f"Rust with {threads} at once, {per_thread} envs each, the slowest",
            ("vector_nocopy", "vector_rust_loop", "vector_copy"),
        ),
    ):
        # The machine's speed drifts between rounds: compare within each round.
        print(f"  against the same round's {against} (median of rounds; every round):")
        for k in rows:
            per = threads if k.startswith("vector") else 1
            ratios = [v / per / r for v, r in zip(runs[k], runs[ref])]
            what = "per core" if k.startswith(("vector", "rust")) else "one env"
            print(
                f"    {names[k]:<32} {what} {100 * float(np.median(ratios)):.0f} % "
                f"({', '.join(f'{100 * x:.0f}' for x in ratios)})"
            )
    if threads > 1:
        by_ceiling(runs, threads)
    if args.policy_us is not None:
        gapped(n, args.policy_us, args.rounds, rng)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"threads": threads, "num_envs": n, "episodes": args.episodes, "runs": runs},
                f, indent=2,
            )


if __name__ == "__main__":
    main()
