r"""Radial kernels of thin plate splines: values, gradients and Hessians.

Two kernel families are provided, both functions of the offset
``u = p - c`` between an evaluation point ``p`` and a centre ``c``:

* ``"tps"``, the thin plate spline Green's function of the dimension:
  :math:`\phi(r) = r^2 \log r` in 2-D and :math:`\phi(r) = -r` in 3-D.
  The reference code (lfd) uses :math:`4 r^2 \log r` in 2-D; a kernel scaled
  by 4 with bending coefficient ``b`` gives exactly the same warp as the
  unscaled kernel with bending coefficient ``b / 4`` (the kernel weights are
  4 times larger and the bending term is unchanged).
* ``"cubic"``: :math:`\phi(r) = r^3` in any dimension (the generalised
  covariance :math:`|h|^{2\alpha}` with :math:`\alpha = 1.5` used by splines
  that also fit derivatives, such as TPS with normals).  It is twice
  continuously differentiable, so derivative data can be imposed.

At ``r = 0`` every value and every gradient is finite, and so are the
autodiff gradients of these functions (a double ``where`` keeps ``log`` and
``sqrt`` away from 0).  Limits are used where they exist (value 0, gradient 0
for ``r^2 log r`` and ``r^3``, Hessian 0 for ``r^3``).  The gradient of
``-r`` and the Hessians of ``r^2 log r`` and ``-r`` have no limit at 0; they
are defined as 0 there (the convention of the reference ``tps_grad``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

KERNELS = ("tps", "cubic")


def _real(*named) -> None:
    """``TypeError`` for complex input (dtypes only: free at trace time)."""
    for name, value in named:
        dt = getattr(value, "dtype", None)
        if dt is None:
            dt = jnp.asarray(value).dtype
        if jnp.issubdtype(dt, jnp.complexfloating):
            raise TypeError(f"{name} must be real, got dtype {dt}")


def pairwise_sqdist(a_md: jax.Array, b_nd: jax.Array) -> jax.Array:
    """Squared Euclidean distances ``|a_i - b_j|^2``: ``(m, d), (n, d) -> (m, n)``.

    Computed from explicit differences (not the ``|a|^2 + |b|^2 - 2 a.b``
    expansion), so it is exact to rounding, never negative, exactly 0 for
    coincident points, and unaffected by TF32 matmuls on GPUs.
    """
    _real(("a_md", a_md), ("b_nd", b_nd))
    diff_mnd = a_md[:, None, :] - b_nd[None, :, :]
    return jnp.sum(diff_mnd * diff_mnd, axis=-1)


def _check_kernel(kind: str, dim: int) -> None:
    if kind not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kind!r}")
    if kind == "tps" and dim not in (2, 3):
        raise ValueError(f"the 'tps' kernel needs dimension 2 or 3, got {dim}")


def kernel_value(r2: jax.Array, dim: int, kind: str = "tps") -> jax.Array:
    r"""Kernel value :math:`\phi(r)` from squared distances ``r2`` (any shape).

    Args:
      r2: squared distances, ``>= 0``.
      dim: spatial dimension ``d`` (2 or 3 for ``"tps"``).
      kind: ``"tps"`` or ``"cubic"``.

    Returns:
      Array shaped like ``r2``: :math:`r^2 \log r` (2-D) or :math:`-r` (3-D)
      for ``"tps"``, :math:`r^3` for ``"cubic"``; 0 at ``r = 0``.

    >>> import numpy as np
    >>> np.asarray(kernel_value(jnp.array([0.0, 4.0]), 3)).tolist()
    [0.0, -2.0]
    """
    _check_kernel(kind, dim)
    _real(("r2", r2))
    pos = r2 > 0
    safe = jnp.where(pos, r2, jnp.ones_like(r2))
    if kind == "cubic":
        return jnp.where(pos, safe * jnp.sqrt(safe), jnp.zeros_like(r2))
    if dim == 2:
        return jnp.where(pos, 0.5 * safe * jnp.log(safe), jnp.zeros_like(r2))
    return jnp.where(pos, -jnp.sqrt(safe), jnp.zeros_like(r2))


def kernel_grad(u_nd: jax.Array, kind: str = "tps") -> jax.Array:
    r"""Gradient :math:`\nabla_p \phi(|p - c|)` with respect to the evaluation point.

    Args:
      u_nd: offsets ``p - c``, shape ``(..., d)``.
      kind: ``"tps"`` or ``"cubic"``.

    Returns:
      ``(..., d)``: :math:`u (\log r^2 + 1)` (2-D tps), :math:`-u / r` (3-D
      tps), :math:`3 r u` (cubic); 0 at ``u = 0``.
    """
    dim = u_nd.shape[-1]
    _check_kernel(kind, dim)
    _real(("u_nd", u_nd))
    r2 = jnp.sum(u_nd * u_nd, axis=-1, keepdims=True)
    pos = r2 > 0
    safe = jnp.where(pos, r2, jnp.ones_like(r2))
    if kind == "cubic":
        scale = 3.0 * jnp.sqrt(safe)
    elif dim == 2:
        scale = jnp.log(safe) + 1.0
    else:
        scale = -1.0 / jnp.sqrt(safe)
    return jnp.where(pos, scale * u_nd, jnp.zeros_like(u_nd))


def kernel_hessian(u_nd: jax.Array, kind: str = "tps") -> jax.Array:
    r"""Hessian :math:`\nabla_p^2 \phi(|p - c|)`: ``(..., d) -> (..., d, d)``.

    ``"tps"`` 2-D: :math:`(\log r^2 + 1) I + 2 u u^T / r^2`;
    ``"tps"`` 3-D: :math:`-(I / r - u u^T / r^3)`;
    ``"cubic"``: :math:`3 (r I + u u^T / r)` (the exact second derivative; the
    reference code doubles its off-diagonal entries, which is not reproduced).
    All are 0 at ``u = 0`` (the limit for cubic; a convention otherwise).
    """
    dim = u_nd.shape[-1]
    _check_kernel(kind, dim)
    _real(("u_nd", u_nd))
    r2 = jnp.sum(u_nd * u_nd, axis=-1)[..., None, None]
    pos = r2 > 0
    safe = jnp.where(pos, r2, jnp.ones_like(r2))
    uu = u_nd[..., :, None] * u_nd[..., None, :]
    eye = jnp.eye(dim, dtype=u_nd.dtype)
    eye = jnp.broadcast_to(eye, uu.shape)
    if kind == "cubic":
        r = jnp.sqrt(safe)
        hess = 3.0 * (r * eye + uu / r)
    elif dim == 2:
        hess = (jnp.log(safe) + 1.0) * eye + 2.0 * uu / safe
    else:
        r = jnp.sqrt(safe)
        hess = -(eye / r - uu / (safe * r))
    return jnp.where(pos, hess, jnp.zeros_like(hess))


def kernel_matrix(p_md: jax.Array, ctrl_nd: jax.Array, kind: str = "tps") -> jax.Array:
    """Kernel matrix ``K[i, j] = phi(|p_i - ctrl_j|)``: ``(m, n)``."""
    return kernel_value(pairwise_sqdist(p_md, ctrl_nd), p_md.shape[-1], kind)
