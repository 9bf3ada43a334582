r"""Thin plate splines with known correspondences.

A :class:`ThinPlateSpline` is the map

.. math:: f(x) = \sum_i w_i \, \phi(|x - x_i|) + B x + c,
          \qquad \sum_i w_i = 0, \quad \sum_i w_i x_i^T = 0,

with the TPS kernel :math:`\phi` of :mod:`tpsn_jax._src.kernels`.
:func:`fit_tps` finds the weighted, regularised least-squares fit

.. math:: \min_f \; \sum_i \omega_i |f(x_i) - y_i|^2
          + \lambda \operatorname{tr}(W^T K W)
          + \sum_a r_a \sum_g (B_{ga} - \delta_{ga})^2 .

The solver
----------
Stationarity of this objective with the side conditions gives, with
``P = [1, X]``, ``z = \Omega e - \lambda w`` (``e`` the residuals) and
``Z`` the solution of ``K Z + P M = 0, P^T Z = I`` (an interpolation
problem on the centres alone),

.. math:: (\Omega K + \lambda I) w + (\Omega P + Z R) a = \Omega y + Z R a_0,
          \qquad P^T w = 0,

an ``(n + d + 1)`` square system that never forms ``K^T \Omega K`` (the
normal equations of the reference ``tps_fit3`` square the condition number
of ``K`` and lose float32 accuracy).  With ``rot_coef = 0`` it is the
classic bordered TPS system.  A zero-weight row reads ``\lambda w_i = 0``
(when the point is also masked out of ``Z``), so padded centres get exactly
zero kernel weight with no special case.

The affine block is solved in centred, per-axis scaled coordinates
``(x - mean) / std`` (an exact reparametrisation that keeps the system well
conditioned for clouds far from the origin).  Two regularisers only act on
singular problems, at the level of float rounding: ``Z`` is computed with
``K + \epsilon I`` (``\epsilon = 100 \cdot`` eps ``\cdot \max |K|``), which
keeps exactly duplicated centres finite, and the side conditions are relaxed
to ``P^T w = \delta (a - a_{id})`` (``\delta = 100 \cdot`` eps), which maps an
axis along which the cloud has no extent (coplanar 3-D clouds, collinear 2-D
clouds, fewer than ``d + 1`` points) by the identity instead of producing a
singular matrix.  For well-posed input both perturb the result by a few units
of float rounding.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from tpsn_jax._src import kernels
from tpsn_jax._src.linalg import einsum, homogeneous, lu_solve_square, mm
from tpsn_jax._src import validate


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ThinPlateSpline:
    """A thin plate spline warp ``f: R^d -> R^d`` (a pytree of arrays).

    Attributes:
      ctrl_nd: ``(n, d)`` kernel centres (the source points it was fit on).
      w_nd: ``(n, d)`` kernel weights; exactly 0 on padded / masked centres.
      aff_Dd: ``(d + 1, d)`` affine part in the row-vector convention of the
        reference code: ``f(x) = x @ aff_Dd[1:] + aff_Dd[0] + K(x) @ w_nd``.
        Row 0 is the translation; ``aff_Dd[1:]`` is ``lin_ag``, the transpose
        of the linear map ``B``.

    Calling the spline on ``(..., d)`` points returns ``(..., d)`` warped
    points.  Batches of splines (leading axes on every field) come from
    ``jax.vmap``.
    """

    ctrl_nd: jax.Array
    w_nd: jax.Array
    aff_Dd: jax.Array

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return self.ctrl_nd.shape[-1]

    @property
    def linear(self) -> jax.Array:
        """``(d, d)`` linear map ``B`` with ``B[g, a] = d f_g^{aff} / d x_a``."""
        return jnp.swapaxes(self.aff_Dd[..., 1:, :], -1, -2)

    @property
    def translation(self) -> jax.Array:
        """``(d,)`` translation ``c``."""
        return self.aff_Dd[..., 0, :]

    def __call__(self, p_md: jax.Array) -> jax.Array:
        p_md = jnp.asarray(p_md)
        flat_md = p_md.reshape(-1, p_md.shape[-1])
        k_mn = kernels.kernel_matrix(flat_md, self.ctrl_nd, "tps")
        out_md = mm(k_mn, self.w_nd) + mm(homogeneous(flat_md), self.aff_Dd)
        return out_md.reshape(p_md.shape)

    def jacobian(self, p_md: jax.Array) -> jax.Array:
        """Jacobian at ``(m, d)`` points: ``(m, d, d)``, ``J[i, g, a] = d f_g / d x_a``."""
        p_md = jnp.asarray(p_md)
        flat_md = p_md.reshape(-1, p_md.shape[-1])
        u_mnd = flat_md[:, None, :] - self.ctrl_nd[None, :, :]
        grad_mna = kernels.kernel_grad(u_mnd, "tps")
        jac_mga = einsum("mna,ng->mga", grad_mna, self.w_nd) + self.linear[None, :, :]
        return jac_mga.reshape(p_md.shape + (p_md.shape[-1],))

    def bending_energy(self) -> jax.Array:
        r"""``tr(W^T K W)`` with ``K`` the kernel matrix of the centres (scalar).

        This is the bending energy :math:`\int |D^2 f|^2` up to the kernel's
        normalising constant; multiply by the bending coefficient to get the
        fit's bending term.
        """
        k_nn = kernels.kernel_matrix(self.ctrl_nd, self.ctrl_nd, "tps")
        return jnp.sum(self.w_nd * mm(k_nn, self.w_nd))


def affine_spline(ctrl_nd: jax.Array, linear_dd: Optional[jax.Array] = None,
                  translation_d: Optional[jax.Array] = None) -> ThinPlateSpline:
    """A spline with centres ``ctrl_nd`` and zero kernel weights: a pure affine map.

    Args:
      ctrl_nd: ``(n, d)`` centres (kept so the spline has the shape of a fit).
      linear_dd: ``(d, d)`` matrix ``B`` (identity if None).
      translation_d: ``(d,)`` translation (zero if None).
    """
    for name, value in (("ctrl_nd", ctrl_nd), ("linear_dd", linear_dd),
                        ("translation_d", translation_d)):
        if value is not None and jnp.iscomplexobj(value):
            raise TypeError(f"{name} must be real, got dtype {jnp.asarray(value).dtype}")
    n, d = ctrl_nd.shape
    dt = ctrl_nd.dtype
    lin = jnp.eye(d, dtype=dt) if linear_dd is None else jnp.asarray(linear_dd, dt)
    tr = jnp.zeros((d,), dt) if translation_d is None else jnp.asarray(translation_d, dt)
    aff_Dd = jnp.concatenate([tr[None, :], lin.T], axis=0)
    return ThinPlateSpline(ctrl_nd, jnp.zeros((n, d), dt), aff_Dd)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TPSSystem:
    """Everything of the spline's linear system that depends only on the centres.

    Built once per source cloud by :func:`prepare_tps_system` (or, with
    derivative functionals, by the TPSN fit) and reused by every refit of an
    annealing loop: the targets, weights and bending coefficient change, the
    centres do not.  Rows ("functionals") are the data the spline is fit to:
    point evaluations, and for TPSN also directional derivatives.
    """

    k_NN: jax.Array  # Gram matrix of the functionals, 0 in rows/columns of masked ones
    p_raw_ND: jax.Array  # affine part of each functional: [1, x] or [0, u], 0 if masked
    p_ND: jax.Array  # the same in centred / scaled coordinates
    zr_ND: jax.Array  # Z R' of the module docstring
    a0_Dd: jax.Array  # identity map in scaled coordinates, (d + 1, d)
    centre_d: jax.Array
    scale_d: jax.Array
    delta: jax.Array  # side-condition relaxation
    bend_scale: jax.Array  # the bending coefficient's unit factor (1 for TPS, see normals.py)


def _rel_tol(dtype) -> float:
    return 100.0 * float(jnp.finfo(dtype).eps)


def centre_and_scale(x_nd: jax.Array, mask_n: jax.Array):
    """Masked mean and per-axis spread of a cloud, with degenerate axes flagged.

    Returns:
      ``(centre_d, scale_d, degenerate_d)``; ``scale`` is the RMS deviation per
      axis, replaced by 1 on axes whose spread is below 100 eps of the largest.
    """
    dt = x_nd.dtype
    tol = _rel_tol(dt)
    mf_n = mask_n.astype(dt)
    count = jnp.maximum(jnp.sum(mf_n), 1.0)
    centre_d = jnp.sum(mf_n[:, None] * x_nd, axis=0) / count
    dev_nd = (x_nd - centre_d[None, :]) * mf_n[:, None]
    std_d = jnp.sqrt(jnp.sum(dev_nd * dev_nd, axis=0) / count)
    degenerate_d = std_d <= tol * jnp.maximum(jnp.max(std_d), jnp.finfo(dt).tiny)
    scale_d = jnp.where(degenerate_d, jnp.ones_like(std_d), std_d)
    return centre_d, scale_d, degenerate_d


def point_affine_rows(x_nd, mask_n, centre_d, scale_d, degenerate_d):
    """Affine rows of point evaluations: raw ``[1, x]`` and scaled ``[1, (x - c) / s]``."""
    mf_n = mask_n.astype(x_nd.dtype)[:, None]
    scaled_nd = (x_nd - centre_d[None, :]) / scale_d[None, :]
    scaled_nd = jnp.where(degenerate_d[None, :], jnp.zeros_like(scaled_nd), scaled_nd)
    return homogeneous(x_nd) * mf_n, homogeneous(scaled_nd) * mf_n


def build_system(k_NN, p_raw_ND, p_ND, mask_N, rot_d, centre_d, scale_d,
                 bend_scale=None) -> TPSSystem:
    """Assembles a :class:`TPSSystem` from the Gram matrix and affine rows (traceable).

    ``k_NN`` must already be 0 in rows/columns of masked functionals and the
    affine rows 0 in masked rows.  ``bend_scale`` (scalar, default 1)
    multiplies every bending coefficient solved with this system.
    """
    big_n, big_d = p_ND.shape
    dt = k_NN.dtype
    tol = _rel_tol(dt)
    mf_N = mask_N.astype(dt)
    rot_D = jnp.concatenate([jnp.zeros((1,), dt), rot_d / (scale_d * scale_d)])
    a0_Dd = jnp.concatenate([centre_d[None, :], jnp.diag(scale_d)], axis=0)
    eps_k = tol * jnp.maximum(jnp.max(jnp.abs(k_NN)), 1.0)
    delta = jnp.asarray(tol, dt)
    k_reg = k_NN + jnp.diag(eps_k + (1.0 - mf_N))
    b0 = jnp.block([[k_reg, p_ND], [p_ND.T, -delta * jnp.eye(big_d, dtype=dt)]])
    rhs = jnp.concatenate([jnp.zeros((big_n, big_d), dt), jnp.eye(big_d, dtype=dt)], axis=0)
    z_ND = lu_solve_square(b0, rhs)[:big_n]
    bend_scale = jnp.ones((), dt) if bend_scale is None else jnp.asarray(bend_scale, dt)
    return TPSSystem(k_NN, p_raw_ND, p_ND, z_ND * rot_D[None, :], a0_Dd, centre_d, scale_d,
                     delta, bend_scale)


def prepare_tps_system(x_nd: jax.Array, mask_n: jax.Array, rot_d: jax.Array) -> TPSSystem:
    """Precomputes the centre-only part of the weighted TPS system (traceable)."""
    centre_d, scale_d, degenerate_d = centre_and_scale(x_nd, mask_n)
    p_raw, p_scaled = point_affine_rows(x_nd, mask_n, centre_d, scale_d, degenerate_d)
    pair_nn = mask_n[:, None] & mask_n[None, :]
    k_full = kernels.kernel_matrix(x_nd, x_nd, "tps")
    k_nn = jnp.where(pair_nn, k_full, jnp.zeros_like(k_full))
    return build_system(k_nn, p_raw, p_scaled, mask_n, rot_d, centre_d, scale_d)


def _system_lhs(s: TPSSystem, wt_n: jax.Array, bend: jax.Array) -> jax.Array:
    n = wt_n.shape[0]
    dt = s.k_NN.dtype
    D = s.p_ND.shape[1]
    top = jnp.concatenate(
        [wt_n[:, None] * s.k_NN + (bend * s.bend_scale) * jnp.eye(n, dtype=dt),
         wt_n[:, None] * s.p_ND + s.zr_ND],
        axis=1)
    bottom = jnp.concatenate([s.p_ND.T, -s.delta * jnp.eye(D, dtype=dt)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def _unscale(s: TPSSystem, sol_Nd: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    w_nd, a_scaled_Dd = sol_Nd[:n], sol_Nd[n:]
    lin_dd = a_scaled_Dd[1:] / s.scale_d[:, None]
    trans_d = a_scaled_Dd[0] - mm(s.centre_d / s.scale_d, a_scaled_Dd[1:])
    return w_nd, jnp.concatenate([trans_d[None, :], lin_dd], axis=0)


def solve_tps_system(system: TPSSystem, y_nd: jax.Array, wt_n: jax.Array,
                     bend: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Solves for kernel weights ``(N, d)`` and the affine part ``(d + 1, d)``.

    ``y_nd`` holds one target per functional (points, then derivative
    targets for TPSN); ``wt_n`` must already be 0 on masked functionals.
    """
    n = y_nd.shape[0]
    s = system
    lhs = _system_lhs(s, wt_n, bend)
    rhs = jnp.concatenate([wt_n[:, None] * y_nd + mm(s.zr_ND, s.a0_Dd), -s.delta * s.a0_Dd],
                          axis=0)
    return _unscale(s, lu_solve_square(lhs, rhs), n)


def tps_projection(system: TPSSystem, wt_n: jax.Array, bend: jax.Array):
    """The fit of :func:`solve_tps_system` as an affine map of the targets, for fixed weights.

    With the weights and bend fixed, the solution is ``G @ y + h``: one solve
    with ``n + d`` right-hand sides gives ``G`` (``(n + d + 1, n)``) and ``h``
    (``(n + d + 1, d)``), after which every refit of the same centres, weights
    and bend is one matrix product (:func:`apply_projection`).

    Returns:
      ``(g_Nn, h_Nd)``, in the system's scaled affine coordinates.
    """
    n = wt_n.shape[0]
    s = system
    D = s.p_ND.shape[1]
    dt = s.k_NN.dtype
    sel_Nn = jnp.concatenate([jnp.diag(wt_n), jnp.zeros((D, n), dt)], axis=0)
    c_Nd = jnp.concatenate([mm(s.zr_ND, s.a0_Dd), -s.delta * s.a0_Dd], axis=0)
    sol = lu_solve_square(_system_lhs(s, wt_n, bend), jnp.concatenate([sel_Nn, c_Nd], axis=1))
    return sol[:, :n], sol[:, n:]


def apply_projection(system: TPSSystem, proj, y_nd: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(w_nd, aff_Dd)`` of the fit to targets ``y_nd`` from :func:`tps_projection`.

    The map is applied to the point targets minus their mean, and the mean is
    added back to the translation: the same fit (the translation is not
    regularised), but the large entries of ``G`` at small bends no longer
    multiply the targets' common offset, whose float32 cancellation otherwise
    makes the anneal's result sensitive to rounding.
    """
    g_Nn, h_Nd = proj
    n = y_nd.shape[0]
    point_n = system.p_raw_ND[:, 0]  # 1 on valid point functionals, 0 elsewhere
    mean_d = mm(point_n, y_nd) / jnp.maximum(jnp.sum(point_n), 1.0)
    sol_Nd = mm(g_Nn, y_nd - point_n[:, None] * mean_d[None, :]) + h_Nd
    return _unscale(system, sol_Nd.at[n].add(mean_d), n)


def fit_tps_masked(x_nd: jax.Array, y_nd: jax.Array, wt_n: jax.Array, mask_n: jax.Array,
                   bend: jax.Array, rot_d: jax.Array) -> ThinPlateSpline:
    """Traceable core of :func:`fit_tps` (no validation; ``wt_n`` 0 where masked)."""
    system = prepare_tps_system(x_nd, mask_n, rot_d)
    w_nd, aff_Dd = solve_tps_system(system, y_nd, wt_n, bend)
    return ThinPlateSpline(x_nd, w_nd, aff_Dd)


def apply_functionals(system: TPSSystem, w_Nd: jax.Array, aff_Dd: jax.Array) -> jax.Array:
    """The system's functionals applied to the spline with coefficients ``w_Nd``, ``aff_Dd``.

    For a TPS these are the values at the centres; for a TPSN also the
    directional derivatives ``J(s_k) u_k``.  Rows of masked functionals are 0.
    """
    return mm(system.k_NN, w_Nd) + mm(system.p_raw_ND, aff_Dd)


def objective_terms(system: TPSSystem, w_Nd, aff_Dd, y_Nd, wt_N, bend, rot_d) -> jax.Array:
    """Weighted residual, bend term ``bend * bend_scale * c^T K c``, rotation term (``(3,)``)."""
    return fit_values_and_terms(system, w_Nd, aff_Dd, y_Nd, wt_N, bend, rot_d)[1]


def fit_values_and_terms(system: TPSSystem, w_Nd, aff_Dd, y_Nd, wt_N, bend, rot_d):
    """The functionals' values ``(N, d)`` and :func:`objective_terms` ``(3,)`` together.

    One product with the Gram matrix serves both the values (which the next
    E-step of an annealing loop needs) and the bend term.
    """
    d = y_Nd.shape[-1]
    kw_Nd = mm(system.k_NN, w_Nd)
    vals_Nd = kw_Nd + mm(system.p_raw_ND, aff_Dd)
    res = vals_Nd - y_Nd
    data = jnp.sum(wt_N[:, None] * res * res)
    bend_term = bend * system.bend_scale * jnp.sum(w_Nd * kw_Nd)
    lin_dev = aff_Dd[1:] - jnp.eye(d, dtype=y_Nd.dtype)
    rot_term = jnp.sum(rot_d[:, None] * lin_dev * lin_dev)
    return vals_Nd, jnp.stack([data, bend_term, rot_term])


def tps_objective_terms(system: TPSSystem, f: ThinPlateSpline, y_nd: jax.Array,
                        wt_n: jax.Array, bend: jax.Array, rot_d: jax.Array) -> jax.Array:
    r"""The three terms of the fit objective at ``f`` (its centres are the data points).

    Returns:
      ``(3,)``: :math:`\sum_i \omega_i |f(x_i) - y_i|^2`,
      :math:`\lambda \operatorname{tr}(W^T K W)`,
      :math:`\sum_a r_a \sum_g (B_{ga} - \delta_{ga})^2` (the reference's
      ``ThinPlateSpline.get_objective``).
    """
    return objective_terms(system, f.w_nd, f.aff_Dd, y_nd, wt_n, bend, rot_d)


def rot_vector(rot_coef, d: int, dtype) -> jax.Array:
    """Broadcasts a scalar or per-axis rotation coefficient to ``(d,)``."""
    rot = jnp.asarray(rot_coef, dtype)
    if rot.ndim == 0:
        return jnp.full((d,), rot, dtype)
    return rot


@jax.jit
def _fit_tps_jit(x_nd, y_nd, wt_n, mask_n, bend, rot_d):
    return fit_tps_masked(x_nd, y_nd, wt_n, mask_n, bend, rot_d)


def fit_tps(x, y, *, bend_coef, rot_coef=0.0, weights=None, mask=None) -> ThinPlateSpline:
    r"""Weighted thin plate spline fit with known correspondences.

    Minimises

    .. math:: \sum_i \omega_i |f(x_i) - y_i|^2
              + \lambda \operatorname{tr}(W^T K W)
              + \sum_a r_a \sum_g (B_{ga} - \delta_{ga})^2

    over splines centred at ``x`` with the side conditions
    :math:`\sum_i w_i = 0`, :math:`\sum_i w_i x_i^T = 0`.  The rotation term
    pulls the linear part towards the identity, per input axis ``a`` (the
    reference default for robot clouds is ``(1e-4, 1e-4, 1e-1)``: cheap in x
    and y, stiff against tilting the table plane).

    A point with ``weights == 0`` or ``mask == False`` is removed exactly: it
    is neither a data term nor a kernel centre, and its kernel weight is 0.
    Without a rotation term (``rot_coef = 0``) the affine part needs at least
    ``d + 1`` points (a ``ValueError`` otherwise); with one, fewer points are
    allowed and the undetermined directions stay at the identity.

    Args:
      x: ``(n, d)`` source points, ``d`` in {2, 3}.
      y: ``(n, d)`` target points (same units as ``x``, e.g. metres).
      bend_coef: bending coefficient :math:`\lambda > 0` (units of the
        weights times length^2 / kernel units).  The reference 2-D kernel is
        4 times ours: its ``b`` is our ``b / 4``.
      rot_coef: scalar or ``(d,)`` rotation coefficients :math:`r_a \ge 0`.
      weights: ``(n,)`` non-negative weights :math:`\omega_i` (default 1).
      mask: ``(n,)`` bool, False for padding (default all True).

    Returns:
      A :class:`ThinPlateSpline` with centres ``x``.

    >>> import numpy as np
    >>> x = np.random.default_rng(0).normal(size=(10, 3))
    >>> f = fit_tps(x, 2.0 * x + 1.0, bend_coef=0.1)
    >>> bool(np.allclose(f(x), 2.0 * x + 1.0, atol=1e-4))
    True
    """
    x_nd, y_nd = validate.cloud_pair(x, "x", y, "y", same_length=True)
    n, d = x_nd.shape
    dt = x_nd.dtype
    mask_n = validate.mask(mask, n, "mask")
    wt_n = validate.weights(weights, n, dt, "weights")
    bend = validate.positive_scalar(bend_coef, "bend_coef", dt)
    rot_d = validate.rot_coef(rot_coef, d, dt)
    mask_n = mask_n & (wt_n > 0)
    validate.enough_points(mask_n, d, rot_d, "x")
    wt_n = jnp.where(mask_n, wt_n, jnp.zeros_like(wt_n))
    return _fit_tps_jit(x_nd, y_nd, wt_n, mask_n, bend, rot_d)
