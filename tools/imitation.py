#!/usr/bin/env python3
"""How well a learner imitates its teacher: its greedy action against the teacher's labels.

    tools/imitation.py RUN_DIR/ALGO-sSEED [--policy policy|online]

Reads the learner's ``checkpoint.safetensors`` (the factored head: V, 7 x 4 utilities, the
shared "any fan on" term) and its ``demos.bin`` (the teacher's decisions as the transitions' actions, the
replay file format of ``learner/src/replay``), and prints the share of labelled states whose
greedy joint action equals the teacher's, the share of FCU decisions that agree, and both
for the first half of the demonstrations (the teacher's own episodes and early labels)
against the second. Full masks (plain DQN); a masked learner's masks are read from the
transitions. Needs numpy and safetensors (pip).
"""

import argparse
import pathlib
import struct
import sys

import numpy as np
from safetensors.numpy import load_file

N_ZONES, N_LEVELS = 7, 4
HEADER_BYTES = 4096


def transitions(path, obs_dim):
    raw = path.read_bytes()
    if raw[:8] != b"HVACRLRB":
        sys.exit(f"{path}: not a replay file")
    slot = struct.unpack_from("<I", raw, 12)[0]
    capacity, block_len, blocks = struct.unpack_from("<QQQ", raw, 24)
    data = struct.unpack_from("<Q", raw, 48)[0]
    if slot != 2 * obs_dim * 4 + 80:
        sys.exit(f"{path}: slots of {slot} bytes, not the {2 * obs_dim * 4 + 80} of this network")
    n = (len(raw) - data) // slot
    a = np.frombuffer(raw, dtype=np.uint8, count=n * slot, offset=data).reshape(n, slot)
    obs = a[:, : obs_dim * 4].copy().view(np.float32)
    o = 2 * obs_dim * 4
    mask = a[:, o + 4 : o + 8].copy().view(np.uint32)[:, 0]
    # demos.bin keeps the teacher's decision as the transition's action.
    label = a[:, o + 20 : o + 22].copy().view(np.uint16)[:, 0]
    keep = (a[:, : obs_dim * 4] != 0).any(axis=1)  # slots never written are zero
    return obs[keep], label[keep].astype(np.int64), mask[keep]


def forward(t, prefix, norm, obs):
    x = (obs - norm[0]) * norm[1]
    x[~np.isfinite(x)] = 0.0
    k = 0
    while f"{prefix}.{k}.weight" in t:
        x = x @ t[f"{prefix}.{k}.weight"].T + t[f"{prefix}.{k}.bias"]
        k += 1
        if f"{prefix}.{k}.weight" in t:
            x = np.maximum(x, 0.0)
    return x


def greedy_levels(out, mask):
    """The factored head's exact max inside a Cartesian mask, per row: levels (n, 7)."""
    n = out.shape[0]
    u = out[:, 1 : 1 + N_ZONES * N_LEVELS].reshape(n, N_ZONES, N_LEVELS)
    shared = out[:, -1]
    allowed = np.array([[(m >> (4 * z + l)) & 1 for z in range(N_ZONES) for l in range(N_LEVELS)]
                        for m in mask], dtype=bool).reshape(n, N_ZONES, N_LEVELS)
    um = np.where(allowed, u, -np.inf)
    best = um.argmax(axis=2)
    total = um.max(axis=2).sum(axis=1)
    any_on = (best > 0).any(axis=1)
    # Every zone's best level off: the best single change to a fan-on level, or all off.
    on_u = um[:, :, 1:]
    gain = on_u.max(axis=2) - um[:, :, 0]
    swap_zone = gain.argmax(axis=1)
    swap_value = total + gain.max(axis=1) + shared
    levels = best.copy()
    for i in np.where(~any_on & (swap_value > total))[0]:
        z = swap_zone[i]
        levels[i, z] = 1 + on_u[i, z].argmax()
    return levels


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dir", type=pathlib.Path)
    p.add_argument("--policy", default="policy", choices=["policy", "online"])
    args = p.parse_args()
    t = load_file(args.dir / "checkpoint.safetensors")
    norm = (t["online.norm.mean"], t["online.norm.inv_std"])
    obs_dim = norm[0].shape[0]
    obs, label, mask = transitions(args.dir / "demos.bin", obs_dim)
    if len(label) == 0:
        sys.exit(f"{args.dir}/demos.bin: no labelled transitions")
    levels = greedy_levels(forward(t, args.policy, norm, obs), mask)
    teacher = np.stack([(label >> (2 * z)) & 3 for z in range(N_ZONES)], axis=1)
    agree = levels == teacher
    half = len(label) // 2
    print(f"{args.dir}: {len(label)} labelled states, network {args.policy}")
    for name, rows in [("all", slice(None)), ("first half", slice(0, half)),
                       ("second half", slice(half, None))]:
        a = agree[rows]
        print(f"  {name:12s} joint action {a.all(axis=1).mean():6.1%}  FCU decisions {a.mean():6.1%}")
    print("  per FCU      " + "  ".join(f"{v:5.1%}" for v in agree.mean(axis=0)))
    print("  teacher levels " + " ".join(f"{l}:{(teacher == l).mean():.1%}" for l in range(N_LEVELS)))
    print("  learner levels " + " ".join(f"{l}:{(levels == l).mean():.1%}" for l in range(N_LEVELS)))


if __name__ == "__main__":
    main()
