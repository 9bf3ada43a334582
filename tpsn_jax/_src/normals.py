r"""Thin plate splines with normals (TPSN): splines fit to points and to Jacobian-mapped normals.

A :class:`TPSNSpline` (paper eq. 11, Mardia's kriging with derivative data) is

.. math:: f(x) = \sum_i w_i\, \phi(x - x_i) + \sum_k v_k\, \psi_k(x) + B x + c,
          \qquad \psi_k(x) = u_k \cdot \nabla_s \phi(x - s)\big|_{s = s_k}
                          = -3\,|x - s_k|\,(x - s_k)\cdot u_k,

with the cubic kernel :math:`\phi(r) = r^3` (the TPS kernel ``-r`` is not
differentiable at 0 in 3-D, so it cannot carry derivative data), one extra
basis function per normal (site ``s_k``, source direction ``u_k``) and the
side conditions :math:`\sum_i w_i = 0`,
:math:`\sum_i w_i x_i^T + \sum_k v_k u_k^T = 0`.

:func:`fit_tpsn` minimises

.. math:: \sum_i \omega_i |y_i - f(x_i)|^2
          + \nu \sum_k \tilde\omega_k |v_k - J_f(s_k) u_k|^2
          + \lambda\, \ell^{d-1}\, c^T S c

where ``c`` stacks all kernel coefficients and ``S`` is the Gram matrix of the
point and derivative functionals (the RKHS semi-norm):
``S00[i, l] = phi(x_i - x_l)``, ``S01[i, k] = psi_k(x_i)``,
``S11[k, j] = -u_k^T H_phi(s_k - s_j) u_j`` with the exact Hessian of ``r^3``
(the reference code doubles its off-diagonal entries; not reproduced).  The
solve is the one of :mod:`tpsn_jax._src.tps` with the derivative functionals
as extra rows (affine rows ``[0, u_k]``), so it is just as well conditioned
and handles masks the same way.

**Units of the bending coefficient.**  With coefficients ``c`` in units of
length / kernel, ``c^T S c`` has units ``L^-1`` for ``r^3`` in any dimension,
but ``L^(d-2)`` for the TPS kernels (``-r`` in 3-D, ``r^2 log r`` in 2-D),
so a raw ``lambda`` of the same value is far stiffer for ``r^3`` at
tabletop scale (a factor ``1 / l^(d-1)``, ~40x at a 15 cm scene).  The cubic
system therefore multiplies ``lambda`` by ``l^(d-1)``, ``l`` the RMS distance
of the centres from their centroid: ``lambda`` then has the units of the TPS
kernel's (length in 3-D, length^2 in 2-D), scales like it when the scene is
scaled, and point residuals vs ``lambda`` follow the TPS curve (measured in
``benchmarks/RESULTS.md``).  The reference code's ``r^3`` bend values are raw:
divide them by ``l^(d-1)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import kernels, tps, validate
from tpsn_jax._src.linalg import einsum, homogeneous, mm


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TPSNSpline:
    """A thin plate spline with normals ``f: R^d -> R^d`` (a pytree of arrays).

    Attributes:
      ctrl_nd: ``(n, d)`` point centres.
      sites_kd: ``(k, d)`` normal sites.
      dirs_kd: ``(k, d)`` source directions of the derivative basis functions.
      w_nd: ``(n, d)`` point kernel weights (0 on masked centres).
      v_kd: ``(k, d)`` derivative-basis weights (0 on masked normals).
      aff_Dd: ``(d + 1, d)`` affine part, row 0 the translation (as
        :class:`~tpsn_jax.ThinPlateSpline`).
    """

    ctrl_nd: jax.Array
    sites_kd: jax.Array
    dirs_kd: jax.Array
    w_nd: jax.Array
    v_kd: jax.Array
    aff_Dd: jax.Array

    @property
    def dim(self) -> int:
        return self.ctrl_nd.shape[-1]

    @property
    def linear(self) -> jax.Array:
        """``(d, d)`` linear map ``B``."""
        return jnp.swapaxes(self.aff_Dd[..., 1:, :], -1, -2)

    @property
    def translation(self) -> jax.Array:
        return self.aff_Dd[..., 0, :]

    def __call__(self, p_md: jax.Array) -> jax.Array:
        p_md = jnp.asarray(p_md)
        flat = p_md.reshape(-1, p_md.shape[-1])
        k_mn = kernels.kernel_matrix(flat, self.ctrl_nd, "cubic")
        psi_mk = derivative_basis(flat, self.sites_kd, self.dirs_kd)
        out = mm(k_mn, self.w_nd) + mm(psi_mk, self.v_kd) + mm(homogeneous(flat), self.aff_Dd)
        return out.reshape(p_md.shape)

    def jacobian(self, p_md: jax.Array) -> jax.Array:
        """Jacobian ``(m, d, d)``, ``J[i, g, a] = d f_g / d x_a`` at ``points[i]``."""
        p_md = jnp.asarray(p_md)
        flat = p_md.reshape(-1, p_md.shape[-1])
        grad_mna = kernels.kernel_grad(flat[:, None, :] - self.ctrl_nd[None, :, :], "cubic")
        hess_mkab = kernels.kernel_hessian(flat[:, None, :] - self.sites_kd[None, :, :], "cubic")
        dpsi_mka = -einsum("mkab,kb->mka", hess_mkab, self.dirs_kd)
        jac = (einsum("mna,ng->mga", grad_mna, self.w_nd) + einsum("mka,kg->mga", dpsi_mka, self.v_kd)
               + self.linear[None, :, :])
        return jac.reshape(p_md.shape + (p_md.shape[-1],))

    def transform_normals(self, sites_md: jax.Array, normals_md: jax.Array, *,
                          unit_length: bool = True) -> jax.Array:
        """Maps normals as tangent vectors: ``J_f(s) u`` (``(m, d)``), rescaled to unit length
        if ``unit_length`` (as :meth:`tpsn_jax.Registration.transform_normals`).

        This is the paper's convention (eq. 9): normals transform with the
        Jacobian itself, not with its inverse transpose.
        """
        out = einsum("mga,ma->mg", self.jacobian(sites_md), normals_md)
        if unit_length:
            norm = jnp.linalg.norm(out, axis=-1, keepdims=True)
            out = out / jnp.maximum(norm, jnp.finfo(out.dtype).tiny)
        return out

    def bending_energy(self) -> jax.Array:
        """``c^T S c`` over point and derivative coefficients (scalar, without ``l^(d-1)``)."""
        s_NN = gram_matrix(self.ctrl_nd, self.sites_kd, self.dirs_kd)
        c_Nd = jnp.concatenate([self.w_nd, self.v_kd], axis=0)
        return jnp.sum(c_Nd * mm(s_NN, c_Nd))


def derivative_basis(p_md, sites_kd, dirs_kd):
    """``psi_k(p_m) = -u_k . grad phi(p_m - s_k)`` for the cubic kernel: ``(m, k)``."""
    grad_mkd = kernels.kernel_grad(p_md[:, None, :] - sites_kd[None, :, :], "cubic")
    return -jnp.sum(grad_mkd * dirs_kd[None, :, :], axis=-1)


def gram_matrix(ctrl_nd, sites_kd, dirs_kd):
    """Gram matrix ``S`` of the point and derivative functionals: ``(n + k, n + k)``."""
    s00 = kernels.kernel_matrix(ctrl_nd, ctrl_nd, "cubic")
    s01 = derivative_basis(ctrl_nd, sites_kd, dirs_kd)
    hess = kernels.kernel_hessian(sites_kd[:, None, :] - sites_kd[None, :, :], "cubic")
    s11 = -einsum("ka,kjab,jb->kj", dirs_kd, hess, dirs_kd)
    return jnp.block([[s00, s01], [s01.T, s11]])


def bend_scale(x_nd, mask_n):
    """``l^(d-1)``, the unit factor of the cubic kernel's bending coefficient (scalar).

    ``l`` is the RMS distance of the valid centres from their centroid (1 if
    they all coincide); see the module docstring.
    """
    dt = x_nd.dtype
    mf_n = mask_n.astype(dt)
    count = jnp.maximum(jnp.sum(mf_n), 1.0)
    centre_d = jnp.sum(mf_n[:, None] * x_nd, axis=0) / count
    dev_nd = (x_nd - centre_d[None, :]) * mf_n[:, None]
    sq = jnp.sum(dev_nd * dev_nd) / count
    length = jnp.sqrt(jnp.where(sq > jnp.finfo(dt).tiny, sq, jnp.ones_like(sq)))
    return length ** (x_nd.shape[-1] - 1)


def prepare_tpsn_system(x_nd, mask_n, sites_kd, dirs_kd, normal_mask_k, rot_d) -> tps.TPSSystem:
    """The centre-only part of the TPSN system (traceable)."""
    centre_d, scale_d, degenerate_d = tps.centre_and_scale(x_nd, mask_n)
    p_raw_n, p_scaled_n = tps.point_affine_rows(x_nd, mask_n, centre_d, scale_d, degenerate_d)
    mk = normal_mask_k.astype(x_nd.dtype)[:, None]
    zeros_k1 = jnp.zeros((sites_kd.shape[0], 1), x_nd.dtype)
    p_raw_k = jnp.concatenate([zeros_k1, dirs_kd], axis=1) * mk
    p_scaled_k = jnp.concatenate([zeros_k1, dirs_kd / scale_d[None, :]], axis=1) * mk
    mask_N = jnp.concatenate([mask_n, normal_mask_k])
    s_full = gram_matrix(x_nd, sites_kd, dirs_kd)
    s_NN = jnp.where(mask_N[:, None] & mask_N[None, :], s_full, jnp.zeros_like(s_full))
    return tps.build_system(s_NN, jnp.concatenate([p_raw_n, p_raw_k]),
                            jnp.concatenate([p_scaled_n, p_scaled_k]), mask_N, rot_d, centre_d,
                            scale_d, bend_scale(x_nd, mask_n))


def solve_tpsn(system, x_nd, sites_kd, dirs_kd, y_nd, wt_n, vt_kd, nwt_k, bend) -> TPSNSpline:
    """Solves the TPSN system for point targets ``y`` and derivative targets ``vt``.

    ``wt_n`` and ``nwt_k`` are the full row weights (0 where masked), i.e.
    ``nwt_k`` already includes ``normal_coef``.
    """
    n = x_nd.shape[0]
    c_Nd, aff_Dd = tps.solve_tps_system(system, jnp.concatenate([y_nd, vt_kd]),
                                        jnp.concatenate([wt_n, nwt_k]), bend)
    return TPSNSpline(x_nd, sites_kd, dirs_kd, c_Nd[:n], c_Nd[n:], aff_Dd)


def affine_tpsn(x_nd, sites_kd, dirs_kd, linear_dd, translation_d) -> TPSNSpline:
    """A TPSN with zero kernel weights: the affine map ``x -> B x + c``."""
    dt = x_nd.dtype
    aff = jnp.concatenate([translation_d[None, :], linear_dd.T], axis=0).astype(dt)
    return TPSNSpline(x_nd, sites_kd, dirs_kd, jnp.zeros_like(x_nd), jnp.zeros_like(sites_kd), aff)


@jax.jit
def _fit_tpsn_jit(x_nd, y_nd, sites_kd, dirs_kd, vt_kd, wt_n, nwt_k, mask_n, normal_mask_k, bend,
                  rot_d):
    system = prepare_tpsn_system(x_nd, mask_n, sites_kd, dirs_kd, normal_mask_k, rot_d)
    return solve_tpsn(system, x_nd, sites_kd, dirs_kd, y_nd, wt_n, vt_kd, nwt_k, bend)


def fit_tpsn(x, y, sites, normals, target_normals, *, bend_coef, normal_coef=1.0, weights=None,
             normal_weights=None, mask=None, normal_mask=None, rot_coef=0.0) -> TPSNSpline:
    r"""Thin plate spline fit to point correspondences and normal correspondences.

    Minimises

    .. math:: \sum_i \omega_i |y_i - f(x_i)|^2
              + \nu \sum_k \tilde\omega_k |v_k - J_f(s_k) u_k|^2
              + \lambda\, \ell^{d-1}\, c^T S c
              + \sum_a r_a \sum_g (B_{ga} - \delta_{ga})^2

    over the TPSN splines with centres ``x`` and one derivative basis
    function per normal (see the module docstring).  Normals are used as
    given (pass unit normals for the paper's angle cost
    ``|v - u|^2 = 2 (1 - cos theta)``).  Sites need not coincide with points.
    With no normals (``sites`` of shape ``(0, d)``) this is the plain ``r^3``
    spline.  A point or normal with weight 0 or mask False is removed exactly.

    Args:
      x: ``(n, d)`` source points, ``d`` in {2, 3}.
      y: ``(n, d)`` target points.
      sites: ``(k, d)`` normal sites ``s_k`` in the source.
      normals: ``(k, d)`` source normals ``u_k`` (non-zero).
      target_normals: ``(k, d)`` target normals ``v_k``.
      bend_coef: :math:`\lambda > 0`, in the TPS kernel's units (the ``r^3``
        system uses :math:`\lambda \ell^{d-1}`, see the module docstring).
      normal_coef: :math:`\nu \ge 0`, weight of the normal term.
      weights: ``(n,)`` point weights :math:`\omega_i \ge 0` (default 1).
      normal_weights: ``(k,)`` normal weights :math:`\tilde\omega_k \ge 0`.
      mask: ``(n,)`` bool point mask.
      normal_mask: ``(k,)`` bool normal mask.
      rot_coef: scalar or ``(d,)`` rotation coefficients (default 0: the
        paper's TPSN has no rotation term).

    Returns:
      A :class:`TPSNSpline`.

    >>> import numpy as np
    >>> x = np.random.default_rng(0).normal(size=(12, 3))
    >>> lin = np.diag([1.0, 2.0, 1.0])
    >>> u = np.tile([[0.0, 1.0, 0.0]], (4, 1))
    >>> f = fit_tpsn(x, x @ lin.T, x[:4], u, u @ lin.T, bend_coef=0.1)
    >>> bool(np.allclose(f.transform_normals(x[:4], u, unit_length=False), u @ lin.T, atol=1e-3))
    True
    """
    x_nd, y_nd = validate.cloud_pair(x, "x", y, "y", same_length=True)
    n, d = x_nd.shape
    dt = x_nd.dtype
    sites_kd = validate.cloud(sites, "sites", dtype=dt, allow_empty=True)
    k = sites_kd.shape[0]
    if sites_kd.shape[1] != d:
        raise ValueError(f"sites must be (k, {d}) like x, got {tuple(sites_kd.shape)}")
    dirs_kd = validate.directions(normals, (k, d), dt, "normals")
    vt_kd = validate.directions(target_normals, (k, d), dt, "target_normals", nonzero=False)
    mask_n = validate.mask(mask, n, "mask")
    normal_mask_k = validate.mask(normal_mask, k, "normal_mask", allow_all_false=True)
    wt_n = validate.weights(weights, n, dt, "weights")
    nwt_k = validate.weights(normal_weights, k, dt, "normal_weights", allow_all_zero=True)
    bend = validate.positive_scalar(bend_coef, "bend_coef", dt)
    nu = validate.scalar(normal_coef, "normal_coef", dt, allow_zero=True)
    rot_d = validate.rot_coef(rot_coef, d, dt)
    nwt_k = nu * nwt_k
    mask_n = mask_n & (wt_n > 0)
    normal_mask_k = normal_mask_k & (nwt_k > 0)
    validate.enough_points(mask_n, d, rot_d, "x",
                           extra=int(np.sum(np.asarray(normal_mask_k)))
                           if validate.is_concrete(normal_mask_k) else 0)
    wt_n = jnp.where(mask_n, wt_n, jnp.zeros_like(wt_n))
    nwt_k = jnp.where(normal_mask_k, nwt_k, jnp.zeros_like(nwt_k))
    return _fit_tpsn_jit(x_nd, y_nd, sites_kd, dirs_kd, vt_kd, wt_n, nwt_k, mask_n, normal_mask_k,
                         bend, rot_d)
