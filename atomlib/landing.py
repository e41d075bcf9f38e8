"""Where did the adatom go? Predicting its landing site from the current trace.

The paper's scan rule scans after every manipulation that moved the adatom, which for a good policy is nearly
all of them. But a move is not an unknown: the tip path is commanded, each hop leaves a spike in the current
trace at the tip position where it happened, and the adatom follows the tip at a lag. Three pieces, each using
only what a real microscope gives (the trace, the commanded path, the positions found in past scans):

* :func:`detect_hops` — sample indices of the hop spikes (running-median baseline, robust noise estimate).
* :class:`LatticeRegistry` — the fcc/hcp hollow sites, fitted to the adatom positions seen in scans (every
  adatom sits on a site of the honeycomb of the known lattice constant; orientation and offset are unknown).
* :class:`LandingPredictor` — the adatom ends where the tip was at the last hop, less the lag:
  ``p = s + f·(e − s)/k − ℓ·û`` (f: path fraction of the last spike, k: piezo scale, ℓ: lag), k and ℓ
  regressed online on the scanned outcomes (prior: the paper's Fig. S5 fit, k = 1.02, ℓ = 0.08 nm). With a
  fitted registry the prediction is a probability over nearby hollow sites (Gaussian spread around ``p``,
  its width fitted by maximum likelihood to the scanned landings), giving the predicted site and
  P(success) = P(|site − target| < threshold − margin).

:class:`~atomlib.scan_policy.ScanPolicy` takes a predictor (``predictor=``) and then skips the scan after a
move whose prediction is confident either way. Nothing here reads the simulator's hidden state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.ndimage import median_filter

from atomlib.lattice import A_AG111_NM
from atomlib.traces import median_1d, validate_trace

__all__ = ["HopTrace", "LandingPrediction", "LandingPredictor", "LatticeRegistry", "detect_hops", "hops_on_baseline"]


@dataclass(frozen=True)
class HopTrace:
    """The hop spikes found in one current trace."""

    indices: np.ndarray
    """Sample index of each spike's peak (ascending)."""
    n_samples: int
    """Length of the trace, samples."""
    noise_rel: float
    """Robust rms of the sample-to-sample noise, relative to the baseline."""
    step_rel: float
    """Relative change of the baseline level from the first to the last tenth of the trace (a tip change)."""

    @property
    def last_fraction(self) -> float | None:
        """Path fraction (0–1) of the last spike, or None without spikes."""
        return None if self.indices.size == 0 else float(self.indices[-1]) / max(self.n_samples - 1, 1)


def detect_hops(current_A: Any, *, window: int = 101, k_sigma: float = 6.0, floor_rel: float = 0.08,
                merge_samples: int = 15) -> HopTrace:
    """Find the hop spikes of a lateral-manipulation current trace.

    The baseline is a running median (``window`` samples, mirrored at the ends so a spike on the last sample
    still stands out); a spike is a run of samples more than max(``floor_rel``, ``k_sigma``·noise) above it,
    noise being the MAD of the first differences / √2. Runs closer than ``merge_samples`` are one spike.

    Raises
    ------
    TraceError
        The trace cannot be read (see :func:`atomlib.traces.validate_trace`).
    """
    x = validate_trace(current_A)
    if x.mean() < 0:
        x = -x
    w = int(min(window, len(x) // 2 * 2 - 1))
    return hops_on_baseline(x, median_filter(x, size=max(w, 3), mode="mirror"), k_sigma=k_sigma,
                            floor_rel=floor_rel, merge_samples=merge_samples)


def hops_on_baseline(x: np.ndarray, running_median: np.ndarray, *, k_sigma: float = 6.0, floor_rel: float = 0.08,
                     merge_samples: int = 15) -> HopTrace:
    """:func:`detect_hops` of a validated trace ``x`` whose spikes point up, given its running median (for a
    caller that computed both already)."""
    base = running_median
    if not np.all(np.abs(base) > 0):
        base = np.where(np.abs(base) > 0, base, np.mean(np.abs(x)))
    r = x / base - 1.0
    d = np.diff(r)
    noise = float(1.4826 * median_1d(np.abs(d - median_1d(d))) / math.sqrt(2))
    thr = max(floor_rel, k_sigma * noise)
    above = np.flatnonzero(r > thr)
    peaks: list[int] = []
    if above.size:
        for g in np.split(above, np.flatnonzero(np.diff(above) > merge_samples) + 1):
            peaks.append(int(g[np.argmax(r[g])]))
    tenth = max(len(x) // 10, 4)
    step = float(median_1d(x[-tenth:]) / median_1d(x[:tenth]) - 1.0)
    return HopTrace(np.asarray(peaks, dtype=int), len(x), noise, step)


class LatticeRegistry:
    """The hollow sites of a (111) surface, fitted to the adatom positions seen in successive scans.

    fcc, hcp and top sites together form a triangular lattice of spacing a/√3. Sample drift moves every
    position between scans, so the registry works with the *differences* of successive positions (each a
    lattice vector plus a drift of pm): their orientation is fitted (grid search over 60°, refined), each
    difference is rounded to a lattice vector, and the chain of vectors places every seen position on the
    lattice relative to the newest one, which anchors the sites. Of the three sublattices, the one no position
    ever occupies is the top sites. ``fitted`` needs ``min_points`` positions, at least ``min_moves``
    differences over 0.05 nm in two directions, an rms rounding residual ≤ ``max_rms_nm``, both hollow
    sublattices seen and none on the third.

    Parameters
    ----------
    a_nm : lattice constant, nm.
    window : positions kept (the most recent).
    min_points, min_moves : positions and nonzero moves needed for a fit.
    max_rms_nm : largest rms residual of the rounded differences, nm (drift between two scans plus vision).
    """

    def __init__(self, a_nm: float = A_AG111_NM, *, window: int = 60, min_points: int = 8, min_moves: int = 5,
                 max_rms_nm: float = 0.03) -> None:
        if not (math.isfinite(a_nm) and a_nm > 0):
            raise ValueError(f"a_nm must be > 0, got {a_nm!r}")
        if min_points < 3 or window < min_points or min_moves < 2:
            raise ValueError(f"need 3 <= min_points <= window and min_moves >= 2, got {min_points}, {window}, {min_moves}")
        self.a_nm = float(a_nm)
        self.window = int(window)
        self.min_points = int(min_points)
        self.min_moves = int(min_moves)
        self.max_rms_nm = float(max_rms_nm)
        self.points: list[np.ndarray] = []
        self.fitted = False
        self.rms_nm = math.nan
        self._basis: np.ndarray | None = None  # rows: the two a/√3 primitive vectors
        self._origin = np.zeros(2)
        self._top_class = 0

    def add(self, position_nm: Any) -> None:
        """Add an adatom position found in a scan (nm), newest last, and refit."""
        p = np.asarray(position_nm, dtype=float).reshape(2)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"position must be finite, got {p.tolist()}")
        self.points.append(p)
        del self.points[:-self.window]
        self._fit()

    def _fit(self) -> None:
        self.fitted = False
        pts = np.asarray(self.points)
        if len(pts) < self.min_points:
            return
        diffs = np.diff(pts, axis=0)
        moves = diffs[np.linalg.norm(diffs, axis=1) > 0.05]
        if len(moves) < self.min_moves:
            return
        ang = np.arctan2(moves[:, 1], moves[:, 0])
        if np.abs(np.exp(2j * ang).mean()) > 0.98:
            return  # all moves along one line: the orientation is not determined
        b = self.a_nm / math.sqrt(3)
        gn = 2 / (math.sqrt(3) * b)

        def score(theta: np.ndarray) -> np.ndarray:
            g1 = gn * np.stack([np.cos(theta - math.pi / 6), np.sin(theta - math.pi / 6)], -1)
            g2 = gn * np.stack([np.cos(theta + math.pi / 2), np.sin(theta + math.pi / 2)], -1)
            z1 = np.exp(2j * math.pi * (moves @ g1.T)).mean(axis=0)
            z2 = np.exp(2j * math.pi * (moves @ g2.T)).mean(axis=0)
            return np.abs(z1) * np.abs(z2)

        grid = np.linspace(0, math.pi / 3, 241, endpoint=False)
        t0 = grid[int(np.argmax(score(grid)))]
        fine = t0 + np.linspace(-0.005, 0.005, 41)
        theta = float(fine[int(np.argmax(score(fine)))])
        basis = b * np.array([[math.cos(theta), math.sin(theta)],
                              [math.cos(theta + math.pi / 3), math.sin(theta + math.pi / 3)]])
        steps = np.linalg.solve(basis.T, diffs.T).T
        n = np.round(steps)
        resid = (steps - n) @ basis
        rms = float(np.sqrt(np.mean(np.sum(resid**2, axis=1))))
        # integer lattice coordinates of every position relative to the newest (the chain of rounded moves)
        coords = np.vstack([-np.cumsum(n[::-1], axis=0)[::-1], np.zeros((1, 2))])
        cls = (coords[:, 0] - coords[:, 1]).astype(int) % 3
        counts = np.bincount(cls, minlength=3)
        # anchor on the newest few positions (each minus its lattice vector): averages their vision error
        k = min(3, len(pts))
        origin = np.mean(pts[-k:] - coords[-k:] @ basis, axis=0)
        self._basis, self._origin, self.rms_nm = basis, origin, rms
        self._top_class = int(np.argmin(counts))
        self.fitted = bool(rms <= self.max_rms_nm and counts[self._top_class] == 0 and (counts > 0).sum() == 2)

    def sites_near(self, center_nm: Any, radius_nm: float) -> np.ndarray:
        """Hollow (fcc and hcp) sites within ``radius_nm`` of ``center_nm``, (m, 2) nm; needs ``fitted``."""
        if not self.fitted:
            raise RuntimeError("the lattice registry is not fitted yet (too few or inconsistent scanned positions)")
        c = np.asarray(center_nm, dtype=float).reshape(2)
        uv = np.linalg.solve(self._basis.T, c - self._origin)
        m = math.ceil(radius_nm / (self.a_nm / 2)) + 2
        i, j = np.meshgrid(np.arange(-m, m + 1) + round(uv[0]), np.arange(-m, m + 1) + round(uv[1]))
        ij = np.stack([i.ravel(), j.ravel()], 1)
        keep = (ij[:, 0] - ij[:, 1]) % 3 != self._top_class
        sites = self._origin + ij[keep] @ self._basis
        return sites[np.linalg.norm(sites - c, axis=1) <= radius_nm]


@dataclass(frozen=True)
class LandingPrediction:
    """Where the adatom is predicted to be after one manipulation."""

    position_nm: np.ndarray
    """Most probable position (a hollow site when the registry is fitted), nm."""
    p_success: float | None
    """P(|position − target| < threshold − margin) over the candidate sites; None without a target/registry."""
    kind: str
    """``end`` (the adatom followed the tip to its end) or ``chain`` (the hop chain stopped earlier)."""
    aim_nm: np.ndarray
    """The continuous estimate s + f·(e − s)/k − ℓ·û, nm."""
    n_hops: int
    """Spikes found in the trace."""
    p_site: float | None = None
    """Probability of the most probable site (how sure the position is); None without a registry."""


class LandingPredictor:
    """Predict the landing site of a dragged adatom from the commanded tip path and the trace's hop spikes.

    Learned online from the manipulations whose before and after positions both come from scans
    (:meth:`record`): the piezo scale k and lag ℓ (weighted least squares of the observed displacement along
    the path on f·|e − s|, with the prior as pseudo-observations) and the landing spread (maximum likelihood
    over the candidate sites). Predictions are trusted only after ``min_records`` such manipulations and with a
    fitted lattice registry.

    Parameters
    ----------
    a_nm : lattice constant, nm.
    piezo_scale, lag_nm : prior k and ℓ (the paper's Fig. S5 fit: x_end = 1.02 x_target + 0.08 nm).
    prior_weight : pseudo-observations the prior counts for.
    end_zone_nm : a last spike where the tip was within this distance of the path's end means the adatom
        followed the tip to its end (kind ``end``), nm.
    min_records : scanned outcomes needed before the predictor is trusted.
    margin_nm : subtracted from the success threshold (vision error and drift between scans), nm.
    chain_sigma_along_nm : spread along the path of a chain that stopped early (a spike marks it to ~pm), nm.
    chain_sigma_perp_nm : prior spread across the path of such a chain (the zig-zag of fcc/hcp hops, side
        jumps), nm; refitted like the landing spread.
    max_step_rel : a baseline step larger than this (a tip change) makes the prediction untrusted.
    landing_sigma_nm : prior landing spread around the aim point, nm (refitted from the scanned landings).
    memory : scanned outcomes kept for the fits (the most recent).
    outlier_nm : an outcome this far from the landing law (a chain that broke although the trace looked
        followed to the end, a side jump) is left out of the fits of k, ℓ and the spread, nm.
    """

    def __init__(self, a_nm: float = A_AG111_NM, *, piezo_scale: float = 1.02, lag_nm: float = 0.08,
                 prior_weight: float = 4.0, end_zone_nm: float = 0.15, min_records: int = 20,
                 margin_nm: float = 0.01, chain_sigma_along_nm: float = 0.02, chain_sigma_perp_nm: float = 0.1,
                 max_step_rel: float = 0.08, landing_sigma_nm: float = 0.06, memory: int = 300,
                 outlier_nm: float = 0.15) -> None:
        if not (0.5 < piezo_scale < 2.0 and 0.0 <= lag_nm < 1.0):
            raise ValueError(f"prior piezo_scale must be in (0.5, 2) and lag_nm in [0, 1), got {piezo_scale}, {lag_nm}")
        self.registry = LatticeRegistry(a_nm)
        self.prior = (1.0 / piezo_scale, lag_nm)
        self.prior_weight = float(prior_weight)
        self.end_zone_nm = float(end_zone_nm)
        self.min_records = int(min_records)
        self.margin_nm = float(margin_nm)
        self.chain_sigma = (float(chain_sigma_along_nm), float(chain_sigma_perp_nm))
        self.max_step_rel = float(max_step_rel)
        self.memory = int(memory)
        self.inv_k, self.lag_nm = self.prior
        self.sigma_nm = float(landing_sigma_nm)
        self._x: list[float] = []
        self._y: list[float] = []
        self.outlier_nm = float(outlier_nm)
        self._landings: dict[str, list[tuple]] = {"end": [], "chain": []}
        self.n_records = 0

    @property
    def piezo_scale(self) -> float:
        """Current estimate of k."""
        return 1.0 / self.inv_k

    @property
    def ready(self) -> bool:
        """Enough scanned outcomes and a fitted lattice registry to trust predictions."""
        return self.n_records >= self.min_records and self.registry.fitted

    def observe_position(self, position_nm: Any) -> None:
        """An adatom position found in a scan (any scan: reset, verification), for the lattice registry."""
        self.registry.add(position_nm)

    def _aim(self, hops: HopTrace, start_nm: np.ndarray, end_nm: np.ndarray) -> tuple[np.ndarray, str, np.ndarray]:
        return self._aim_at(hops.last_fraction, start_nm, end_nm)

    def _aim_at(self, f: float, start_nm: np.ndarray, end_nm: np.ndarray) -> tuple[np.ndarray, str, np.ndarray]:
        v = end_nm - start_nm
        length = float(np.linalg.norm(v))
        u = v / length
        aim = start_nm + f * v * self.inv_k - self.lag_nm * u
        # the last spike near the path's end: the adatom followed the tip and settled near the aim point (a
        # landing hop, or a chain that ended there); otherwise it sits on the site of the last chain hop, whose
        # place along the path the spike marks
        kind = "end" if (1.0 - f) * length * self.inv_k < self.end_zone_nm else "chain"
        return aim, kind, u

    def predict(self, hops: HopTrace, start_nm: Any, end_nm: Any, target_nm: Any | None = None,
                threshold_nm: float | None = None) -> LandingPrediction | None:
        """Predict the adatom's position after a manipulation with hop spikes ``hops``.

        Returns None when there is nothing to predict from (no spike, a tip path shorter than 1 pm) or the
        trace shows a tip change (baseline step > ``max_step_rel``).
        """
        s = np.asarray(start_nm, dtype=float).reshape(2)
        e = np.asarray(end_nm, dtype=float).reshape(2)
        if hops.indices.size == 0 or np.linalg.norm(e - s) < 1e-3 or abs(hops.step_rel) > self.max_step_rel:
            return None
        aim, kind, u = self._aim(hops, s, e)
        if not self.registry.fitted:
            return LandingPrediction(aim, None, kind, aim, int(hops.indices.size))
        sites = self.registry.sites_near(aim, 0.4)
        w = self._weights(sites, aim, u, kind)
        pos = sites[int(np.argmax(w))]
        p = None
        if target_nm is not None and threshold_nm is not None:
            ok = np.linalg.norm(sites - np.asarray(target_nm, float).reshape(2), axis=1) < threshold_nm - self.margin_nm
            p = float(w[ok].sum() / w.sum())
        return LandingPrediction(pos, p, kind, aim, int(hops.indices.size), float(w.max() / w.sum()))

    def _weights(self, sites: np.ndarray, aim: np.ndarray, u: np.ndarray, kind: str, sigma: float | None = None):
        d = sites - aim
        if kind == "end":
            sg = self.sigma_nm if sigma is None else sigma
            ll = -np.sum(d**2, axis=1) / (2 * sg**2)
        else:
            n = np.array([-u[1], u[0]])
            sp = self.chain_sigma[1] if sigma is None else sigma
            ll = -(d @ u) ** 2 / (2 * self.chain_sigma[0] ** 2) - (d @ n) ** 2 / (2 * sp**2)
        w = np.exp(ll - ll.max())
        return w

    def record(self, hops: HopTrace, start_nm: Any, end_nm: Any, before_nm: Any, after_nm: Any) -> None:
        """Learn from a manipulation whose before and after positions both come from scans (nm)."""
        s = np.asarray(start_nm, dtype=float).reshape(2)
        e = np.asarray(end_nm, dtype=float).reshape(2)
        after = np.asarray(after_nm, dtype=float).reshape(2)
        before = np.asarray(before_nm, dtype=float).reshape(2)
        if (hops.indices.size == 0 or np.linalg.norm(e - s) < 1e-3 or abs(hops.step_rel) > self.max_step_rel
                or np.linalg.norm(after - before) < 0.1):
            return  # nothing moved, or nothing to learn the landing law from
        v = e - s
        length = float(np.linalg.norm(v))
        u = v / length
        self._x.append(hops.last_fraction * length)
        self._y.append(float((after - s) @ u))
        del self._x[:-self.memory], self._y[:-self.memory]
        self.n_records += 1
        self._fit_scale_and_lag()
        kind = self._aim(hops, s, e)[1]
        self._landings[kind].append((after, s, e, hops.last_fraction))
        del self._landings[kind][:-self.memory]
        self._fit_sigma(kind)

    def _fit_scale_and_lag(self) -> None:
        """y = x/k − ℓ by weighted least squares, the prior as pseudo-observations at x = 0.5 and 1.5 nm, then
        refitted without the outcomes more than ``outlier_nm`` off (a chain that broke although the trace
        looked followed, a side jump: they say nothing about the landing law and would pull the fit)."""
        px = np.array([0.5, 1.5])
        x = np.concatenate([np.asarray(self._x), px])
        y = np.concatenate([np.asarray(self._y), self.prior[0] * px - self.prior[1]])
        w0 = np.concatenate([np.ones(len(self._x)), np.full(2, self.prior_weight / 2)])
        sol = np.array([self.inv_k, self.lag_nm])  # the outliers are judged from the last fit first
        for _ in range(3):
            keep = np.abs(y - (sol[0] * x - sol[1])) <= self.outlier_nm
            keep[-2:] = True
            wts = np.where(keep, w0, 0.0)
            a = np.stack([x, -np.ones_like(x)], 1) * np.sqrt(wts)[:, None]
            sol, *_ = np.linalg.lstsq(a, y * np.sqrt(wts), rcond=None)
        if 0.8 < sol[0] < 1.25 and -0.1 < sol[1] < 0.4:
            self.inv_k, self.lag_nm = float(sol[0]), float(sol[1])

    def _fit_sigma(self, kind: str) -> None:
        """Spread (landing, or across the path for a chain) by maximum likelihood of the observed sites among
        the candidates (needs a registry)."""
        if not self.registry.fitted or len(self._landings[kind]) < 5:
            return
        data = []
        for obs, s, e, f in self._landings[kind][-100:]:
            aim, _kind, u = self._aim_at(f, s, e)
            if np.linalg.norm(obs - aim) <= self.outlier_nm:  # with the current k and ℓ; outliers as above
                data.append((aim, obs, u))
        if len(data) < 5:
            return
        grid = np.array([0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.1, 0.12, 0.15])
        ll = np.zeros(len(grid))
        for aim, obs, u in data:
            sites = self.registry.sites_near(aim, 0.4)
            if len(sites) == 0:
                continue
            j = int(np.argmin(np.linalg.norm(sites - obs, axis=1)))
            for g, sg in enumerate(grid):
                w = self._weights(sites, aim, u, kind, sg)
                ll[g] += math.log(max(w[j] / w.sum(), 1e-300))
        best = float(grid[int(np.argmax(ll))])
        if kind == "end":
            self.sigma_nm = best
        else:
            self.chain_sigma = (self.chain_sigma[0], best)

    def __repr__(self) -> str:
        return (f"LandingPredictor(k={self.piezo_scale:.4f}, lag_nm={self.lag_nm:.4f}, sigma_nm={self.sigma_nm}, "
                f"chain_sigma_perp_nm={self.chain_sigma[1]}, "
                f"records={self.n_records}, registry_fitted={self.registry.fitted})")
