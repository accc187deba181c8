"""Office7Env: the Gymnasium contract, determinism, and the CLI's episodes."""

from __future__ import annotations

import pathlib
import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hvacrl

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_version_and_schema_fingerprint_are_the_crates():
    cargo = (REPO / "Cargo.toml").read_text()
    version = re.search(r'\[workspace\.package\]\s*version = "([^"]+)"', cargo).group(1)
    assert hvacrl.__version__ == version
    assert isinstance(hvacrl.SCHEMA_FINGERPRINT, int) and hvacrl.SCHEMA_FINGERPRINT > 0
    blocks = sum(n for _, _, n in hvacrl.WINDOW_BLOCKS)
    assert hvacrl.OBS_DIM == hvacrl.STEP_DIM * hvacrl.WINDOW + blocks
    assert [name for name, _, _ in hvacrl.WINDOW_BLOCKS] == ["mass_estimate", "forecast"]
    assert sum(n for _, _, n in hvacrl.STEP_FIELDS) == hvacrl.STEP_DIM
    assert "hvac" in hvacrl.TASK_PRESETS and "paper" in hvacrl.TASK_PRESETS


def test_gymnasium_env_checker_passes(recwarn):
    check_env(hvacrl.Office7Env(), skip_render_check=True)
    check_env(gym.make("hvacrl/Office7-v0", task="paper").unwrapped, skip_render_check=True)
    # No warning about the spaces (bounded Box, MultiDiscrete) or the reset/step contract.
    assert not [w for w in recwarn.list if "WARN" in str(w.message)], [
        str(w.message) for w in recwarn.list
    ]


def test_spaces_and_info():
    env = gym.make("hvacrl/Office7-v0", days="heldout", mask="full")
    assert env.observation_space.shape == (hvacrl.OBS_DIM,)
    assert env.action_space == gym.spaces.MultiDiscrete([4] * 7)
    obs, info = env.reset(seed=3)
    assert info["day"] in env.unwrapped.split[1]
    assert info["minute"] == 9 * 60
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(np.full(7, 2))
    assert env.observation_space.contains(obs)
    for key in ("ppd", "abs_pmv", "zone_temp_c", "occupancy", "levels"):
        assert info[key].shape == (7,), key
    assert list(info["levels"]) == [2] * 7
    assert set(info["power_kw"]) == {"fans", "pump", "plant", "total"}
    p = info["power_kw"]
    assert p["total"] == pytest.approx(p["fans"] + p["pump"] + p["plant"])
    assert info["minute"] == 9 * 60 + 5
    # PPD per zone from PMV per zone (ISO 7730), and the mean is occupancy-weighted.
    pmv = info["abs_pmv"]
    assert np.allclose(info["ppd"], 100 - 95 * np.exp(-0.03353 * pmv**4 - 0.2179 * pmv**2))
    occ = info["occupancy"]
    if occ.sum() > 0:
        assert info["ppd_mean"] == pytest.approx((occ * info["ppd"]).sum() / occ.sum())


def _rollout(env, seed, actions, day=None):
    options = {"day": day} if day else None
    obs, info = env.reset(seed=seed, options=options)
    seen = [obs]
    rewards = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        seen.append(obs)
        rewards.append(r)
        if term or trunc:
            obs, info = env.reset()
            seen.append(obs)
    return np.array(seen), np.array(rewards)


def test_deterministic_for_a_seed():
    actions = np.random.default_rng(0).integers(0, 4, size=(300, 7))
    # Noise on the start temperatures, so the seed matters.
    cfg = {"episodes": {"initial_temp_noise_c": 0.5}}
    a = _rollout(hvacrl.Office7Env(config=cfg), 7, actions)
    b = _rollout(hvacrl.Office7Env(config=cfg), 7, actions)
    c = _rollout(hvacrl.Office7Env(config=cfg), 8, actions)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0][0], c[0][0])


def test_terminated_at_the_day_end_or_truncated_per_the_config():
    for cfg, terminated in ((None, True), ({"episodes": {"terminal_at_end": False}}, False)):
        env = hvacrl.Office7Env(config=cfg)
        env.reset(seed=0)
        for k in range(env.steps_per_episode):
            _, _, term, trunc, info = env.step(np.zeros(7, dtype=np.int64))
            last = k == env.steps_per_episode - 1
            assert (term, trunc) == ((terminated and last), (not terminated and last))
        assert info["minute"] == 19 * 60
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(7, dtype=np.int64))


def _python_episode(env, day, seed, policy):
    env.reset(seed=seed, options={"day": day})
    total = 0.0
    steps = 0
    while True:
        if policy == "record":
            a = env.record_action()
        elif policy == "off":
            a = np.zeros(7, dtype=np.int64)
        else:
            a = np.full(7, 3, dtype=np.int64)
        _, r, term, trunc, _ = env.step(a)
        total += r
        steps += 1
        if term or trunc:
            return steps, total


@pytest.mark.parametrize("task", ["hvac", "paper"])
def test_an_episode_gives_exactly_the_reward_hvacrl_sim_prints(cli, task):
    env = hvacrl.Office7Env(task=task)
    for day, seed, policy in (
        ("2021-08-10", 0, "record"),
        ("2021-08-17", 5, "record"),
        ("2021-08-12", 1, "off"),
        ("2021-08-20", 2, "high"),
    ):
        want = cli.json(
            "sim", "--day", day, "--policy", policy, "--seed", str(seed), "--task-preset", task
        )
        steps, total = _python_episode(env, day, seed, policy)
        assert steps == want["steps"]
        assert total == want["total_reward"], (day, seed, policy)


def test_the_seed_reaches_the_start_temperature_noise_as_in_the_cli(cli, tmp_path):
    cfg = tmp_path / "noise.toml"
    cfg.write_text("[episodes]\ninitial_temp_noise_c = 0.7\n")
    env = hvacrl.Office7Env(config=str(cfg))
    for seed in (0, 11):
        want = cli.json(
            "--config", str(cfg), "sim", "--day", "2021-08-11", "--policy", "record",
            "--seed", str(seed),
        )
        _, total = _python_episode(env, "2021-08-11", seed, "record")
        assert total == want["total_reward"]


def test_unseeded_resets_draw_from_the_pool():
    env = hvacrl.Office7Env(days=["2021-08-12", "2021-08-17"])
    env.reset(seed=1)
    days = {env.reset()[1]["day"] for _ in range(20)}
    assert days == {"2021-08-12", "2021-08-17"}
    assert env.pool == ["2021-08-12", "2021-08-17"]
