"""The landing model refitted from a tip's own drags while a pretrained agent acts, without a weight update.

A pretrained agent aims through a landing model (``SACConfig.landing_model``: moved = travel/k − ℓ along the tip
path, :mod:`atomlib.agent.frame`). Pretraining leaves it at the model fitted to the last tip the schedule met,
which on an unseen tip is as far off as any other tip of the prior: measured on the 3000-episode pretrained agent,
its k, ℓ = 1.032, 0.093 nm against the prior's mean 1.02, 0.08, 27 pm apart at a 1.2 nm drag. Zero-shot, the
agent's context shows it the last manipulations, but its actor reacts to their outcome, not to a lattice-scale
offset of the landing: the zero-shot error sat 7–12 pm above the tuned policy's on the tips whose k and ℓ are far
from that last tip's (tip2, prior:1002, 1003, 1018), and the nearest-site rate 10–18 pts below.

:class:`OnlineLandingModel` is online system identification on the manipulations the agent makes: each one's
commanded tip path and observed displacement, read off the newest context item (everything an instrument
knows), goes into the same fit fine-tuning uses (:func:`atomlib.policies.fit_landing_model` with the prior,
the posterior mean of k and ℓ, so from the first drag on the model is the prior's guess moved by the drags), and
the agent aims with it from the next manipulation on. The last ``window`` drags are kept: a tip change ages the
old tip's drags out (with the prior worth ~20 drags, the new tip's outweigh the old after about half the window).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["OnlineLandingModel"]

_FILLED, _END, _START, _MOVED = 0, 1, slice(2, 4), slice(4, 6)  # context item fields (atomlib.agent.context)


class OnlineLandingModel:
    """The landing model of ``agent`` (an :class:`~atomlib.agent.sac.SACAgent` with ``landing_model``) refitted
    with ``prior`` after every drag :meth:`record` is given (see the module).

    ``prior``: ``{"piezo_scale": (mean, sd), "lag_nm": (mean, sd)}``, what is known of the tip before its first
    drag (:func:`atomlib.sim.presets.landing_prior` for the simulator's tips). ``centre``: a landing model
    (``piezo_scale``, ``lag_nm``) already fitted to this tip, e.g. a fine-tuning's: the prior is then centred on
    it with the same spreads. ``window``: drags remembered. Made, and after :meth:`clear`, the agent aims with
    the prior's mean (or ``centre``).
    """

    def __init__(self, agent: Any, prior: dict[str, Any], *, centre: dict[str, float] | None = None,
                 window: int = 200) -> None:
        from atomlib.policies import check_landing_prior

        if not getattr(agent.config, "landing_model", False):
            raise ValueError("an online landing model needs an agent with a landing model "
                             "(SACConfig.landing_model is False)")
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise ValueError(f"window must be an integer >= 1 (drags), got {window!r}")
        self.agent = agent
        self.prior = {key: list(v) for key, v in check_landing_prior(prior, "prior").items()}
        if centre is not None:
            self.prior = check_landing_prior({key: [centre[key], self.prior[key][1]] for key in self.prior},
                                             "centre")
            self.prior = {key: list(v) for key, v in self.prior.items()}
        self.window = int(window)
        self.drags: list[list[float]] = []  # [start along, start across, end along, moved along, moved across]
        self.fits = 0
        self.clear()

    def clear(self) -> None:
        """Forget the tip's drags (a known tip change); the agent aims with the prior's mean (or ``centre``)
        again."""
        self.drags = []
        self._refit()

    def record(self, item: np.ndarray) -> None:
        """One manipulation's context item (:data:`~atomlib.agent.context.ITEM_FEATURES` numbers, in the frame of
        its commanded tip end): its drag joins the fit and the agent's landing model is refitted."""
        it = np.asarray(item, float)
        if not it[_FILLED] > 0:
            return
        s = it[_START] * self.agent.start_range_nm
        d = it[_MOVED] * self.agent.end_range_nm
        self.drags.append([float(s[0]), float(s[1]), float(it[_END] * self.agent.end_range_nm),
                           float(d[0]), float(d[1])])
        del self.drags[:-self.window]
        self._refit()

    def _refit(self) -> None:
        from atomlib.policies import drags_along_path, fit_landing_model

        x = np.asarray(self.drags, float).reshape(-1, 5)
        end = np.stack([x[:, 2], np.zeros(len(x))], 1)
        travel, moved = drags_along_path(x[:, 0:2], end, x[:, 3:5])
        fit = fit_landing_model(travel, moved, prior=self.prior)
        if fit is not None:
            self.agent.set_geometry(fit)
            self.fits += 1
