r"""The deterministic-annealing driver and the E-step pieces every RPM method assembles.

An annealed registration is a schedule (one row per outer iteration:
temperature, bend, ...) and an E/M step.  :func:`anneal` runs ``em_iter``
steps per row and records one trace row per outer iteration; the methods
(TPS-RPM, bidirectional, TPSN-RPM and its baselines) differ only in their step,
built from :func:`point_log_affinity` (E-step), :func:`soft_correspondence`
(the outlier Sinkhorn) and the M-step targets of :mod:`tpsn_jax._src.anneal`.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from tpsn_jax._src import assign, kernels


def anneal(step: Callable, carry, schedule, *, em_iter: int, record: Callable,
           remat: bool = False):
    """Runs an annealing schedule (traceable).

    Args:
      step: ``step(carry, row) -> carry``, one E/M step at one schedule row.
      carry: the initial state (any pytree).
      schedule: a pytree whose leaves have a leading axis ``t`` (one row per
        outer iteration; leaves may be None).
      em_iter: E/M steps per outer iteration (static).
      record: ``record(carry, row) -> trace row`` after each outer iteration.
      remat: recompute each outer iteration in reverse mode
        (``jax.checkpoint``): memory independent of ``t``.

    Returns:
      ``(final carry, trace)`` with a leading ``t`` axis on the trace.
    """
    def outer(state, row):
        state = jax.lax.fori_loop(0, em_iter, lambda _, s: step(s, row), state)
        return state, record(state, row)

    if remat:
        outer = jax.checkpoint(outer)
    return jax.lax.scan(outer, carry, schedule)


def point_log_affinity(fx_nd, y_md, temp, *, x_nd=None, gy_md=None, n_valid=None,
                       m_valid=None):
    r"""E-step log affinities ``(n, m)``.

    One-sided: :math:`-|f(x_i) - y_j|^2 / 2T`.  Bidirectional (``x_nd`` and
    ``gy_md = g(y)`` given, with the valid counts ``n``, ``m``):
    :math:`-(\tfrac1n |f(x_i) - y_j|^2 + \tfrac1m |x_i - g(y_j)|^2) / (2T(\tfrac1n + \tfrac1m))`.
    ``T`` is in squared length units.
    """
    fwd_nm = kernels.pairwise_sqdist(fx_nd, y_md)
    if gy_md is None:
        return -fwd_nm / (2.0 * temp)
    inv_nm = kernels.pairwise_sqdist(x_nd, gy_md)
    num_nm = fwd_nm / n_valid + inv_nm / m_valid
    return -num_nm / (2.0 * temp * (1.0 / n_valid + 1.0 / m_valid))


def soft_correspondence(log_p_nm, row_mask_n, col_mask_m, outlier_prior, outlier_frac,
                        sinkhorn_iters: int) -> assign.SinkhornResult:
    """The outlier Sinkhorn with one prior for every row and column (lfd's ``balance_matrix3``)."""
    n, m = log_p_nm.shape
    dt = log_p_nm.dtype
    return assign.outlier_sinkhorn_full(
        log_p_nm, jnp.full((n,), outlier_prior, dt), jnp.full((m,), outlier_prior, dt),
        outlier_frac, sinkhorn_iters, row_mask_n, col_mask_m)
