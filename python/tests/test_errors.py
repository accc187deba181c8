"""Bad input raises ValueError / KeyError with the CLI's message, never a panic."""

from __future__ import annotations

import numpy as np
import pytest

import hvacrl


@pytest.fixture(scope="module")
def env():
    e = hvacrl.Office7Env()
    e.reset(seed=0)
    return e


def _cli_error(cli, *args):
    p = cli.run(*args, check=False)
    assert p.returncode != 0
    return p.stderr


def test_a_bad_day_names_the_day_as_the_cli_does(cli, env):
    with pytest.raises(ValueError) as e:
        env.reset(options={"day": "2021-13-40"})
    assert str(e.value).startswith('day "2021-13-40": ')
    assert str(e.value).removeprefix("day ") in _cli_error(cli, "sim", "--day", "2021-13-40")
    with pytest.raises(ValueError) as e:
        env.reset(options={"day": "2021-09-01"})
    assert "2021-09-01 is not in the record; available days: 2021-08-07" in str(e.value)
    assert str(e.value) in _cli_error(cli, "sim", "--day", "2021-09-01")
    with pytest.raises(ValueError, match='days = "someday"'):
        hvacrl.Office7Env(days="someday")
    with pytest.raises(KeyError, match="the only option is 'day'"):
        env.reset(options={"date": "2021-08-10"})


def test_a_bad_task_is_the_clis_message(cli):
    with pytest.raises(ValueError) as e:
        hvacrl.Office7Env(task="comfort-only")
    assert "comfort-only" in str(e.value)
    assert str(e.value) in _cli_error(cli, "--task-preset", "comfort-only", "sim")


def test_config_keys_and_values(cli, tmp_path):
    with pytest.raises(KeyError) as e:
        hvacrl.Office7Env(config={"reward": {"lambda_q": 1.0}})
    assert "lambda_q" in str(e.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("[reward]\nlambda_q = 1.0\n")
    with pytest.raises(KeyError) as e:
        hvacrl.Office7Env(config=str(bad))
    assert e.value.args[0] in _cli_error(cli, "--config", str(bad), "sim")
    with pytest.raises(ValueError, match="dqn.gamma"):
        hvacrl.Office7Env(config={"dqn": {"gamma": 1.5}})
    with pytest.raises(OSError, match="nope.toml"):
        hvacrl.Office7Env(config=str(tmp_path / "nope.toml"))
    with pytest.raises(ValueError, match="mask_service.source"):
        hvacrl.Office7Env(mask="oracle")


@pytest.mark.parametrize(
    "action, message",
    [
        (np.array([0, 0, 4, 0, 0, 0, 0]), r"action\[2\] = 4 is out of range"),
        (np.array([0, 0, 0, -1, 0, 0, 0]), r"action\[3\] = -1 is out of range"),
        (np.array([0.0, np.nan, 0, 0, 0, 0, 0]), r"action\[1\] is NaN"),
        ([0, 0, 0, 0, 0, 0, 1.5], r"action\[6\] = 1.5 is out of range"),
        ([0, 0, 0], "action has 3 elements"),
        ("high", "expected 7 fan levels"),
    ],
)
def test_a_bad_action_is_refused_by_name(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_other_bad_input(env):
    with pytest.raises(ValueError, match="seed = -1 is out of range"):
        env.reset(seed=-1)
    with pytest.raises(ValueError, match="joint index 16384 is out of range"):
        hvacrl.joint_levels(16384)
    with pytest.raises(ValueError, match="render_mode"):
        hvacrl.Office7Env(render_mode="human")
    with pytest.raises(RuntimeError, match="reset"):
        hvacrl.Office7Env().step(np.zeros(7, dtype=np.int64))
    with pytest.raises(OSError, match="missing.bin"):
        hvacrl.read_labels("missing.bin")


def test_a_bad_spin_setting_is_refused_by_name(monkeypatch):
    monkeypatch.setenv("HVACRL_SPIN_US", "fifty")
    with pytest.raises(ValueError, match=r'HVACRL_SPIN_US = "fifty": expected whole microseconds'):
        hvacrl.VectorEnv(2)
    monkeypatch.setenv("HVACRL_SPIN_US", "20")
    assert hvacrl.VectorEnv(2).num_envs == 2
