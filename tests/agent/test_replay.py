"""Replay buffer, HER 'future' relabelling and ERE windows (atomlib.agent.replay)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from atomlib.agent.replay import ReplayBuffer, ere_window_sizes, her_future_offsets, recent_indices
from atomlib.env import AtomManipulationEnv


# -- ERE ----------------------------------------------------------------------------------------------------
def test_ere_windows_follow_the_formula():
    c = ere_window_sizes(100_000, 5, 0.994, 500)
    k = np.arange(5)
    expected = np.maximum(100_000 * 0.994 ** (k * 1000 / 5), 500)
    np.testing.assert_array_equal(c, np.floor(expected + 1e-9).astype(int))
    assert c[0] == 100_000  # the first update sees the whole buffer
    assert np.all(np.diff(c) <= 0)  # later updates emphasise recent experience


def test_ere_windows_floor_at_c_min_and_cap_at_size():
    assert ere_window_sizes(100_000, 1000, 0.994, 500)[-1] == 500
    np.testing.assert_array_equal(ere_window_sizes(300, 4, 0.994, 500), [300] * 4)  # fewer stored than c_min
    np.testing.assert_array_equal(ere_window_sizes(5000, 3, 1.0, 500), [5000] * 3)  # η = 1: uniform


@given(n=st.integers(1, 10**6), k=st.integers(1, 50), eta=st.floats(0.5, 1.0), cmin=st.integers(1, 5000))
@settings(max_examples=200, deadline=None)
def test_ere_windows_are_bounded(n, k, eta, cmin):
    c = ere_window_sizes(n, k, eta, cmin)
    assert c.shape == (k,) and c[0] == n
    assert np.all(c <= n) and np.all(c >= min(cmin, n))


def test_ere_rejects_bad_arguments():
    with pytest.raises(ValueError, match="eta"):
        ere_window_sizes(10, 2, 1.5, 1)
    with pytest.raises(ValueError, match="n_updates"):
        ere_window_sizes(10, 0, 0.9, 1)


def test_recent_indices_stay_in_the_window_across_the_wrap():
    rng = np.random.default_rng(0)
    idx = recent_indices(ptr=3, capacity=10, window=5, n=2000, rng=rng)
    assert set(idx.tolist()) == {2, 1, 0, 9, 8}


# -- HER ----------------------------------------------------------------------------------------------------
def test_her_future_gives_up_to_k_distinct_future_steps():
    rng = np.random.default_rng(1)
    t = np.array([0, 1, 2, 3, 4, 0])
    T = np.array([5, 5, 5, 5, 5, 1])
    rows, off = her_future_offsets(t, T, 3, rng)
    counts = np.bincount(rows, minlength=len(t))
    np.testing.assert_array_equal(counts, [3, 3, 3, 2, 1, 1])  # min(T − t, 3)
    for r in range(len(t)):
        o = off[rows == r]
        assert len(set(o.tolist())) == len(o)  # without replacement
        assert np.all((o >= 0) & (o < T[r] - t[r]))


def test_her_future_covers_every_future_step():
    rng = np.random.default_rng(2)
    _, off = her_future_offsets(np.zeros(4000, int), np.full(4000, 5), 3, rng)
    freq = np.bincount(off, minlength=5) / len(off)
    np.testing.assert_allclose(freq, 0.2, atol=0.02)


def test_her_disabled_or_invalid():
    rows, off = her_future_offsets(np.array([0, 1]), np.array([3, 3]), 0, np.random.default_rng(0))
    assert len(rows) == len(off) == 0
    with pytest.raises(ValueError):
        her_future_offsets(np.array([3]), np.array([3]), 3, np.random.default_rng(0))


# -- the buffer ---------------------------------------------------------------------------------------------
def _episode(T, base=0.0):
    """A synthetic episode: the adatom moves +0.1 nm in x per step from x = base."""
    x = base + 0.1 * np.arange(T + 1)
    ach = np.stack([x[:-1], np.zeros(T)], 1)
    nach = np.stack([x[1:], np.zeros(T)], 1)
    des = np.tile([[1.0, 1.0]], (T, 1))
    act = np.full((T, 6), 0.5)
    return {"observation": ach, "achieved_goal": ach, "desired_goal": des, "action": act, "reward": np.full(T, -1.0),
            "next_observation": nach, "next_achieved_goal": nach, "terminated": np.zeros(T)}


def test_sample_adds_relabelled_transitions_with_env_rewards():
    env = AtomManipulationEnv(fast=True, sim_seed=0)
    buf = ReplayBuffer(100)
    for i in range(4):
        buf.add_episode(**_episode(5, base=i))
    thr = env.threshold_nm

    def term(a, d):
        return np.linalg.norm(a - d, axis=-1) < thr

    b = buf.sample(64, np.random.default_rng(0), her_goals=3, reward_fn=env.compute_reward, terminal_fn=term)
    assert b.n_original == 64 and len(b.reward) > 64
    h = slice(64, None)
    # the relabelled goal is a later (or the same step's next) position of the same episode
    assert np.all(b.desired_goal[h, 0] >= b.next_observation[h, 0] - 1e-6)
    assert np.all(b.desired_goal[h, 1] == 0)
    expected = env.compute_reward(b.next_observation[h].astype(float), b.desired_goal[h].astype(float),
                                  {"prev_achieved_goal": b.observation[h].astype(float)})
    np.testing.assert_allclose(b.reward[h], expected, rtol=1e-5)
    np.testing.assert_array_equal(b.terminated[h], term(b.next_observation[h], b.desired_goal[h]))
    assert b.terminated[h].any()  # the next achieved goal itself is a success


def test_her_calls_compute_reward_once_per_minibatch():
    calls = []

    def rf(a, d, info):
        calls.append(len(a))
        return np.zeros(len(a))

    buf = ReplayBuffer(50)
    buf.add_episode(**_episode(5))
    b = buf.sample(32, np.random.default_rng(0), her_goals=3, reward_fn=rf, terminal_fn=lambda a, d: np.zeros(len(a)))
    assert calls == [len(b.reward) - 32]


def test_sample_respects_the_window():
    buf = ReplayBuffer(100)
    for i in range(10):
        buf.add_episode(**_episode(5, base=10.0 * i))
    b = buf.sample(500, np.random.default_rng(0), window=5)
    assert np.all(b.observation[:, 0] >= 90.0 - 1e-6)  # only the last episode's 5 transitions


@given(caps=st.integers(6, 40), lens=st.lists(st.integers(1, 5), min_size=1, max_size=30))
@settings(max_examples=100, deadline=None)
def test_ring_wrap_keeps_every_future_goal_in_its_episode(caps, lens):
    buf = ReplayBuffer(caps)
    for i, T in enumerate(lens):
        ep = _episode(T, base=100.0 * i)
        buf.add_episode(**ep)
    rng = np.random.default_rng(0)
    idx = recent_indices(buf.ptr, buf.capacity, len(buf), 200, rng)
    rows, off = her_future_offsets(buf.step[idx], buf.episode_length[idx], 3, rng)
    src, fut = idx[rows], (idx[rows] + off) % buf.capacity
    # same episode: the goal's x lies in the same 100 nm band, at or after the transition
    assert np.all(np.floor(buf.next_achieved_goal[fut, 0] / 100 + 1e-6) == np.floor(buf.observation[src, 0] / 100 + 1e-6))
    assert np.all(buf.next_achieved_goal[fut, 0] >= buf.observation[src, 0])
    assert len(buf) == min(sum(lens), caps)


def test_add_episode_validates_shapes_and_capacity():
    buf = ReplayBuffer(4)
    ep = _episode(3)
    ep["action"] = np.zeros((3, 5))
    with pytest.raises(ValueError, match="action"):
        buf.add_episode(**ep)
    with pytest.raises(ValueError, match="capacity"):
        buf.add_episode(**_episode(5))
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4, np.random.default_rng(0))
    with pytest.raises(ValueError):
        ReplayBuffer(0)


def test_state_dict_round_trip():
    buf = ReplayBuffer(20)
    for i in range(6):
        buf.add_episode(**_episode(4, base=i))
    other = ReplayBuffer(20)
    other.load_state_dict(buf.state_dict())
    a = buf.sample(16, np.random.default_rng(3))
    b = other.sample(16, np.random.default_rng(3))
    np.testing.assert_array_equal(a.observation, b.observation)
    assert (other.ptr, other.size, other.n_episodes) == (buf.ptr, buf.size, buf.n_episodes)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(30).load_state_dict(buf.state_dict())
