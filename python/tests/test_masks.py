"""Masks: the CLI's sources, in MaskablePPO's form and the joint form."""

from __future__ import annotations

import numpy as np
import pytest

import hvacrl


def test_flat_mask_is_maskable_ppos_multidiscrete_form():
    env = hvacrl.Office7Env(mask="knn")
    env.reset(seed=0, options={"day": "2021-08-12"})
    m = env.action_masks()
    assert m.dtype == np.bool_ and m.shape == (28,)
    # Every FCU keeps at least one level.
    assert m.reshape(7, 4).any(axis=1).all()
    assert np.array_equal(m, env.masks_for(env.unwrapped._core.obs()[None, :])[0])


def test_joint_mask_is_the_product_of_the_per_fcu_sets():
    env = hvacrl.Office7Env(mask="knn")
    env.reset(seed=0, options={"day": "2021-08-17"})
    for _ in range(30):
        env.step(env.record_action())
    flat = env.action_masks().reshape(7, 4)
    joint = env.action_masks_joint()
    assert joint.shape == (16384,) and joint.dtype == np.bool_
    assert joint.sum() == np.prod(flat.sum(axis=1))
    for i in np.random.default_rng(1).integers(0, 16384, size=500):
        levels = hvacrl.joint_levels(int(i))
        assert hvacrl.joint_index(levels) == i
        assert joint[i] == all(flat[z, levels[z]] for z in range(7))


def test_full_and_fixed_sources():
    env = hvacrl.Office7Env(mask="full")
    env.reset(seed=0)
    assert env.action_masks().all()
    env = hvacrl.Office7Env(
        mask="fixed", config={"mask_service": {"fixed_zone_sets": [1, 3, 15, 8, 1, 1, 12]}}
    )
    env.reset(seed=0)
    m = env.action_masks().reshape(7, 4)
    assert m[0].tolist() == [True, False, False, False]
    assert m[6].tolist() == [False, False, True, True]


def test_knn_masks_equal_the_clis_labels_on_the_held_out_states(labels):
    env = hvacrl.Office7Env(mask="knn")
    held = [i for i, s in enumerate(labels["split"]) if s == "test"]
    assert len(held) > 100
    assert {labels["date"][i] for i in held} == set(env.split[1])
    got = env.masks_for(labels["window"][held])
    assert np.array_equal(got, labels["mask"][held])


def test_language_model_masks_equal_hvacrl_llm_generate(cli, labels):
    env = hvacrl.Office7Env(mask="llm")
    picks = [(d, s) for d, s in (("2021-08-12", 10), ("2021-08-17", 60), ("2021-08-20", 100))]
    for day, step in picks:
        i = next(
            k for k, (d, s) in enumerate(zip(labels["date"], labels["step"])) if (d, s) == (day, step)
        )
        want = cli.json("llm", "generate", "--day", day, "--step", str(step))
        text = want["inspection"]["constrained_text"]
        got = env.masks_for(labels["window"][i : i + 1])[0]
        assert np.array_equal(got, hvacrl.parse_mask(text)), (day, step, text)


def test_a_malformed_model_output_is_refused_with_the_parsers_message():
    with pytest.raises(ValueError, match="FCU"):
        hvacrl.parse_mask('{"FCU_1": [0]}')


def test_the_joint_discrete_wrapper_steps_and_masks_the_16384_way_form():
    env = hvacrl.JointDiscrete(hvacrl.Office7Env(mask="knn"))
    plain = hvacrl.Office7Env(mask="knn")
    assert env.action_space.n == 16384
    env.reset(seed=4, options={"day": "2021-08-12"})
    plain.reset(seed=4, options={"day": "2021-08-12"})
    for i in (0, 16383, 1234, 777):
        a, *_ = env.step(i)
        b, *_ = plain.step(hvacrl.joint_levels(i))
        assert np.array_equal(a, b)
    m = env.action_masks()
    assert m.shape == (16384,) and m.sum() == np.prod(plain.action_masks().reshape(7, 4).sum(1))
    with pytest.raises(ValueError, match="joint index"):
        env.step(16384)


# A short planner so that labelling the training days takes seconds in a test build.
_QUICK_PLANNER = {"mpc": {"horizon_steps": 6, "block_steps": 3, "sweeps": 1}}


def test_planner_masks_keep_the_planners_own_actions(cli, tmp_path):
    """`mask="planner"` serves the planner source over the file `labels build --from
    planner` wrote: each labelled state is among its own nearest neighbours, so the
    planner's action there lies inside the mask the environment serves for it."""
    import json

    cfg = tmp_path / "quick.toml"
    cfg.write_text(
        "[mpc]\nhorizon_steps = 6\nblock_steps = 3\nsweeps = 1\n[planner_labels]\nstarts = 1\n"
    )
    out = tmp_path / "planner"
    cli.run("--config", str(cfg), "labels", "build", "--from", "planner", "--out", str(out))
    lines = (out / "planner-labels.jsonl").read_text().splitlines()
    header = json.loads(lines[0])
    assert header["format"] == "hvacrl-planner-labels" and header["version"] == 1
    states = [json.loads(l) for l in lines[1:]]
    assert {s["date"] for s in states} == set(header["days"])
    config = {
        **_QUICK_PLANNER,
        "planner_labels": {"starts": 1, "file": str(out / "planner-labels.jsonl")},
    }
    env = hvacrl.Office7Env(mask="planner", config=config)
    picks = states[::37]
    masks = env.masks_for(np.array([s["window"] for s in picks], dtype=np.float32))
    for s, m in zip(picks, masks):
        sets = m.reshape(7, 4)
        assert all(sets[z, s["action"][z]] for z in range(7)), (s["date"], s["step"])
    # The masks restrict: on average well under every action.
    assert masks.mean() < 0.9


def test_a_planner_file_for_another_reward_is_refused(cli, tmp_path):
    cfg = tmp_path / "quick.toml"
    cfg.write_text(
        "[mpc]\nhorizon_steps = 6\nblock_steps = 3\nsweeps = 1\n[planner_labels]\nstarts = 1\n"
    )
    out = tmp_path / "planner"
    cli.run("--config", str(cfg), "labels", "build", "--from", "planner", "--out", str(out))
    env = hvacrl.Office7Env(
        mask="planner",
        task="paper",
        config={"planner_labels": {"file": str(out / "planner-labels.jsonl")}},
    )
    # The task preset differs first (and with it the reward): refused by the header line.
    with pytest.raises(Exception, match=r"line 1: labelled under another \[task\]"):
        env.reset(seed=0)
        env.action_masks()
