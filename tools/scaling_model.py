#!/usr/bin/env python3
"""The pipeline's scaling model, fitted to this machine's measurements, checked, extrapolated.

    tools/scaling_model.py PIPELINE.json [--learner LEARNER.json] [--cores 2,16,64]
                           [--replay-ratio 0.5] [--fit-workers 1] [--heads factored,joint]

PIPELINE.json is ``hvacrl bench pipeline --json`` (its ``end_to_end`` points), LEARNER.json
``hvacrl bench learner --json``. Every number printed comes from those files; nothing is
assumed but the model itself:

* A worker is a serial loop. Per transition it spends ``t_loop`` = simulate + act + mask +
  publish + the rest of its loop (its busy time over its transitions: ``worker_*_s``,
  ``worker_busy_s``), so N workers give at most ``N / t_loop``.
* The learner is one serial loop too: taking a transition into the replay costs ``take``
  (``learner_take_s`` over the transitions) and, when it learns, ``rho * u`` more (``rho``
  updates per transition, ``u`` seconds per update from the learner benchmark, on its
  thread pool), so at most ``1 / (take + rho * u)``.
* Everything shares the C cores: at most ``(C - s) / (t_loop + take + rho * u)``, where
  ``s`` is the cores the policy snapshots keep busy whatever the rate: the learner
  publishing one every ``[pipeline] snapshot_interval_ms`` and each worker taking it
  (``learner_snapshot_s``, ``worker_snapshot_s`` over the run's time; 17 MB for the joint
  head, 0.4 MB for the factored one).

The throughput is the smallest of the three (Amdahl: the serial learner bounds it however
many workers run). The stage costs are fitted on the ``--fit-workers`` point of each
configuration on the cores it ran on; the model then predicts the 1- and 2-worker points,
which are compared with their measured steady rates (``steady_transitions_per_s``). For
16 and 64 cores it places C - 1 workers (one core for the learner) and says which bound
binds first. The exit status is 1 when a checked point is off by more than 20 %.
"""

import argparse
import json
import sys


def costs(p):
    """Per-transition seconds of each stage of one measured point."""
    n = max(p["transitions"], 1)
    stages = {
        "simulate": p["worker_sim_s"] / n,
        "act": p["worker_act_s"] / n,
        "mask": p["worker_mask_s"] / n,
        "publish": p["worker_send_s"] / n,
    }
    loop = p["worker_busy_s"] / n
    stages["other"] = max(loop - sum(stages.values()), 0.0)
    t = max(p["elapsed_s"], 1e-9)
    snap = (p.get("learner_snapshot_s", 0.0) / t, p.get("worker_snapshot_s", 0.0) / t / p["workers"])
    return stages, loop, p["learner_take_s"] / n, snap


def predict(loop, take, learn, snap, workers, cores):
    """Transitions/s and the binding bound (`snap`: the cores the learner's snapshots and
    each worker's take of them keep busy)."""
    busy = min(snap[0] + workers * snap[1], cores)
    bounds = {
        "workers": workers / loop,
        "learner": 1.0 / (take + learn),
        "cores": (cores - busy) / (loop + take + learn),
    }
    which = min(bounds, key=bounds.get)
    return bounds[which], which


def us(x):
    return f"{1e6 * x:.2f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pipeline")
    ap.add_argument("--learner")
    ap.add_argument("--cores", default="2,16,64")
    ap.add_argument("--replay-ratio", type=float, default=0.5)
    ap.add_argument("--fit-workers", type=int, default=1)
    ap.add_argument("--heads", default="factored,joint")
    a = ap.parse_args()
    heads_wanted = a.heads.split(",")
    bench = json.load(open(a.pipeline))
    machine = bench.get("cores", 2)
    cores = [int(c) for c in a.cores.split(",")]
    u = {}
    if a.learner:
        lb = json.load(open(a.learner))
        for head, key in (("joint", "batch_64"), ("factored", "factored_batch_64")):
            if key in lb:
                u[head] = 1e-3 * lb[key]["ms_per_update"]
    points = [p for p in bench.get("end_to_end", []) if p["head"] in heads_wanted]
    configs = sorted({(p["algo"], p["head"], p["mode"]) for p in points})
    worst = 0.0
    print(f"Fitted on {machine} cores; stage costs in µs per transition.\n")
    print("| algorithm | head | mode | simulate | act | mask | publish | other | worker loop | learner take | snapshots, cores (learner + per worker) |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    fitted = {}
    for c in configs:
        pts = {p["workers"]: p for p in points if (p["algo"], p["head"], p["mode"]) == c}
        if a.fit_workers not in pts:
            continue
        stages, loop, take, snap = costs(pts[a.fit_workers])
        fitted[c] = (loop, take, snap, pts)
        print(f"| {c[0]} | {c[1]} | {c[2]} | " + " | ".join(us(stages[k]) for k in
              ("simulate", "act", "mask", "publish", "other")) + f" | {us(loop)} | {us(take)} | {snap[0]:.3f} + {snap[1]:.3f} |")
    print(f"\nThe check: predicted against measured steady transitions/s on {machine} cores "
          "(learning off, as `bench pipeline` runs).\n")
    print("| algorithm | head | mode | workers | predicted | bound | measured | error |")
    print("|---|---|---|---:|---:|---|---:|---:|")
    for c, (loop, take, snap, pts) in fitted.items():
        for n in sorted(pts):
            x, which = predict(loop, take, 0.0, snap, n, machine)
            m = pts[n]["steady_transitions_per_s"]
            err = x / m - 1.0
            worst = max(worst, abs(err))
            print(f"| {c[0]} | {c[1]} | {c[2]} | {n} | {x:,.0f} | {which} | {m:,.0f} | {100 * err:+.1f} % |")
    print(f"\nLargest error: {100 * worst:.1f} %.\n")
    heads = [("learning off", None)] + [(f"training, {h} head, {a.replay_ratio} updates per "
                                         f"transition at {1e3 * u[h]:.2f} ms", h) for h in u]
    print("Predicted transitions/s with C - 1 workers (a core for the learner), and the bound "
          "that binds:\n")
    print("| algorithm | head | mode | regime | " + " | ".join(f"{c} cores" for c in cores) + " |")
    print("|---|---|---|---|" + "---:|" * len(cores))
    for c, (loop, take, snap, _) in fitted.items():
        for label, h in heads:
            if h is not None and h != c[1]:
                continue
            learn = 0.0 if h is None else a.replay_ratio * u[h]
            cells = []
            for k in cores:
                x, which = predict(loop, take, learn, snap, max(k - 1, 1), k)
                cells.append(f"{x:,.0f} ({which})")
            print(f"| {c[0]} | {c[1]} | {c[2]} | {label} | " + " | ".join(cells) + " |")
    return 0 if worst <= 0.2 else 1


if __name__ == "__main__":
    sys.exit(main())
