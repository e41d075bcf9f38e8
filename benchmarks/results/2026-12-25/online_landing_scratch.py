"""Run on a943b97, before atomlib.agent.online_landing existed (with it, bench_pretrain.py --fixed-landing is the ablation).
bench_pretrain with zero-shot online system identification (scratch): the deterministic (guarded) policy refits the
agent's landing model after every manipulation from the drags read off its context's newest item, with the prior."""
import os, runpy, sys
import numpy as np
import atomlib.agent.pretrain as P
from atomlib.policies import drags_along_path, fit_landing_model
from atomlib.sim.presets import landing_prior

MODE = os.environ.get("ONLINE", "fit")  # fit: refit from drags; mean: the prior's mean, fixed
WINDOW = int(os.environ.get("ONLINE_WINDOW", "200"))
orig = P.pretrained_policy

def wrapped(agent, *, guard=True):
    pi = orig(agent, guard=guard)
    prior = landing_prior()
    if agent.geometry is None:
        return pi
    agent.set_geometry(fit_landing_model(np.zeros(0), np.zeros(0), prior=prior))
    if MODE == "mean":
        return pi
    k = (agent.obs_dim - agent.goal_dim) // 9
    seen = [None]; drags = []
    def call(obs):
        ctx = np.asarray(obs["observation"], np.float32).ravel()[agent.goal_dim:]
        if seen[0] is not None and not np.array_equal(ctx, seen[0]) and ctx[0] > 0:
            it = ctx[:9].astype(float)
            e = np.array([it[1] * agent.end_range_nm, 0.0])
            s = it[2:4] * agent.start_range_nm
            d = it[4:6] * agent.end_range_nm
            drags.append((s, e, d))
            del drags[:-WINDOW]
            S, E, D = (np.array([x[i] for x in drags]) for i in range(3))
            t, m = drags_along_path(S, E, D)
            fit = fit_landing_model(t, m, prior=prior)
            if fit is not None:
                agent.set_geometry(fit)
        seen[0] = ctx.copy()
        return pi(obs)
    return call

P.pretrained_policy = wrapped
sys.argv = ["bench_pretrain.py"] + sys.argv[1:]
runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "bench_pretrain.py"), run_name="__main__")
