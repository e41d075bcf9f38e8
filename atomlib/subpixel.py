"""Least-squares fits of isotropic Gaussian bumps, the numerics under :mod:`atomlib.vision`.

* :func:`fit_log_quadratic` — one bump in closed form (a quadratic in ``ln z``);
* :func:`joint_fit` — a group of overlapping bumps, each with its own width (Levenberg–Marquardt on separable
  normal equations); :func:`refine_peaks` applies both to an image's peaks;
* :func:`fit_bounded` — bumps sharing one width (fitted or fixed) with bounded heights (Levenberg–Marquardt
  with clipped parameters), for splitting unresolved pairs (:func:`atomlib.vision.resolve_pairs`);
* :func:`render_gaussians` — the model image of given bumps.

:func:`joint_fit` and :func:`fit_bounded` are two fitters on purpose: they differ in model (a width per bump
vs one shared width), bounds, damping and stopping rule, and the positions each gives differ at the 1e-4 nm
level; the builder's pair resolution and the detector are each calibrated with their own.

Arrays are ``[row, column]`` with ``ys`` the row and ``xs`` the column pixel centres, nm.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["fit_bounded", "fit_log_quadratic", "joint_fit", "refine_peaks", "render_gaussians"]

# Bumps closer than this many σ pull each other's single fits (by ≈ d·exp(−d²/2σ²), < 1 pm beyond 4 σ) and
# are fitted jointly; a joint fit covers every bump out to _FIT_RADIUS_SIGMA σ, the pixels that carry nearly
# all the positional information (the gradient of a Gaussian peaks at 1 σ).
_OVERLAP_SIGMA = 4.0
_FIT_RADIUS_SIGMA = 2.0


def fit_log_quadratic(
    patch: np.ndarray, gx: np.ndarray, gy: np.ndarray, x_ref: float, y_ref: float, select: np.ndarray
) -> tuple[float, float, float, float] | None:
    """Fit one Gaussian bump in closed form: weighted least squares of a quadratic to ln z on ``select``.

    ``ln z = c0 + c1·u + c2·v + c3·u² + c4·v² + c5·u·v`` (u, v relative to ``x_ref``, ``y_ref``) is exact for
    an anisotropic Gaussian. Weighting the log residuals by z makes the fit equivalent, to first order, to
    least squares on z itself with uniform noise, so that faint pixels do not dominate.

    Returns ``(x, y, height, sigma)`` in nm (``sigma``: the isotropic equivalent), or None if the selection is
    too small or its shape is not a bump (Hessian not negative definite).
    """
    rr, cc = np.divmod(np.flatnonzero(select), select.shape[1])
    if rr.size < 8:
        return None
    vals = patch[rr, cc].astype(np.float64)
    u = gx[cc] - x_ref
    v = gy[rr] - y_ref
    design = np.empty((rr.size, 6))
    design[:, 0] = vals
    design[:, 1] = u * vals
    design[:, 2] = v * vals
    design[:, 3] = u * design[:, 1]
    design[:, 4] = v * design[:, 2]
    design[:, 5] = u * design[:, 2]
    # Normal equations: 6 unknowns, a few hundred pixels — well conditioned in nm units, and much faster
    # than a general lstsq.
    try:
        coef = np.linalg.solve(design.T @ design, design.T @ (vals * np.log(vals)))
    except np.linalg.LinAlgError:  # degenerate selection, e.g. all pixels on one line
        return None
    hxx, hyy, hxy = 2.0 * coef[3], 2.0 * coef[4], coef[5]
    det = hxx * hyy - hxy * hxy
    if not (hxx < 0 and hyy < 0 and det > 0):
        return None
    gxv, gyv = coef[1], coef[2]
    # Centre where the gradient vanishes: H · d0 = −g (2 × 2, by hand).
    dx0 = -(hyy * gxv - hxy * gyv) / det
    dy0 = -(hxx * gyv - hxy * gxv) / det
    log_h = coef[0] + 0.5 * (gxv * dx0 + gyv * dy0)
    # A nearly flat selection gives a tiny curvature and a centre (and height) far off: not a bump.
    span = float(max(np.ptp(u), np.ptp(v), 1e-12))
    if not (math.isfinite(log_h) and log_h < 2.0 and abs(dx0) <= span and abs(dy0) <= span):
        return None
    sigma = math.sqrt(-2.0 / (hxx + hyy))  # H = −I/σ² for an isotropic bump
    return x_ref + dx0, y_ref + dy0, math.exp(log_h), sigma


def joint_fit(
    img: np.ndarray, xs: np.ndarray, ys: np.ndarray, init: np.ndarray, window_nm: float, max_iterations: int
) -> np.ndarray:
    """Least-squares fit of a sum of isotropic Gaussians to a group of overlapping bumps (Levenberg–Marquardt).

    ``init`` is ``(k, 4)``: x, y, height, sigma (nm) per bump. The fit covers the rectangle that holds every
    bump out to 2 σ (at most ``window_nm``). Returns the fitted ``(k, 4)`` parameters, or ``init`` unchanged
    if the fit runs off to something implausible (a bump leaving its window, a non-positive height or width).

    An isotropic Gaussian is separable, ``h · ey[row] · ex[col]``, and so is every column of the Jacobian
    (the σ derivative is a sum of two separable terms). The normal equations then follow from 1-D dot
    products and a single matrix product with the residual image, instead of from a pixels × parameters
    Jacobian: a few tens of microseconds per iteration.
    """
    k = len(init)
    reach = np.minimum(_FIT_RADIUS_SIGMA * init[:, 3], window_nm)
    c0, c1 = np.searchsorted(xs, [np.min(init[:, 0] - reach), np.max(init[:, 0] + reach)])
    r0, r1 = np.searchsorted(ys, [np.min(init[:, 1] - reach), np.max(init[:, 1] + reach)])
    gx, gy = xs[c0:c1], ys[r0:r1]
    patch = img[r0:r1, c0:c1]
    # Five separable parts per bump (x, y, height, σ via x, σ via y) → its four parameters.
    parts_to_params = np.zeros((4 * k, 5 * k))
    for i in range(k):
        parts_to_params[4 * i + np.array([0, 1, 2, 3, 3]), 5 * i + np.arange(5)] = 1.0

    def evaluate(theta: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        dx = gx[None, :] - theta[:, 0:1]  # (k, cols)
        dy = gy[None, :] - theta[:, 1:2]  # (k, rows)
        inv_s2 = 1.0 / (theta[:, 3:4] * theta[:, 3:4])
        ex = np.exp(-0.5 * inv_s2 * dx * dx)
        ey = np.exp(-0.5 * inv_s2 * dy * dy)
        hy = theta[:, 2:3] * ey
        res = patch - hy.T @ ex
        return res, (dx, dy, inv_s2, ex, ey, hy)

    theta = init.astype(float).copy()
    res, state = evaluate(theta)
    cost = float(np.vdot(res, res))
    lam = 1e-3
    u = np.empty((k, 5, gy.size))
    v = np.empty((k, 5, gx.size))
    for _ in range(max_iterations):
        dx, dy, inv_s2, ex, ey, hy = state
        inv_s = np.sqrt(inv_s2)
        # Row factors u and column factors v of the five parts: x, y, height, σ via x, σ via y.
        u[:, 0] = u[:, 2] = u[:, 3] = ey
        np.multiply(hy * dy, inv_s2, out=u[:, 1])
        np.multiply(u[:, 1] * dy, inv_s, out=u[:, 4])
        v[:, 1] = v[:, 2] = v[:, 4] = ex
        np.multiply(theta[:, 2:3] * ex * dx, inv_s2, out=v[:, 0])
        np.multiply(v[:, 0] * dx, inv_s, out=v[:, 3])
        u2, v2 = u.reshape(5 * k, -1), v.reshape(5 * k, -1)
        # Σ_pixels J_a J_b = (Σ_rows u_a u_b)·(Σ_cols v_a v_b);  Σ_pixels J_a res = u_a · res · v_a.
        jtj = parts_to_params @ ((u2 @ u2.T) * (v2 @ v2.T)) @ parts_to_params.T
        jtr = parts_to_params @ np.einsum("ij,ij->i", u2 @ res, v2)
        diagonal = jtj.diagonal().copy()
        while True:  # Levenberg–Marquardt: damp until the step lowers the cost
            jtj.flat[:: 4 * k + 1] = diagonal * (1.0 + lam)
            try:
                step = np.linalg.solve(jtj, jtr).reshape(k, 4)
            except np.linalg.LinAlgError:  # no pixels constrain some parameter
                return init
            trial = theta + step
            if np.all(trial[:, 2:] > 0):
                t_res, t_state = evaluate(trial)
                t_cost = float(np.vdot(t_res, t_res))
                if t_cost <= cost:
                    break
            lam *= 10.0
            if lam > 1e6:
                return theta if _sane(theta, init, window_nm) else init
        theta, cost, res, state = trial, t_cost, t_res, t_state
        lam = max(lam * 0.1, 1e-7)
        # Near the optimum steps shrink 15–30× per iteration: after one below 5e-3 nm the error is < 5e-4 nm.
        if np.abs(step[:, :2]).max() < 5e-3:
            break
    return theta if _sane(theta, init, window_nm) else init


def _sane(theta: np.ndarray, init: np.ndarray, window_nm: float) -> bool:
    moved = np.hypot(theta[:, 0] - init[:, 0], theta[:, 1] - init[:, 1])
    return bool(np.all(moved <= window_nm) and np.all(theta[:, 2:] > 0))


def _groups(linked: np.ndarray) -> list[list[int]]:
    """Connected components (lists of indices) of a symmetric boolean adjacency matrix; few nodes."""
    label = list(range(len(linked)))
    for i, j in zip(*np.nonzero(linked)):
        a, b = label[i], label[j]
        if a != b:
            label = [a if v == b else v for v in label]
    groups: dict[int, list[int]] = {}
    for i, v in enumerate(label):
        groups.setdefault(v, []).append(i)
    return list(groups.values())


def refine_peaks(
    img: np.ndarray,
    pk: np.ndarray,
    pixel_nm: float,
    window_nm: float,
    fit_fraction: float,
    max_iterations: int,
) -> np.ndarray:
    """Sub-pixel ``(n, 2)`` positions (nm from the image corner) of the peak pixels ``pk`` of a levelled image,
    without input checks (see :func:`atomlib.vision.refine_subpixel` for the method and the arguments)."""
    n_rows, n_cols = img.shape
    xs = (np.arange(n_cols) + 0.5) * pixel_nm
    ys = (np.arange(n_rows) + 0.5) * pixel_nm
    w_px = math.ceil(window_nm / pixel_nm)
    offs_nm = np.arange(-w_px, w_px + 1) * pixel_nm
    disc = offs_nm[:, None] ** 2 + offs_nm[None, :] ** 2 <= window_nm * window_nm  # the window, centred
    # Few peaks: per-peak bookkeeping in plain Python floats is faster than tiny numpy arrays.
    peaks = pk.tolist()
    centres = [((c + 0.5) * pixel_nm, (r + 0.5) * pixel_nm) for r, c in peaks]
    n = len(peaks)
    dist = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            dist[i, j] = dist[j, i] = math.dist(centres[i], centres[j])

    # 1. Closed-form fit of each bump on its own.
    fits = np.empty((n, 4))  # x, y, height, sigma (nm); sigma NaN where the fit failed
    for i, (r, c) in enumerate(peaks):
        r0, r1 = max(r - w_px, 0), min(r + w_px + 1, n_rows)
        c0, c1 = max(c - w_px, 0), min(c + w_px + 1, n_cols)
        gx, gy = xs[c0:c1], ys[r0:r1]
        patch = img[r0:r1, c0:c1]
        x_ref, y_ref = centres[i]
        peak_h = float(img[r, c])
        # The top of the bump (and never a pixel at or below 0, whose log is undefined).
        threshold = max(fit_fraction * peak_h, 1e-9)
        select = disc[r0 - r + w_px : r1 - r + w_px, c0 - c + w_px : c1 - c + w_px] & (patch > threshold)
        for j in range(n):
            if dist[i, j] < 2.0 * window_nm:
                # Give each pixel to its nearest peak (a Voronoi split) so a neighbour's top stays out:
                # |p − c_i| < |p − c_j|  ⇔  2 p·(c_j − c_i) < |c_j|² − |c_i|².
                xj, yj = centres[j]
                bound = xj * xj + yj * yj - x_ref * x_ref - y_ref * y_ref
                select &= (2.0 * (yj - y_ref) * gy)[:, None] + (2.0 * (xj - x_ref) * gx)[None, :] < bound
        fit = fit_log_quadratic(patch, gx, gy, x_ref, y_ref, select)
        # A centre off the window means the fit extrapolated (e.g. a bump clipped by the frame edge):
        # keep the pixel centre then.
        if fit is None or math.hypot(fit[0] - x_ref, fit[1] - y_ref) > window_nm:
            fits[i] = x_ref, y_ref, max(peak_h, 1e-6), np.nan
        else:
            fits[i] = fit
    if n == 1:
        return fits[:, :2].copy()

    # 2. Bumps that overlap pull each other's single fits (the Voronoi half of a bump plus the neighbour's
    # flank): refit each such group jointly, starting from the single fits.
    sigma = fits[:, 3]
    failed = ~np.isfinite(sigma)
    if failed.any():  # no width from a failed fit: assume the others' typical width
        fits[failed, 3] = float(np.median(sigma[~failed])) if not failed.all() else 0.25 * window_nm
    overlap = dist < _OVERLAP_SIGMA * np.maximum(fits[:, 3][:, None], fits[:, 3][None, :])
    out = fits[:, :2].copy()
    if overlap.any():
        for members in _groups(overlap):
            if len(members) > 1:
                out[members] = joint_fit(img, xs, ys, fits[members], window_nm, max_iterations)[:, :2]
    return out


def fit_bounded(w: np.ndarray, gx: np.ndarray, gy: np.ndarray, init: np.ndarray, sigma: float | None,
                   bounds_h=(0.0, 1.0)) -> tuple[np.ndarray, float]:
    """Least-squares fit of k isotropic Gaussians to a window (analytic Jacobian, few evaluations).

    ``init`` is (k, 3): x, y, h (nm) per bump; ``sigma`` fixed when given, else fitted (one common σ, init 0.35 nm).
    Returns the fitted (k, 3) (plus σ appended as a last row when fitted) and the residual sum of squares.
    """
    k = len(init)
    free_sigma = sigma is None
    x0 = np.concatenate([init.ravel(), [0.35] if free_sigma else []])
    X, Y = np.meshgrid(gx, gy)
    X, Y = X.ravel(), Y.ravel()
    z = w.ravel()

    def parts(t):
        s = t[-1] if free_sigma else sigma
        th = t[: 3 * k].reshape(k, 3)
        dx = X[None] - th[:, :1]
        dy = Y[None] - th[:, 1:2]
        e = np.exp(-(dx * dx + dy * dy) / (2 * s * s))
        return s, th, dx, dy, e

    def res(t):
        _s, th, _dx, _dy, e = parts(t)
        return (th[:, 2:3] * e).sum(axis=0) - z

    def jac(t):
        s, th, dx, dy, e = parts(t)
        he = th[:, 2:3] * e
        cols = [he * dx / s**2, he * dy / s**2, e]
        J = np.stack(cols, axis=1).reshape(3 * k, -1).T
        if free_sigma:
            J = np.concatenate([J, (he * (dx * dx + dy * dy) / s**3).sum(axis=0)[:, None]], axis=1)
        return J

    lo = np.tile([-np.inf, -np.inf, bounds_h[0]], k)
    hi = np.tile([np.inf, np.inf, bounds_h[1]], k)
    if free_sigma:
        lo, hi = np.append(lo, 0.1), np.append(hi, 1.0)
    # Levenberg–Marquardt on the normal equations (≤ 7 unknowns), parameters clipped to their bounds.
    t = np.clip(x0, lo, hi)
    r = res(t)
    ssr = float(r @ r)
    lam = 1e-3
    for _ in range(40):
        J = jac(t)
        A = J.T @ J
        g = J.T @ r
        try:
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
        except np.linalg.LinAlgError:
            break
        t_new = np.clip(t + step, lo, hi)
        r_new = res(t_new)
        ssr_new = float(r_new @ r_new)
        if ssr_new < ssr:
            done = ssr - ssr_new < 1e-10 * max(ssr, 1e-30)
            t, r, ssr, lam = t_new, r_new, ssr_new, lam / 3
            if done:
                break
        else:
            lam *= 4
            if lam > 1e8:
                break

    out = t[: 3 * k].reshape(k, 3)
    if free_sigma:
        out = np.concatenate([out, [[t[-1], 0.0, 0.0]]])
    return out, float(np.sum(r ** 2))


def _gaussian(gx: np.ndarray, gy: np.ndarray, x: float, y: float, h: float, s: float) -> np.ndarray:
    return h * np.exp(-((gy[:, None] - y) ** 2 + (gx[None, :] - x) ** 2) / (2 * s * s))


def render_gaussians(gx: np.ndarray, gy: np.ndarray, atoms: np.ndarray, heights: np.ndarray, sigma: float) -> np.ndarray:
    """Sum of isotropic Gaussians on the grid (gy rows × gx columns), each evaluated within 4 σ only."""
    out = np.zeros((len(gy), len(gx)))
    reach = 4 * sigma
    for (x, y), h in zip(atoms, heights):
        c0, c1 = np.searchsorted(gx, [x - reach, x + reach])
        r0, r1 = np.searchsorted(gy, [y - reach, y + reach])
        if c0 < c1 and r0 < r1:
            out[r0:r1, c0:c1] += _gaussian(gx[c0:c1], gy[r0:r1], x, y, h, sigma)
    return out
