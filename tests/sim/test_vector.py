"""The batched simulator (atomlib.sim.vector) against the single one, and the vector env's gymnasium contract."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from atomlib.env import AtomManipulationEnv
from atomlib.instrument import SafetyError, SafetyLimits
from atomlib.lattice import FCC, Lattice
from atomlib.sim.physics import PhysicsConstants, _geometry, simulate_manipulation
from atomlib.sim.presets import TIP_PRESETS, get_species, prior_tip
from atomlib.sim.vector import LatticeBatch, SimulatedMicroscopeBatch, TipBatch, simulate_manipulations
from atomlib.vector_env import AtomManipulationVectorEnv, evaluate_vector, fixed_actions

AG = get_species("ag")
QUIET = PhysicsConstants(pickup_rate=0.0, tip_change_rate=0.0)
RNG = np.random.default_rng(7)
LATTICES = [Lattice(orientation_rad=float(o), offset_nm=tuple(off))
            for o, off in zip(RNG.uniform(0, math.pi / 3, 6), RNG.uniform(-0.5, 0.5, (6, 2)))]


def _batch(lattices, radius_nm=0.35):
    return LatticeBatch.of(lattices, radius_nm)


def test_site_lookups_match_the_lattice():
    lat = _batch(LATTICES)
    pts = RNG.uniform(-3, 3, (6, 200, 2))
    for i, single in enumerate(LATTICES):
        idx = np.full(200, i)
        site, kind = lat.snap(idx, pts[i])
        want, want_kind = single.nearest_site(pts[i])
        np.testing.assert_allclose(site, want, atol=1e-12)
        np.testing.assert_array_equal(kind, want_kind)
        fcc = lat.nearest_fcc(idx, pts[i])
        assert (single.site_kind(fcc, tol_nm=1e-9) == FCC).all()
        assert (np.linalg.norm(fcc - pts[i], axis=1) <= single.a_nm).all()


def test_landing_candidates_are_the_single_simulators():
    lat = _batch(LATTICES)
    for i, single in enumerate(LATTICES):
        geo = _geometry(single, QUIET)
        mine = lat.site_offsets(np.array([i]))[0]
        assert len(mine) == len(geo.site_offsets)
        order = lambda a: a[np.lexsort(np.round(a, 9).T)]
        np.testing.assert_allclose(order(mine), order(geo.site_offsets), atol=1e-12)
        np.testing.assert_array_equal(np.sort(lat.site_kinds), np.sort(geo.site_kinds))


def test_a_deterministic_chain_ends_where_the_single_simulators_does():
    # every hop succeeds, no side jumps, a landing spread so narrow that the nearest site wins: no randomness
    # left but a capture miss (p ≈ 2e-5) and aim points all but equidistant from two sites (rare: a few in 1000)
    tip = replace(TIP_PRESETS["tip1"], g50_uA_per_V=0.01, side_jump=0.0, landing_sigma_nm=0.002, w_hcp=1.0)
    n = 300
    rng = np.random.default_rng(11)
    lat_single = [LATTICES[i % 6] for i in range(n)]
    lat = _batch(lat_single)
    start = np.array([s.nearest_site(np.zeros(2))[0] for s in lat_single])
    th = rng.uniform(0, 2 * math.pi, n)
    end = start + rng.uniform(0.3, 2.0, n)[:, None] * np.stack([np.cos(th), np.sin(th)], 1)
    out = simulate_manipulations(start, start, end, np.full(n, 10.0), np.full(n, 6.0), TipBatch.of([tip] * n), AG,
                                 lat, np.random.default_rng(0), QUIET)
    same = 0
    for i in range(n):
        one = simulate_manipulation(start[i], start[i], end[i], 10.0, 6.0, tip, AG, lat_single[i],
                                    np.random.default_rng(i), QUIET)
        if one.moved_index is not None and out.captured[i]:
            same += bool(np.allclose(out.positions_nm[i], one.positions_nm[0], atol=1e-9)
                         and out.n_hops[i] == one.n_hops)
    assert same >= n - 3, same
    assert out.n_hops.mean() > 5  # long chains: the comparison covers the hop chain, not only the landing


def _two_proportion_z(k1, n1, k2, n2):
    p = (k1 + k2) / (n1 + n2)
    se = math.sqrt(max(p * (1 - p) * (1 / n1 + 1 / n2), 1e-12))
    return (k1 / n1 - k2 / n2) / se


def test_drags_have_the_single_simulators_outcome_distribution():
    # tip3 (weak: many broken chains) on 3000 drags of random direction and length, the tip start off the adatom
    # by up to the capture radius: captures, broken chains, hops and where the adatom ends all vary
    tip, single = TIP_PRESETS["tip3"], LATTICES[0]
    n = 3000
    rng = np.random.default_rng(1)
    a = single.nearest_site(np.zeros(2))[0]
    th = rng.uniform(0, 2 * math.pi, n)
    u = np.stack([np.cos(th), np.sin(th)], 1)
    s = a + rng.uniform(-0.25, 0.25, (n, 1)) * np.stack([-u[:, 1], u[:, 0]], 1)
    e = a + rng.uniform(0.3, 2.0, (n, 1)) * u
    singles = [simulate_manipulation(a, s[i], e[i], 8.0, 4.0, tip, AG, single, rng) for i in range(n)]
    out = simulate_manipulations(np.tile(a, (n, 1)), s, e, np.full(n, 8.0), np.full(n, 4.0), TipBatch.of([tip] * n),
                                 AG, _batch([single] * n), np.random.default_rng(2))
    for name, k_single in (("captured", sum(o.moved_index is not None for o in singles)),
                           ("chain_broken", sum(o.chain_broken for o in singles))):
        k_vec = int(getattr(out, name).sum())
        assert 0.05 * n < k_single < 0.95 * n, (name, k_single)  # the comparison means something
        assert abs(_two_proportion_z(k_vec, n, k_single, n)) < 3.5, (name, k_vec, k_single)
    # where the adatom ends, as its distance from the tip end, and the hops it made: means within 3.5 SE
    for single_v, vec_v in ((np.linalg.norm(np.array([o.positions_nm[0] for o in singles]) - e, axis=1),
                             np.linalg.norm(out.positions_nm - e, axis=1)),
                            (np.array([o.n_hops for o in singles], float), out.n_hops.astype(float))):
        se = math.sqrt(single_v.var() / n + vec_v.var() / n)
        assert abs(vec_v.mean() - single_v.mean()) < 3.5 * se, (vec_v.mean(), single_v.mean(), se)


def test_baseline_episodes_match_the_single_env_roughly():
    # the quick version of the slow equivalence test: 400 episodes of tip3 each
    from atomlib.policies import baseline_policy, evaluate_policy

    single = evaluate_policy(baseline_policy(), AtomManipulationEnv(tip="tip3", sim_seed=5, fast=True), 400, 5,
                             progress=False)
    vec = evaluate_vector(fixed_actions, AtomManipulationVectorEnv(400, tip="tip3", sim_seed=6), 400, 6)
    se = math.sqrt(2 * 0.68 * 0.32 / 400)
    assert abs(vec["success_rate"] - single["success_rate"]) < 3.5 * se, (vec["success_rate"], single["success_rate"])
    assert abs(vec["mean_steps"] - single["mean_steps"]) < 0.35, (vec["mean_steps"], single["mean_steps"])


def test_spaces_are_the_single_envs():
    single = AtomManipulationEnv(fast=True, sim_seed=0)
    venv = AtomManipulationVectorEnv(4, sim_seed=0)
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    obs, info = venv.reset(seed=0)
    assert obs in venv.observation_space and venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert np.all(info["_error_nm"]) and info["error_nm"].shape == (4,)


def _trajectory(venv, seed, steps=12):
    obs, _ = venv.reset(seed=seed)
    rows = []
    for _ in range(steps):
        obs, r, term, trunc, _ = venv.step(fixed_actions(venv, obs))
        rows.append(np.concatenate([obs["achieved_goal"].ravel(), obs["desired_goal"].ravel(), r, term, trunc]))
    return np.array(rows)


@pytest.mark.parametrize("sim_seed", [None, 3])
def test_reset_seed_gives_the_same_episodes(sim_seed):
    a = AtomManipulationVectorEnv(16, tip="random", sim_seed=sim_seed)
    b = AtomManipulationVectorEnv(16, tip="random", sim_seed=sim_seed)
    first = _trajectory(a, 5)
    np.testing.assert_array_equal(first, _trajectory(b, 5))
    np.testing.assert_array_equal(first, _trajectory(a, 5))  # a seeded reset restarts the simulator
    assert not np.array_equal(first, _trajectory(a, 6))


def test_each_sub_env_carries_its_own_tip():
    custom = replace(TIP_PRESETS["tip2"], name="mine", g50_uA_per_V=1.7)
    sim = SimulatedMicroscopeBatch(4, tip=["tip3", "prior:9", custom, "random"], seed=0)
    assert sim.tip(0) == TIP_PRESETS["tip3"] and sim.tip(1) == prior_tip(9) and sim.tip(2) == custom
    assert sim.tip(3).name == "random"
    again = SimulatedMicroscopeBatch(4, tip=["tip3", "prior:9", custom, "random"], seed=0)
    assert again.tip(3) == sim.tip(3)
    drawn = SimulatedMicroscopeBatch(8, tip="random", seed=1)
    assert len({drawn.tip(i).g50_uA_per_V for i in range(8)}) == 8
    with pytest.raises(ValueError, match="prior:K"):
        SimulatedMicroscopeBatch(2, tip=["tip1", "prior:x"])
    with pytest.raises(ValueError, match="n=3"):
        SimulatedMicroscopeBatch(3, tip=["tip1", "tip2"])


def test_a_crashed_tip_is_a_new_draw_from_the_prior():
    crash = PhysicsConstants(crash_conductance_uA_per_V=1.0, crash_width_uA_per_V=0.1)
    sim = SimulatedMicroscopeBatch(5, tip="tip1", seed=0, constants=crash)
    p = sim.true_adatom_positions_nm()
    out = sim.lateral_manipulations(np.arange(5), p, p + [1.0, 0.0], np.full(5, 10.0), np.full(5, 6.0))
    assert out.tip_crash.all() and sim.tip_names == ["random"] * 5
    assert all(sim.tip(i) != TIP_PRESETS["tip1"] for i in range(5))
    sim.restart(0)
    assert sim.tip(0) == TIP_PRESETS["tip1"]


def test_the_clock_and_drift_run_with_the_manipulations():
    sim = SimulatedMicroscopeBatch(3, seed=0)
    before = sim.true_adatom_positions_nm()
    far = before + [30.0, 0.0]  # far from the adatoms: nothing is captured, only the clock runs
    sim.lateral_manipulations(np.array([0, 2]), far[[0, 2]], far[[0, 2]] + [2.0, 0.0], [10.0, 10.0], [6.0, 6.0])
    np.testing.assert_allclose(sim.time_s, [3.0, 0.0, 3.0])  # 2 nm at 1 nm/s, + 1 s
    np.testing.assert_allclose(sim.true_adatom_positions_nm() - before, sim.drift_nm_per_s * sim.time_s[:, None])


def test_next_step_autoreset():
    venv = AtomManipulationVectorEnv(64, tip="tip2", sim_seed=0)
    obs, _ = venv.reset(seed=1)
    obs, _, term, trunc, _ = venv.step(fixed_actions(venv, obs))
    ended = term | trunc
    assert ended.any()  # tip2: most succeed in one step
    nxt, r2, term2, trunc2, info2 = venv.step(fixed_actions(venv, obs))
    assert (r2[ended] == 0).all() and not term2[ended].any() and not trunc2[ended].any()
    assert not info2["_is_success"][ended].any() and info2["_is_success"][~ended].all()
    assert (np.linalg.norm(nxt["achieved_goal"][ended], axis=1) < 0.06).all()  # a fresh episode: at its origin
    assert not np.allclose(nxt["desired_goal"][ended], obs["desired_goal"][ended])


def test_same_step_autoreset_hands_over_the_final_observation():
    venv = AtomManipulationVectorEnv(64, tip="tip2", sim_seed=0, autoreset_mode="same_step")
    obs, _ = venv.reset(seed=1)
    obs2, _, term, trunc, info = venv.step(fixed_actions(venv, obs))
    ended = term | trunc
    assert ended.any() and (info["_final_obs"] == ended).all()
    i = int(np.flatnonzero(ended)[0])
    final = info["final_obs"][i]
    assert np.linalg.norm(final["achieved_goal"] - final["desired_goal"]) == pytest.approx(
        info["final_info"]["error_nm"][i])
    assert info["final_info"]["is_success"][i] == term[i]
    assert np.linalg.norm(obs2["achieved_goal"][i]) < 0.06  # the returned observation is the new episode's
    assert all(info["final_obs"][j] is None for j in np.flatnonzero(~ended))


def test_disabled_autoreset_needs_a_masked_reset():
    venv = AtomManipulationVectorEnv(32, tip="tip2", sim_seed=0, autoreset_mode=AutoresetMode.DISABLED)
    obs, _ = venv.reset(seed=1)
    obs, _, term, trunc, _ = venv.step(fixed_actions(venv, obs))
    ended = term | trunc
    with pytest.raises(RuntimeError, match="reset_mask"):
        venv.step(fixed_actions(venv, obs))
    obs, info = venv.reset(options={"reset_mask": ended})
    assert (info["_error_nm"] == ended).all()
    venv.step(fixed_actions(venv, obs))


def test_rewards_are_compute_reward_of_the_step():
    venv = AtomManipulationVectorEnv(32, tip="tip3", sim_seed=0, directional_weight=0.5)
    obs, _ = venv.reset(seed=2)
    for _ in range(4):
        obs, r, term, _, info = venv.step(fixed_actions(venv, obs))
        m = info["_is_success"]
        again = venv.compute_reward(obs["achieved_goal"][m], obs["desired_goal"][m],
                                    {"prev_achieved_goal": info["prev_achieved_goal"][m]})
        np.testing.assert_array_equal(again, r[m])
        assert (term[m] == (info["error_nm"][m] < venv.threshold_nm)).all()


def test_bad_input_is_refused_clearly():
    venv = AtomManipulationVectorEnv(4, sim_seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((4, 6)))
    venv.reset(seed=0)
    bad = np.zeros((4, 6))
    bad[2, 3] = 1.5
    with pytest.raises(ValueError, match="sub-env 2"):
        venv.step(bad)
    with pytest.raises(ValueError, match=r"shape \(4, 6\)"):
        venv.step(np.zeros((3, 6)))
    with pytest.raises(TypeError, match="seed"):
        venv.reset(seed=[1, 2, 3, 4])
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(4, dtype=bool)})
    with pytest.raises(ValueError, match="unknown reset options"):
        venv.reset(options={"targets": 1})
    with pytest.raises(ValueError, match="autoreset_mode"):
        AtomManipulationVectorEnv(4, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="positive integer"):
        AtomManipulationVectorEnv(0)
    tight = SimulatedMicroscopeBatch(3, seed=0, limits=replace(AG.limits, max_travel_nm=1.0))
    p = tight.true_adatom_positions_nm()
    with pytest.raises(SafetyError, match="sample 1: tip travel"):
        tight.lateral_manipulations(np.arange(3), p, p + [[0.5, 0], [1.5, 0], [0.5, 0]], np.full(3, 10.0),
                                    np.full(3, 6.0))
    assert isinstance(AG.limits, SafetyLimits)


def test_evaluate_vector_summarises_like_evaluate_policy():
    venv = AtomManipulationVectorEnv(50, tip="tip2", sim_seed=0)
    res = evaluate_vector(fixed_actions, venv, 120, 0)
    assert res["episodes"] == 120 and len(res["success"]) == 120 and res["success_rate"] > 0.95
    assert 1.0 <= res["mean_steps"] <= 1.3 and res["mean_error_nm"] < venv.threshold_nm
    again = evaluate_vector(fixed_actions, AtomManipulationVectorEnv(50, tip="tip2", sim_seed=0), 120, 0)
    np.testing.assert_array_equal(res["error_nm"], again["error_nm"])
