"""Small numerical helpers shared by every stage.

All matrix products in the registration core go through :func:`mm` and
:func:`einsum`, which request ``Precision.HIGHEST``: on GPUs float32 matmuls
otherwise default to TF32 (about 1e-3 relative error), enough to change which
demonstration a registration cost selects.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST

mm = functools.partial(jnp.matmul, precision=HIGHEST)
einsum = functools.partial(jnp.einsum, precision=HIGHEST)


def homogeneous(p_nd: jax.Array) -> jax.Array:
    """Prepends a column of ones: ``(n, d) -> (n, d + 1)``."""
    ones_n1 = jnp.ones(p_nd.shape[:-1] + (1,), p_nd.dtype)
    return jnp.concatenate([ones_n1, p_nd], axis=-1)


def loglinspace(start: jax.Array, stop: jax.Array, num: int) -> jax.Array:
    """``num`` values from ``start`` to ``stop`` with a constant ratio.

    Like the reference ``loglinspace``: a single value is ``[stop]``.

    Args:
      start: first value, > 0.
      stop: last value, > 0.
      num: number of values (static).

    Returns:
      ``(num,)`` array in the dtype of ``start``/``stop``.

    >>> import numpy as np
    >>> np.asarray(loglinspace(jnp.float32(1.0), jnp.float32(100.0), 3)).round(4).tolist()
    [1.0, 10.0, 100.0]
    """
    start = jnp.asarray(start)
    stop = jnp.asarray(stop)
    if num == 1:
        return jnp.reshape(stop, (1,))
    frac_t = jnp.linspace(0.0, 1.0, num, dtype=jnp.result_type(start, stop))
    return jnp.exp(jnp.log(start) + frac_t * (jnp.log(stop) - jnp.log(start)))


def masked_median(v_n: jax.Array, mask_n: jax.Array) -> jax.Array:
    """Median of the entries of ``v_n`` (last axis) where ``mask_n`` is True.

    Same convention as ``numpy.median``: the mean of the two middle values for
    an even count.  Works on ``(n,)`` or ``(n, d)`` (per column) inputs.
    """
    if v_n.ndim == 2:
        return jax.vmap(masked_median, in_axes=(1, None))(v_n, mask_n)
    big = jnp.asarray(jnp.finfo(v_n.dtype).max, v_n.dtype)
    sorted_n = jnp.sort(jnp.where(mask_n, v_n, big))
    count = jnp.maximum(jnp.sum(mask_n.astype(jnp.int32)), 1)
    lo = sorted_n[(count - 1) // 2]
    hi = sorted_n[count // 2]
    return 0.5 * (lo + hi)


def masked_extent(p_nd: jax.Array, mask_n: jax.Array) -> jax.Array:
    """Per-axis ``max - min`` over the rows where ``mask_n`` is True: ``(d,)``."""
    big = jnp.asarray(jnp.finfo(p_nd.dtype).max, p_nd.dtype)
    m = mask_n[:, None]
    hi_d = jnp.max(jnp.where(m, p_nd, -big), axis=0)
    lo_d = jnp.min(jnp.where(m, p_nd, big), axis=0)
    return jnp.where(jnp.any(mask_n), hi_d - lo_d, jnp.zeros_like(hi_d))


def softmin(x: jax.Array, temp, axis: int = -1) -> jax.Array:
    """Temperature-scaled soft minimum ``-temp * log(sum(exp(-x / temp)))`` over ``axis``.

    Non-finite entries (``+inf``: forbidden) are excluded; where every entry
    is excluded the result is ``+inf`` with zero gradient.  Tends to ``min``
    as ``temp -> 0``.
    """
    finite = jnp.isfinite(x)
    any_finite = jnp.any(finite, axis=axis, keepdims=True)
    use = jnp.where(any_finite, finite, jnp.ones_like(finite))
    safe = jnp.where(use & finite, x, jnp.zeros_like(x))
    lse = jax.nn.logsumexp(-safe / temp, axis=axis, keepdims=True, where=use)
    out = jnp.where(any_finite, -temp * lse, jnp.full_like(lse, jnp.inf))
    return jnp.squeeze(out, axis=axis)


def pivots_to_permutation(piv_n: jax.Array) -> jax.Array:
    """Row permutation ``perm`` of LAPACK-style pivots: ``a[perm] = l @ u``.

    The pivots mean "swap row ``i`` with row ``piv[i]``, for ``i = 0, 1, ...``".
    Each swap is applied to the whole vector with two selects (no scatter), in
    a loop unrolled by 4: on CPU this is several times faster than the
    generic loop of ``jax.lax.linalg.lu`` (which dominated the time of a
    ``(154, 154)`` solve inside an annealing loop).
    """
    n = piv_n.shape[-1]
    idx_n = jnp.arange(n, dtype=piv_n.dtype)

    def swap(i, perm_n):
        j = piv_n[i]
        at_i, at_j = perm_n[i], perm_n[j]
        return jnp.where(idx_n == i, at_j, jnp.where(idx_n == j, at_i, perm_n))

    return jax.lax.fori_loop(0, n, swap, idx_n, unroll=min(4, n))


def lu_solve_square(a_nn: jax.Array, b_nk: jax.Array) -> jax.Array:
    """Solves ``a x = b`` for a square ``(n, n)`` matrix and ``(n, k)`` right-hand sides.

    The same result as ``jnp.linalg.solve`` (LU with partial pivoting, then two
    triangular solves), with the row permutation built from the pivots by
    :func:`pivots_to_permutation` on CPU.  Differentiable like ``jnp.linalg.solve``: the factors are
    constants and gradients flow through ``jax.lax.custom_linear_solve``.
    """
    lu_nn, piv_n, lax_perm_n = jax.lax.linalg.lu(jax.lax.stop_gradient(a_nn))
    # GPUs build the permutation in a kernel of their own; CPUs get the select loop
    perm_n = jax.lax.platform_dependent(piv_n, lax_perm_n, cpu=lambda p, _: pivots_to_permutation(p),
                                        default=lambda _, q: q)
    inv_perm_n = jnp.zeros_like(perm_n).at[perm_n].set(jnp.arange(perm_n.shape[0],
                                                                   dtype=perm_n.dtype))
    tri = jax.lax.linalg.triangular_solve

    def solve(_, rhs_nk):
        z = tri(lu_nn, rhs_nk[perm_n], left_side=True, lower=True, unit_diagonal=True)
        return tri(lu_nn, z, left_side=True, lower=False)

    def transpose_solve(_, rhs_nk):
        z = tri(lu_nn, rhs_nk, left_side=True, lower=False, transpose_a=True)
        z = tri(lu_nn, z, left_side=True, lower=True, unit_diagonal=True, transpose_a=True)
        return z[inv_perm_n]

    return jax.lax.custom_linear_solve(lambda x: mm(a_nn, x), b_nk, solve=solve,
                                       transpose_solve=transpose_solve)
