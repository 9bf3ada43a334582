"""Bidirectional TPS-RPM in plain float64 NumPy/SciPy, one registration at a time.

The classic CPU way of running the algorithm of :func:`tpsn_jax.tps_rpm_bij`
(the reference ``lfd`` conventions: log-spaced schedules, median-scale
initialisation, bidirectional E-step, outlier Sinkhorn, weighted TPS refits
with rotation regularisation), written independently of the library: the
Sinkhorn runs on probabilities, and each fit solves the least-squares
problem in the null space of the side conditions by dense normal equations
(``scipy.linalg.solve``), as the reference's ``tps_fit3`` does.  It is the
speed baseline of ``benchmarks/run.py`` and a float64 check of its results.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


def kernel(a, b):
    """TPS kernel matrix: ``-r`` in 3-D, ``r^2 log r`` in 2-D (``(len(a), len(b))``)."""
    r2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    if a.shape[1] == 3:
        return -np.sqrt(r2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r2 > 0, 0.5 * r2 * np.log(np.where(r2 > 0, r2, 1.0)), 0.0)


class Spline:
    """``f(p) = K(p, ctrl) w + [1, p] aff`` (row 0 of ``aff`` the translation)."""

    def __init__(self, ctrl, w, aff):
        self.ctrl, self.w, self.aff = ctrl, w, aff

    def __call__(self, p):
        return kernel(p, self.ctrl) @ self.w + np.c_[np.ones(len(p)), p] @ self.aff


def prepare(x):
    """Centre-only parts of the fit: kernel, affine basis and side-condition null space."""
    n = len(x)
    k = kernel(x, x)
    p = np.c_[np.ones(n), x]
    null = scipy.linalg.null_space(p.T)                      # (n, n - d - 1), w = null @ z
    kn = k @ null
    return k, p, null, kn, np.c_[kn, p], null.T @ kn


def fit(x, y, wt, bend, rot, pre=None):
    """Weighted TPS fit with side conditions, by normal equations in the null space.

    Minimises ``sum_i wt_i |f(x_i) - y_i|^2 + bend tr(w^T K w) + sum_a rot_a |B_a - e_a|^2``;
    ``pre`` is :func:`prepare` of ``x`` (computed here if None).
    """
    d = x.shape[1]
    k, p, null, kn, basis, nkn = prepare(x) if pre is None else pre
    r_full = np.zeros(d + 1)
    r_full[1:] = rot
    reg = np.zeros((basis.shape[1],) * 2)
    reg[: null.shape[1], : null.shape[1]] = bend * nkn
    reg[null.shape[1]:, null.shape[1]:] = np.diag(r_full)
    lhs = basis.T @ (wt[:, None] * basis) + reg
    prior = np.zeros((basis.shape[1], d))
    prior[null.shape[1] + 1:] = np.eye(d) * rot[:, None]
    rhs = basis.T @ (wt[:, None] * y) + prior
    sol = scipy.linalg.solve(lhs, rhs, assume_a="sym")
    return Spline(x, null @ sol[: null.shape[1]], sol[null.shape[1]:])


def objective(f, x, y, wt, bend, rot):
    """The three terms of the fit objective (residual, bend, rotation)."""
    res = f(x) - y
    k = kernel(x, x)
    lin = f.aff[1:]
    return [float((wt[:, None] * res ** 2).sum()), float(bend * (f.w * (k @ f.w)).sum()),
            float((rot[:, None] * (lin - np.eye(x.shape[1])) ** 2).sum())]


def balance(prob, n_iter, prior, frac):
    """Outlier Sinkhorn (column then row updates) on the padded probability matrix."""
    n, m = prob.shape
    full = np.empty((n + 1, m + 1))
    full[:n, :m] = prob
    full[:n, m] = prior
    full[n, :m] = prior
    full[n, m] = np.sqrt(prior * n * prior * m)
    a = np.r_[np.ones(n), m * frac]
    b = np.r_[np.ones(m), n * frac]
    r = np.ones(n + 1)
    for _ in range(n_iter):
        c = b / (full.T @ r)
        r = a / (full @ c)
    return (r[:, None] * full * c[None, :])[:n, :m]


def loglinspace(a, b, num):
    return np.exp(np.linspace(np.log(a), np.log(b), num)) if num > 1 else np.array([b])


def tps_rpm_bij(x, y, *, n_iter=20, bend_init=0.1, bend_final=1e-4, temp_init=0.01,
                temp_final=1e-4, rot=(1e-4, 1e-4, 1e-1), outlier_prior=0.1, outlier_frac=1e-2,
                sinkhorn_iters=10):
    """Bidirectional TPS-RPM of ``x`` onto ``y`` (float64): ``(f, g, corr, cost)``."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    n, d = x.shape
    m = len(y)
    rot = np.asarray(rot, float)[:d]
    ext_x, ext_y = np.ptp(x, axis=0), np.ptp(y, axis=0)
    ok = (ext_x > 0) & (ext_y > 0)
    scale = np.where(ok, ext_y / np.where(ok, ext_x, 1.0), 1.0)
    trans = np.median(y, axis=0) - np.median(x, axis=0) * scale
    f = Spline(x, np.zeros((n, d)), np.r_[trans[None], np.diag(scale)])
    g = Spline(y, np.zeros((m, d)), np.r_[(-trans / scale)[None], np.diag(1 / scale)])
    bends = loglinspace(bend_init, bend_final, n_iter)
    temps = loglinspace(temp_init, temp_final, n_iter)
    corr = cost = None
    pre_x, pre_y = prepare(x), prepare(y)
    for bend, temp in zip(bends, temps):
        fx, gy = f(x), g(y)
        fwd = ((fx[:, None] - y[None]) ** 2).sum(-1)
        inv = ((x[:, None] - gy[None]) ** 2).sum(-1)
        prob = np.exp(-(fwd / n + inv / m) / (2 * temp * (1 / n + 1 / m)))
        corr = balance(prob, sinkhorn_iters, outlier_prior, outlier_frac)
        wt_n = corr.sum(1)
        targ_n = np.where(wt_n[:, None] > 0, corr @ y / np.where(wt_n > 0, wt_n, 1)[:, None], 0)
        wt_m = corr.sum(0)
        targ_m = np.where(wt_m[:, None] > 0, corr.T @ x / np.where(wt_m > 0, wt_m, 1)[:, None], 0)
        f = fit(x, targ_n, wt_n / n, bend, rot, pre_x)
        g = fit(y, targ_m, wt_m / m, bend, rot, pre_y)
        cost = (objective(f, x, targ_n, wt_n / n, bend, rot)
                + objective(g, y, targ_m, wt_m / m, bend, rot))
    return f, g, corr, np.asarray(cost)
