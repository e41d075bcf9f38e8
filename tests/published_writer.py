"""Small published-format episodes (PUBLISHED_DATA.md) with moved and not-moved manipulations, for the tests.

Written with the file writer of ``tests/data/test_published.py``; unlike its episodes (noise-only traces, every
step moved), these have hop spikes in the traces of the manipulations that moved the adatom, hop-sized
displacements, and a spread of bias and conductance.
"""

import numpy as np

from tests.data.test_published import _write

HOP_NM = 0.288
"""Displacement of one lattice hop on Ag(111), nm (a/√3 · √3 = a)."""


def published_episode(rng, n_steps=4, p_moved=0.6):
    """One episode dict in the published layout; returns it with the moved flags of its steps."""
    start = rng.uniform(-1, 1, 2)
    goal = start + rng.uniform(0.6, 1.5) * np.array([np.cos(th := rng.uniform(0, 2 * np.pi)), np.sin(th)])
    img = {"img_forward": rng.normal(size=(128, 128)), "img_backward": rng.normal(size=(128, 128)),
           "offset_nm": np.zeros(2), "len_nm": np.array([7.0, 7.0])}
    info0 = {"start_absolute_nm": start, "goal_absolute_nm": goal, "start_relative_nm": np.zeros(2),
             "goal_relative_nm": goal - start}
    actions, rewards, dones, infos, moved = [], [], [], [], []
    atom = start.copy()
    for t in range(n_steps):
        a = np.concatenate([rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.8, 0.8, 2),
                            [rng.uniform(0.4, 1.0), rng.uniform(0.5, 1.0)]])
        bias_mV, cond = a[4] * 15.0, a[5] * 6.0
        n = int(rng.integers(120, 600))
        i0 = bias_mV * cond * 1e-9  # mV · µA/V = nA
        trace = i0 * (1 + 0.01 * rng.standard_normal(n))
        m = bool(rng.random() < p_moved)
        if m:
            hops = int(rng.integers(1, 4))
            for k in rng.choice(np.arange(10, n - 10), hops, replace=False):
                trace[k:k + 3] += 0.3 * i0  # a hop's current spike
            u = a[2:4] / (np.linalg.norm(a[2:4]) + 1e-12)
            atom = atom + hops * HOP_NM * u
        else:
            atom = atom + rng.normal(0, 0.01, 2)  # vision's scatter between two scans
        err = float(np.linalg.norm(atom - goal))
        actions.append(a)
        rewards.append(np.float64(1.0 if err < 0.166 else -1.0))
        dones.append(bool(err < 0.166))
        infos.append({"current_series": trace, "d": err, "start_nm": a[0:2] * 0.4, "end_nm": a[2:4] * 2.0,
                      "dist_destination": err, "atom_absolute_nm": atom.copy(), "atom_relative_nm": atom - start})
        moved.append(m)
    tr = {"state": [np.zeros(4)] * n_steps, "action": actions, "next_state": [np.zeros(4)] * n_steps,
          "reward": rewards, "done": dones, "info": infos}
    start_info = {"img_info": img, "info": info0}
    return {"episode_start_info": start_info, "transitions": tr,
            "episode_end_info": {"img_info": img, "atom_absolute_nm": atom, "atom_relative_nm": atom - start}}, moved


def write_published(root, n_episodes=8, n_steps=4, seed=0):
    """``root/training_data/NNNNN.npy`` for ``n_episodes`` episodes (numbers with gaps); returns the moved flags
    of every manipulation in order."""
    rng = np.random.default_rng(seed)
    folder = root / "training_data"
    folder.mkdir(parents=True, exist_ok=True)
    flags = []
    for i in range(n_episodes):
        ep, moved = published_episode(rng, n_steps)
        _write(folder, 2 * i, ep)
        flags.extend(moved)
    return flags
