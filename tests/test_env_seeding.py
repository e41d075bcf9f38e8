"""The env's seeding contract: reset(seed=s) seeds everything random in the episode, backend included."""

import gymnasium as gym
import numpy as np
import pytest

import atomlib  # noqa: F401  (registers the env)
from atomlib.env import ENV_ID, AtomManipulationEnv
from atomlib.instrument import SeedableBackend
from atomlib.sim.microscope import SimulatedMicroscope

ACTIONS = np.random.default_rng(123).uniform(-1, 1, (5, 6)).astype(np.float32)


def _episode(env, seed):
    """What one episode shows: target, observations, rewards, the true adatom and the recorded currents."""
    obs, info = env.reset(seed=seed)
    out = [obs["desired_goal"], info["adatom_nm"]]
    for a in ACTIONS:
        obs, r, term, trunc, info = env.step(a)
        out += [obs["achieved_goal"], np.float64(r), info["true_adatom_nm"], info["current_A"]]
        if term or trunc:
            break
    return out


def _same(a, b):
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("fast", [False, True])
def test_same_seed_same_episode_through_gym_make_without_a_sim_seed(fast):
    # two envs made alike, no sim_seed: the simulator's sample comes from the reset seed
    a = _episode(gym.make(ENV_ID, fast=fast), 5)
    b = _episode(gym.make(ENV_ID, fast=fast), 5)
    assert _same(a, b)
    c = _episode(gym.make(ENV_ID, fast=fast), 6)
    assert not np.array_equal(a[0], c[0])


def test_same_seed_same_episode_on_one_instance_and_unseeded_reset_continues():
    env = gym.make(ENV_ID, fast=True)
    first = _episode(env, 5)
    env.reset()  # continues the streams: a new target
    again = _episode(env, 5)
    assert _same(first, again)
    obs, _ = env.reset()
    assert not np.array_equal(obs["desired_goal"], first[0])


def test_a_sim_seed_fixes_the_sample_and_the_reset_seed_the_episode():
    lattices = []
    for seed in (1, 2):
        env = AtomManipulationEnv(tip="tip1", sim_seed=3, fast=True)
        env.reset(seed=seed)
        lattices.append((env.backend.lattice.orientation_rad, env.backend.drift_nm_per_s.tolist()))
    assert lattices[0] == lattices[1]
    unfixed = []
    for seed in (1, 2):
        env = AtomManipulationEnv(tip="tip1", fast=True)
        env.reset(seed=seed)
        unfixed.append(env.backend.lattice.orientation_rad)
    assert unfixed[0] != unfixed[1]


def test_a_seedable_backend_the_caller_passed_is_reseeded_and_keeps_its_sample():
    def run(seed, stream_seed=None):
        sim = SimulatedMicroscope(tip="tip1", seed=0)
        if stream_seed is not None:
            sim.seed(stream_seed)  # same sample, another random stream
        env = AtomManipulationEnv(backend=sim)
        before = sim.true_adatom_positions_nm().copy()
        ep = _episode(env, seed)
        n = sim.n_manipulations
        env.reset(seed=seed)  # re-seeded, not restarted: the sample's history stays
        assert env.backend is sim and sim.n_manipulations == n > 0
        return before, ep

    (b1, e1), (b2, e2), (_, e3) = run(5), run(5, stream_seed=99), run(6)
    np.testing.assert_array_equal(b1, b2)
    assert _same(e1, e2)  # the reset seed, not the backend's past, decides the episode
    assert not _same(e1, e3)
    assert isinstance(SimulatedMicroscope(seed=0), SeedableBackend)


class _Unseedable:
    """A Microscope with no randomness to seed (as a real instrument): a simulator behind a narrower face."""

    def __init__(self, sim):
        self._sim = sim
        self.limits = sim.limits

    def scan(self, region, bias_mV):
        return self._sim.scan(region, bias_mV)

    def lateral_manipulation(self, start_nm, end_nm, bias_mV, conductance_uA_per_V):
        return self._sim.lateral_manipulation(start_nm, end_nm, bias_mV, conductance_uA_per_V)

    def close(self):
        self._sim.close()


def test_an_unseedable_backend_takes_no_draw_from_the_env_stream():
    env = AtomManipulationEnv(backend=_Unseedable(SimulatedMicroscope(tip="tip1", seed=0)))
    assert not isinstance(env.backend, SeedableBackend)
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(5)  # gymnasium's np_random(5): the target is the stream's first two draws
    d, th = rng.uniform(env.min_target_nm, env.max_target_nm), rng.uniform(0, 2 * np.pi)
    np.testing.assert_allclose(obs["desired_goal"], d * np.array([np.cos(th), np.sin(th)]), atol=1e-12)
