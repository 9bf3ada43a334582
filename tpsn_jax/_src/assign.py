r"""Soft correspondences: Sinkhorn balancing with an outlier row and column.

Semantics of the reference ``balance_matrix3`` (lfd).  The first sweep runs in
the log domain, so that float32 does not underflow at low temperature; the
matrix it leaves is scaled to unit row maxima and the remaining sweeps run as
matrix-vector products in the exponential domain (the same recursion, see
:func:`outlier_sinkhorn_full`; :func:`outlier_sinkhorn_log` keeps every sweep
in the log domain).  The
``(n + 1, m + 1)`` matrix is

.. math:: P = \begin{bmatrix} p_{nm} & \rho^{row}_n \\
                               (\rho^{col}_m)^T & \sqrt{\textstyle\sum \rho^{row} \sum \rho^{col}}
              \end{bmatrix}

with target marginals ``a = [1, ..., 1, m * outlier_frac]`` (rows) and
``b = [1, ..., 1, n * outlier_frac]`` (columns).  Starting from unit row
scalings ``r = 1``, each sweep sets ``c = b / (P^T r)`` then
``r = a / (P c)``; the result is the inlier block of ``diag(r) P diag(c)``.
Because the row update comes last, rows (including the outlier row) match
``a`` to rounding after the last sweep, while columns are only approximately
balanced.  With masks, ``n`` and ``m`` are the numbers of valid points, the
prior sums run over valid points, and padded rows/columns are exactly 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import validate
from tpsn_jax._src.linalg import mm


class SinkhornResult(NamedTuple):
    """Full output of the outlier Sinkhorn.

    Attributes:
      corr_nm: ``(n, m)`` inlier block of the balanced matrix.
      row_outlier_n: ``(n,)`` mass of each row in the outlier column.
      col_outlier_m: ``(m,)`` mass of each column in the outlier row.
      col_error: sum over all ``m + 1`` columns of ``|column sum - b|``
        after the last sweep (rows are exact).
    """

    corr_nm: jax.Array
    row_outlier_n: jax.Array
    col_outlier_m: jax.Array
    col_error: jax.Array


def _safe_lse(x, valid, axis):
    """logsumexp over ``axis`` of entries where ``valid``; 0 where none is valid.

    Padded entries become ``-inf`` (exactly zero mass); a line with no valid
    entry is replaced by zeros before the reduction so that neither the value
    nor its gradient is NaN.
    """
    neg_inf = jnp.asarray(-jnp.inf, x.dtype)
    any_valid = jnp.any(valid, axis=axis, keepdims=True)
    x = jnp.where(valid, x, neg_inf)
    x = jnp.where(any_valid, x, jnp.zeros_like(x))
    out = jax.nn.logsumexp(x, axis=axis, keepdims=True)
    out = jnp.where(any_valid, out, jnp.zeros_like(out))
    return jnp.squeeze(out, axis=axis)


def _outlier_problem(log_p_nm, row_prior_n, col_prior_m, outlier_frac, row_mask_n, col_mask_m):
    """The ``(n + 1, m + 1)`` log-matrix, its validity pattern and log-marginals."""
    n, m = log_p_nm.shape
    dt = log_p_nm.dtype
    neg_inf = jnp.asarray(-jnp.inf, dt)
    n_valid = jnp.sum(row_mask_n.astype(dt))
    m_valid = jnp.sum(col_mask_m.astype(dt))
    safe_row_prior = jnp.where(row_mask_n, row_prior_n, jnp.ones_like(row_prior_n))
    safe_col_prior = jnp.where(col_mask_m, col_prior_m, jnp.ones_like(col_prior_m))
    log_row_prior = jnp.where(row_mask_n, jnp.log(safe_row_prior), neg_inf)
    log_col_prior = jnp.where(col_mask_m, jnp.log(safe_col_prior), neg_inf)
    sum_row = jnp.sum(jnp.where(row_mask_n, row_prior_n, jnp.zeros_like(row_prior_n)))
    sum_col = jnp.sum(jnp.where(col_mask_m, col_prior_m, jnp.zeros_like(col_prior_m)))
    log_corner = 0.5 * (jnp.log(sum_row) + jnp.log(sum_col))
    pair_nm = row_mask_n[:, None] & col_mask_m[None, :]
    log_P = jnp.concatenate([
        jnp.concatenate([jnp.where(pair_nm, log_p_nm, neg_inf), log_row_prior[:, None]], axis=1),
        jnp.concatenate([log_col_prior, log_corner[None]])[None, :],
    ], axis=0)
    valid_N = jnp.concatenate([row_mask_n, jnp.ones((1,), bool)])
    valid_M = jnp.concatenate([col_mask_m, jnp.ones((1,), bool)])
    log_a_N = jnp.concatenate([jnp.zeros((n,), dt), jnp.log(m_valid * outlier_frac)[None]])
    log_b_M = jnp.concatenate([jnp.zeros((m,), dt), jnp.log(n_valid * outlier_frac)[None]])
    return log_P, valid_N, valid_M, log_a_N, log_b_M


def _finish(full_NM, valid_M, log_b_M, n, m) -> SinkhornResult:
    col_sum_M = jnp.sum(full_NM, axis=0)
    b_M = jnp.exp(log_b_M)
    col_error = jnp.sum(jnp.where(valid_M, jnp.abs(col_sum_M - b_M), jnp.zeros_like(b_M)))
    return SinkhornResult(full_NM[:n, :m], full_NM[:n, m], full_NM[n, :m], col_error)


def _safe_div(num, den, valid):
    """``num / den`` where ``valid & (den > 0)``, else 0 (value and gradient finite)."""
    ok = valid & (den > 0)
    return jnp.where(ok, num / jnp.where(ok, den, jnp.ones_like(den)), jnp.zeros_like(num))


def outlier_sinkhorn_full(log_p_nm, row_prior_n, col_prior_m, outlier_frac, n_iter: int,
                          row_mask_n, col_mask_m) -> SinkhornResult:
    """Traceable core of :func:`outlier_sinkhorn` (priors already ``(n,)``/``(m,)``).

    The first column update runs in the log domain; its scaled matrix
    ``K = diag(e^{-u}) P diag(c_1)`` (``u`` the row maxima, so every row of
    ``K`` has a largest entry 1 and every column keeps at least its share of
    the mass) is then balanced in the exponential domain, where each further
    sweep is two matrix-vector products instead of two log-sum-exps.  This is
    the same recursion (``c_t / c_1 = b / (K^T rho_{t-1})``,
    ``rho_t = e^u r_t = a / (K c_t / c_1)``), exact in real arithmetic; the
    only entries that underflow are below ``tiny`` relative to their row's
    largest entry after the first sweep, whose mass in the result is below
    float rounding.
    """
    n, m = log_p_nm.shape
    dt = log_p_nm.dtype
    neg_inf = jnp.asarray(-jnp.inf, dt)
    log_P, valid_N, valid_M, log_a_N, log_b_M = _outlier_problem(
        log_p_nm, row_prior_n, col_prior_m, outlier_frac, row_mask_n, col_mask_m)
    valid_NM = valid_N[:, None] & valid_M[None, :]
    # first column update from r = 1, in the log domain
    log_r0_N = jnp.where(valid_N, jnp.zeros((n + 1,), dt), neg_inf)
    lse_M = _safe_lse(log_P + log_r0_N[:, None], valid_NM, axis=0)
    log_c_M = jnp.where(valid_M, log_b_M - lse_M, neg_inf)
    log_q_NM = jnp.where(valid_NM, log_P + log_c_M[None, :], neg_inf)
    row_ok_N = jnp.any(valid_NM & (log_q_NM > neg_inf), axis=1)
    u_N = jnp.where(row_ok_N, jnp.max(log_q_NM, axis=1), jnp.zeros((n + 1,), dt))
    keep_NM = valid_NM & row_ok_N[:, None]
    # entries below the smallest normal number (relative to their row's largest, 1) carry
    # no mass at this precision; flushing them keeps subnormal arithmetic out of the sweeps
    shifted_NM = jnp.where(keep_NM, log_q_NM - u_N[:, None], jnp.zeros_like(log_q_NM))
    keep_NM = keep_NM & (shifted_NM > jnp.log(jnp.finfo(dt).tiny))
    k_NM = jnp.where(keep_NM, jnp.exp(shifted_NM), jnp.zeros_like(log_q_NM))
    a_N = jnp.where(valid_N, jnp.exp(log_a_N), jnp.zeros_like(log_a_N))
    b_M = jnp.where(valid_M, jnp.exp(log_b_M), jnp.zeros_like(log_b_M))
    rho_N = _safe_div(a_N, jnp.sum(k_NM, axis=1), valid_N)

    def sweep(rho_N, _):
        gam_M = _safe_div(b_M, mm(rho_N, k_NM), valid_M)
        rho_N = _safe_div(a_N, mm(k_NM, gam_M), valid_N)
        return rho_N, gam_M

    gam_M = jnp.where(valid_M, jnp.ones((m + 1,), dt), jnp.zeros((m + 1,), dt))
    if n_iter > 1:
        rho_N, gam_M = jax.lax.fori_loop(0, n_iter - 1, lambda _, c: sweep(c[0], None),
                                         (rho_N, gam_M))
    full_NM = rho_N[:, None] * k_NM * gam_M[None, :]
    return _finish(full_NM, valid_M, log_b_M, n, m)


def outlier_sinkhorn_log(log_p_nm, row_prior_n, col_prior_m, outlier_frac, n_iter: int,
                          row_mask_n, col_mask_m) -> SinkhornResult:
    """Every sweep in the log domain (the plain path; :func:`outlier_sinkhorn_full` is faster).

    Same arguments and result as :func:`outlier_sinkhorn_full`; kept as the
    reference the fast path is tested against.
    """
    n, m = log_p_nm.shape
    dt = log_p_nm.dtype
    neg_inf = jnp.asarray(-jnp.inf, dt)
    log_P, valid_N, valid_M, log_a_N, log_b_M = _outlier_problem(
        log_p_nm, row_prior_n, col_prior_m, outlier_frac, row_mask_n, col_mask_m)
    valid_NM = valid_N[:, None] & valid_M[None, :]

    def sweep(log_r_N, _):
        lse_M = _safe_lse(log_P + log_r_N[:, None], valid_NM, axis=0)
        log_c_M = jnp.where(valid_M, log_b_M - lse_M, neg_inf)
        lse_N = _safe_lse(log_P + log_c_M[None, :], valid_NM, axis=1)
        log_r_N = jnp.where(valid_N, log_a_N - lse_N, neg_inf)
        return log_r_N, log_c_M

    log_r0_N = jnp.where(valid_N, jnp.zeros((n + 1,), dt), neg_inf)
    log_r_N, log_c_tM = jax.lax.scan(sweep, log_r0_N, None, length=n_iter)
    log_c_M = log_c_tM[-1]
    log_full = log_P + log_r_N[:, None] + log_c_M[None, :]
    full_NM = jnp.where(valid_NM, jnp.exp(jnp.where(valid_NM, log_full, jnp.zeros_like(log_full))),
                        jnp.zeros_like(log_full))
    return _finish(full_NM, valid_M, log_b_M, n, m)


def outlier_sinkhorn(log_p, *, row_prior, col_prior, outlier_frac, n_iter=10, row_mask=None,
                     col_mask=None) -> jax.Array:
    r"""Balances correspondence probabilities with an outlier row and column.

    The reference ``balance_matrix3`` (see module docstring), stabilised in
    the log domain: ``log_p`` are log-probabilities (for TPS-RPM ``-d^2 / (2 T)``), so very
    low temperatures do not underflow before balancing.

    Args:
      log_p: ``(n, m)`` log-probabilities, rows = source points, columns =
        target points.
      row_prior: scalar or ``(n,)`` outlier prior of each row (the outlier
        column), ``> 0``.
      col_prior: scalar or ``(m,)`` outlier prior of each column, ``> 0``.
      outlier_frac: ``> 0``; the outlier row/column marginals are
        ``m * outlier_frac`` and ``n * outlier_frac``.
      n_iter: number of column-then-row sweeps (static, ``>= 1``).
      row_mask: ``(n,)`` bool, False for padded rows (default all True).
      col_mask: ``(m,)`` bool, False for padded columns.

    Returns:
      ``(n, m)`` inlier block; rows of the full matrix sum to 1 (exactly, up
      to rounding), padded rows and columns are exactly 0.

    >>> import numpy as np
    >>> corr = outlier_sinkhorn(jnp.zeros((3, 4)), row_prior=0.1, col_prior=0.1,
    ...                         outlier_frac=0.01)
    >>> corr.shape
    (3, 4)
    """
    arr = validate._as_array(log_p, "log_p")
    if arr.ndim != 2 or 0 in arr.shape:
        raise ValueError(f"log_p must be a non-empty (n, m) array, got shape {tuple(arr.shape)}")
    dt = validate.float_dtype(arr, "log_p")
    log_p_nm = jnp.asarray(arr, dt)
    if validate.is_concrete(log_p_nm):
        host = jnp.asarray(log_p_nm)
        if bool(jnp.any(jnp.isnan(host))) or bool(jnp.any(host == jnp.inf)):
            raise ValueError("log_p must not contain NaN or +inf")
        validate.log_upper(np.asarray(host), "log_p")
    n, m = log_p_nm.shape
    n_iter = validate.count(n_iter, "n_iter")
    row_mask_n = validate.mask(row_mask, n, "row_mask")
    col_mask_m = validate.mask(col_mask, m, "col_mask")
    row_prior_n = _prior(row_prior, n, dt, "row_prior")
    col_prior_m = _prior(col_prior, m, dt, "col_prior")
    frac = validate.positive_scalar(outlier_frac, "outlier_frac", dt, log_domain=True)
    return _sinkhorn_jit(log_p_nm, row_prior_n, col_prior_m, frac, n_iter, row_mask_n,
                         col_mask_m).corr_nm


def _prior(value, n: int, dtype, name: str) -> jax.Array:
    arr = validate._as_array(value, name)
    if arr.ndim == 0:
        out = validate.positive_scalar(arr, name, dtype, log_domain=True)
        return jnp.full((n,), out, dtype)
    if tuple(arr.shape) != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {tuple(arr.shape)}")
    validate.float_dtype(arr, name)  # complex priors are refused before any cast
    out = jnp.asarray(arr, dtype)
    if validate.is_concrete(out):
        host = np.asarray(arr, np.float64)
        if not (np.all(host > 0) and np.all(np.isfinite(host))):
            raise ValueError(f"{name} must be finite and > 0")
        for v in (float(host.min()), float(host.max())):
            validate._check_scalar_range(v, name, dtype, log_domain=True)
    return out


_sinkhorn_jit = jax.jit(outlier_sinkhorn_full, static_argnames=("n_iter",))
