#!/usr/bin/env python3
"""Tables of the teacher's ablation and the learner against its teacher, read from runs.

    tools/teacher_table.py [--runs-dir runs] LABEL=RUN[:ALGO] ...
    tools/teacher_table.py [--runs-dir runs] --pair RUN_A[:ALGO] RUN_B[:ALGO]
    tools/teacher_table.py [--runs-dir runs] --per-fold RUN[:ALGO]

For each LABEL=RUN it reads RUN's report (``runs/RUN/report/overall.csv``, ``paired.csv``
and ``vs_teacher.csv``, written by ``hvacrl train`` or ``hvacrl report``) and prints one
Markdown row for ALGO (default ``dqn``): mean PPD, energy, episode reward, normalised
score with its interval, the paired difference to the best baseline and to the forecast
planner, and the decision time; then the planners' rows of the first run. Every number is
the report's own; nothing is computed here but the formatting, except for ``--pair`` and
``--per-fold``, which read the run's episodes (``results/episodes.json``): the mean paired
difference per start (training seeds averaged) with its Student-t interval, and per fold
the learner against its teacher and the oracle, with the normalised score (0 = tuned rule,
1 = mpc-oracle) of the fold's mean rewards.
"""

import argparse
import csv
import json
import math
import pathlib
import sys

# Two-sided 97.5 % quantiles of Student's t, df 1..30 (the report's own table).
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042]


def t975(df):
    return T975[df - 1] if df <= 30 else (2.0 if df <= 120 else 1.96)


def per_start(runs_dir, spec):
    run, _, algo = spec.partition(":")
    algo = algo or "dqn"
    path = pathlib.Path(runs_dir) / run / "results" / "episodes.json"
    try:
        eps = json.loads(path.read_text())
    except OSError as e:
        sys.exit(f"{spec}: {e}")
    sums = {}
    for e in eps:
        if e["algo"] == algo:
            k = (e.get("fold", 0), e["day"], e["eval_seed"])
            s, n = sums.get(k, (0.0, 0))
            sums[k] = (s + e["reward"], n + 1)
    if not sums:
        sys.exit(f"{spec}: no {algo!r} episodes in {path}")
    return {k: s / n for k, (s, n) in sums.items()}


def pair(runs_dir, a, b):
    ra, rb = per_start(runs_dir, a), per_start(runs_dir, b)
    d = [ra[k] - rb[k] for k in ra if k in rb]
    if len(d) < 2:
        sys.exit(f"{a} and {b} share {len(d)} starts; at least 2 are needed")
    m, h = interval(d)
    print(f"{a} − {b}: {m:+.1f} [{m - h:+.1f}, {m + h:+.1f}] reward/day over {len(d)} starts")


def interval(d):
    m = sum(d) / len(d)
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
    return m, t975(len(d) - 1) * sd / math.sqrt(len(d))


def per_fold(runs_dir, spec):
    run, _, algo = spec.partition(":")
    algo = algo or "dqn"
    by = {name: per_start(runs_dir, f"{run}:{name}")
          for name in (algo, "mpc-forecast", "mpc-oracle", "tuned-rule")}
    folds = sorted({k[0] for k in by[algo]})
    print(f"| fold | {algo} reward | mpc-forecast | mpc-oracle | tuned rule | {algo} score "
          f"| mpc-forecast score | {algo} − mpc-forecast [95 %] |")
    print("| --- " * 8 + "|")
    for f in folds:
        keys = [k for k in by[algo] if k[0] == f and all(k in v for v in by.values())]
        mean = {n: sum(v[k] for k in keys) / len(keys) for n, v in by.items()}
        span = mean["mpc-oracle"] - mean["tuned-rule"]
        score = {n: (mean[n] - mean["tuned-rule"]) / span for n in (algo, "mpc-forecast")}
        m, h = interval([by[algo][k] - by["mpc-forecast"][k] for k in keys])
        print(f"| {f} | {mean[algo]:.1f} | {mean['mpc-forecast']:.1f} | {mean['mpc-oracle']:.1f} "
              f"| {mean['tuned-rule']:.1f} | {score[algo]:.2f} | {score['mpc-forecast']:.2f} "
              f"| {m:+.1f} [{m - h:+.1f}, {m + h:+.1f}] |")


def rows(path):
    with open(path, newline="") as f:
        return {r["algo"]: r for r in csv.DictReader(f)}


def cell(r, key, fmt):
    v = r.get(key, "")
    return fmt.format(float(v)) if v not in ("", "NaN", "nan") else "—"


def diff(r):
    if r is None:
        return "—"
    return "{:+.1f} [{:+.1f}, {:+.1f}]".format(
        float(r["reward_diff"]), float(r["reward_diff_ci95_lo"]), float(r["reward_diff_ci95_hi"])
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--pair", nargs=2, metavar="RUN[:ALGO]")
    ap.add_argument("--per-fold", metavar="RUN[:ALGO]")
    ap.add_argument("specs", nargs="*", metavar="LABEL=RUN[:ALGO]")
    a = ap.parse_args()
    if a.pair:
        pair(a.runs_dir, *a.pair)
        return
    if a.per_fold:
        per_fold(a.runs_dir, a.per_fold)
        return
    if not a.specs:
        ap.error("give LABEL=RUN[:ALGO] specs, --pair A B or --per-fold RUN")
    head = ("| variant | run | mean PPD (%) | energy (kWh/day) | episode reward | score [95 %] "
            "| vs tuned rule | vs mpc-forecast | ms / decision |")
    print(head)
    print("| --- " * (head.count("|") - 1) + "|")
    first = None
    for spec in a.specs:
        if "=" not in spec:
            sys.exit(f"{spec!r}: expected LABEL=RUN[:ALGO]")
        label, rest = spec.rsplit("=", 1)
        run, _, algo = rest.partition(":")
        algo = algo or "dqn"
        rep = pathlib.Path(a.runs_dir) / run / "report"
        try:
            overall = rows(rep / "overall.csv")
            paired = rows(rep / "paired.csv")
            teacher = rows(rep / "vs_teacher.csv") if (rep / "vs_teacher.csv").exists() else {}
        except OSError as e:
            sys.exit(f"{run}: {e} (run `hvacrl report --run {run}` first)")
        if algo not in overall:
            sys.exit(f"{run}: no {algo!r} row in {rep / 'overall.csv'}")
        first = first or (run, overall, teacher)
        r = overall[algo]
        score = "{} [{}, {}]".format(
            cell(r, "score", "{:.2f}"), cell(r, "score_ci95_lo", "{:.2f}"), cell(r, "score_ci95_hi", "{:.2f}")
        )
        print(f"| {label} | `{run}` | {cell(r, 'mean_ppd_pct', '{:.2f}')} | "
              f"{cell(r, 'energy_kwh_per_day', '{:.1f}')} | {cell(r, 'episode_reward', '{:.1f}')} | "
              f"{score} | {diff(paired.get(algo))} | {diff(teacher.get(algo))} | "
              f"{cell(r, 'decision_ms', '{:.3f}')} |")
    run, overall, teacher = first
    for algo in ("tuned-rule", "mpc-forecast", "mpc-forecast-observed", "mpc-oracle"):
        r = overall.get(algo)
        if r is None:
            continue
        score = "{} [{}, {}]".format(
            cell(r, "score", "{:.2f}"), cell(r, "score_ci95_lo", "{:.2f}"), cell(r, "score_ci95_hi", "{:.2f}")
        )
        print(f"| *{algo}* | `{run}` | {cell(r, 'mean_ppd_pct', '{:.2f}')} | "
              f"{cell(r, 'energy_kwh_per_day', '{:.1f}')} | {cell(r, 'episode_reward', '{:.1f}')} | "
              f"{score} | | {diff(teacher.get(algo))} | {cell(r, 'decision_ms', '{:.3f}')} |")


if __name__ == "__main__":
    main()
