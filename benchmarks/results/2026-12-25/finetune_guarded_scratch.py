"""Run on 05ea59d/a943b97 (scratch, not a default). bench_pretrain with the excitation guard capping the stochastic actions of fine-tuning's own episodes (scratch)."""
import os, runpy, sys
import importlib; T = importlib.import_module("atomlib.agent.train")
from atomlib.agent.context import context_length_of
from atomlib.agent.excitation import GuardedPolicy

orig = T.Trainer.__init__
def init(self, *a, **k):
    orig(self, *a, **k)
    ag = self.agent
    kc = context_length_of(ag.obs_dim, ag.goal_dim)
    if kc > 0:
        raw = ag.act
        g = GuardedPolicy(lambda obs: raw(obs["observation"], obs["desired_goal"]), kc, position_dim=ag.goal_dim)
        def act(o, d, deterministic=False, **kw):
            if deterministic:
                return raw(o, d, deterministic, **kw)
            return g({"observation": o, "desired_goal": d})
        ag.act = act
T.Trainer.__init__ = init
sys.argv = ["bench_pretrain.py"] + sys.argv[1:]
runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "bench_pretrain.py"), run_name="__main__")
