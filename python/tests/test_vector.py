"""VectorEnv: n single environments, stepped in Rust."""

from __future__ import annotations

import gc
import os

import numpy as np
import pytest

import hvacrl


# (environments, threads, copy): two threads on blocks of 1 and 2, and three on blocks of
# 2, 3 and 3 (more threads than CI's two cores: they steal each other's environments
# whenever one of them is descheduled). CI sets RAYON_NUM_THREADS=1 for everything else.
@pytest.mark.parametrize("n,threads,copy", [(3, 2, True), (8, 3, False)])
def test_the_vector_env_equals_n_single_envs(monkeypatch, n, threads, copy):
    steps = 260  # past two episode ends, through the autoreset
    monkeypatch.setenv("RAYON_NUM_THREADS", str(threads))
    cfg = {"episodes": {"initial_temp_noise_c": 0.3}}
    vec = hvacrl.VectorEnv(n, config=cfg, copy=copy)
    assert vec._core.threads == threads
    singles = [hvacrl.Office7Env(config=cfg) for _ in range(n)]
    obs, info = vec.reset(seed=40)
    want = np.stack([e.reset(seed=40 + i)[0] for i, e in enumerate(singles)])
    assert np.array_equal(obs, want)
    actions = np.random.default_rng(2).integers(0, 4, size=(steps, n, 7))
    need_reset = [False] * n
    for t in range(steps):
        obs, rew, term, trunc, info = vec.step(actions[t])
        for i, e in enumerate(singles):
            if need_reset[i]:
                o, _ = e.reset()
                r, te, tr = 0.0, False, False
                need_reset[i] = False
            else:
                o, r, te, tr, inf = e.step(actions[t, i])
                need_reset[i] = te or tr
                assert np.array_equal(info["ppd"][i], inf["ppd"])
                assert info["power_kw"][i].tolist() == [
                    inf["power_kw"][k] for k in ("fans", "pump", "plant", "total")
                ]
                assert info["minute"][i] == inf["minute"]
            assert np.array_equal(obs[i], o), (t, i)
            assert rew[i] == r and term[i] == te and trunc[i] == tr, (t, i)
            assert vec.dates[info["day"][i]] == e.day


def test_spaces_masks_and_copies():
    vec = hvacrl.VectorEnv(4, mask="knn")
    assert vec.observation_space.shape == (4, hvacrl.OBS_DIM)
    assert vec.action_space.shape == (4, 7)
    obs, _ = vec.reset(seed=0)
    assert vec.observation_space.contains(obs)
    m = vec.action_masks()
    assert m.shape == (4, 28) and m.dtype == np.bool_
    single = hvacrl.Office7Env(mask="knn")
    single.reset(seed=2)
    assert np.array_equal(m[2], single.action_masks())
    a, *_ = vec.step(np.zeros((4, 7), dtype=np.int64))
    b, *_ = vec.step(np.zeros((4, 7), dtype=np.int64))
    assert not np.array_equal(a, b)  # copies: the first result was not overwritten
    shared = hvacrl.VectorEnv(2, copy=False)
    o1, _ = shared.reset(seed=0)
    o2, *_ = shared.step(np.zeros((2, 7), dtype=np.int64))
    assert o1 is o2  # no copy: the arrays Rust writes
    fresh = hvacrl.VectorEnv(2)
    o3, i3 = fresh.reset(seed=0)
    o4, _, _, _, i4 = fresh.step(np.zeros((2, 7), dtype=np.int64))
    assert o3 is not o4 and i3["minute"] is not i4["minute"]
    assert not np.array_equal(o3, o4)  # the reset's observation was not overwritten
    assert o4.flags.writeable and o4.flags.c_contiguous and o4.flags.owndata


def test_step_before_reset_is_refused():
    for vec in (hvacrl.VectorEnv(2), hvacrl._hvacrl.VecCore(2)):
        with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
            vec.step(np.zeros((2, 7), dtype=np.int64))


def test_bad_actions_are_refused_by_row_and_element():
    vec = hvacrl.VectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions\[1\]\[3\] = 4"):
        vec.step(np.array([[0] * 7, [0, 0, 0, 4, 0, 0, 0]]))
    with pytest.raises(ValueError, match=r"actions\[0\]\[0\] is NaN"):
        vec.step(np.array([[np.nan] + [0] * 6, [0] * 7]))
    with pytest.raises(ValueError, match="one per environment"):
        vec.step(np.zeros((3, 7), dtype=np.int64))
    with pytest.raises(ValueError, match="num_envs = 0"):
        hvacrl.VectorEnv(0)


def test_make_vec_gives_the_rust_vector_env():
    import gymnasium as gym

    vec = gym.make_vec(
        "hvacrl/Office7-v0", num_envs=3, vectorization_mode="vector_entry_point", task="paper"
    )
    assert isinstance(vec, hvacrl.VectorEnv) and vec.num_envs == 3
    obs, _ = vec.reset(seed=5)
    single = hvacrl.Office7Env(task="paper")
    assert np.array_equal(obs[1], single.reset(seed=6)[0])


def test_the_benchmark_reference_runs_the_rust_loop():
    core = hvacrl.VectorEnv(2)._core
    assert core.rust_steps_per_s(1) > 0
    assert core.rust_steps_per_s(1, copies=2) > 0
    assert core.rust_steps_per_s(1, copies=2, envs=3) > 0
    assert 0 < core.rust_steps_per_s(1, copies=2, envs=3, slowest=True) < float("inf")
    with pytest.raises(ValueError, match="episodes = 0"):
        core.rust_steps_per_s(0)
    with pytest.raises(ValueError, match="copies = 10000000"):
        core.rust_steps_per_s(1, copies=10**7)
    with pytest.raises(ValueError, match="envs = 0"):
        core.rust_steps_per_s(1, envs=0)
    with pytest.raises(RuntimeError):
        core.rust_loop_steps_per_s(10)  # before reset, as step
    vec = hvacrl.VectorEnv(2)
    vec.reset(seed=3)
    off = np.zeros((2, 7), dtype=np.int64)
    m1 = vec.step(off)[4]["minute"].copy()
    m2 = vec.step(off)[4]["minute"].copy()
    assert vec._core.rust_loop_steps_per_s(5) > 0
    m3 = vec.step(off)[4]["minute"]
    assert np.array_equal(m3, m2 + 6 * (m2 - m1))  # five loop rounds and this step went by
    with pytest.raises(ValueError, match="rounds = 0"):
        vec._core.rust_loop_steps_per_s(0)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
def test_a_dropped_vector_env_frees_its_threads(monkeypatch):
    # The env keeps the views it returns with copy=False; their base is not the env (that
    # would be a cycle the collector cannot see through NumPy arrays, leaking the threads).
    monkeypatch.setenv("RAYON_NUM_THREADS", "3")
    gc.collect()
    before = len(os.listdir("/proc/self/task"))
    for copy in (False, True):
        vec = hvacrl.VectorEnv(3, copy=copy)
        vec.reset(seed=0)
        obs, *_ = vec.step(np.zeros((3, 7), dtype=np.int64))
        want = obs.copy()
        assert len(os.listdir("/proc/self/task")) == before + 2
        del vec
        gc.collect()
        assert len(os.listdir("/proc/self/task")) == before, copy
        assert np.array_equal(obs, want)  # the arrays outlive the env


def test_copies_are_rusts_own_flags():
    # Python may write anything into the arrays a copy=False env exposes; the copies'
    # flags come from Rust's own record of them.
    core = hvacrl._hvacrl.VecCore(2)
    core.reset(seed=0)
    obs, rew, term, trunc, info = core.step(np.zeros((2, 7), dtype=np.int64))
    term.view(np.uint8)[:] = 2
    rew[:] = 7.0
    _, rew2, term2, _, _ = core.copies()
    assert term2.tolist() == [False, False] and not np.any(rew2 == 7.0)
