r"""TPS-RPM and bidirectional TPS-RPM: deterministic annealing of soft correspondences.

Both follow the reference ``lfd/registration/tps.py`` (``tps_rpm`` and
``tps_rpm_bij``) convention by convention:

* **Schedules**: ``n_iter`` outer iterations; the bending coefficient and the
  temperature are log-spaced from ``*_init`` to ``*_final`` (a single
  iteration uses the final values).  Each outer iteration runs ``em_iter``
  E/M steps at its temperature and bend.
* **Initialisation** ("median alignment"): ``f`` is affine with per-axis
  scale ``s = extent(y) / extent(x)`` (``max - min`` per axis) and
  translation ``median(y) - s * median(x)``; ``g`` is its inverse.  An axis
  along which ``x`` (or ``y``) has no extent gets ``s = 1`` (the reference
  would divide by zero).
* **E-step**: ``tps_rpm`` uses :math:`p_{ij} = \exp(-|f(x_i) - y_j|^2 / 2T)`;
  ``tps_rpm_bij`` uses
  :math:`p_{ij} = \exp\!\big(-(\tfrac1n |f(x_i) - y_j|^2 + \tfrac1m |x_i - g(y_j)|^2)
  / (2T(\tfrac1n + \tfrac1m))\big)`; the temperature ``T`` is in squared
  length units (m^2 for metre clouds).  An optional ``log_prior`` is added
  (the reference multiplies by ``prior_prob_nm``).  Then the outlier
  Sinkhorn of :mod:`tpsn_jax._src.assign` with row and column priors
  ``outlier_prior`` and fraction ``outlier_frac``.
* **M-step**: forward weights ``w_i = sum_j m_ij`` and targets
  ``sum_j m_ij y_j / w_i`` (0 where ``w_i = 0``), then ``w_i /= n``;
  backward the same over columns with ``/ m``; weighted TPS refits of ``f``
  (centres ``x``) and ``g`` (centres ``y``) with the iteration's bend and
  ``rot_coef``.
* **Cost** (the reference registration factory's ``cost``): the three terms
  of each fit's objective at the last refit (weighted residual, bend term,
  rotation term), ``f``'s then ``g``'s.

Masks: ``n`` and ``m`` are the numbers of valid points; padded points have
exactly zero correspondence and zero kernel weight.  Everything is a pure
function of arrays: ``jit``, ``vmap`` (e.g. over a padded batch of demo
clouds) and differentiation with respect to coordinates and continuous
hyper-parameters all work.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from tpsn_jax._src import annealing, kernels, tps, validate
from tpsn_jax._src.config import _COMMON, Config
from tpsn_jax._src.linalg import loglinspace, masked_extent, masked_median, mm


class RPMTrace(NamedTuple):
    """One row per outer iteration (leading axis ``t``, length ``n_iter``).

    Attributes:
      temp: ``(t,)`` temperature of the iteration.
      bend: ``(t,)`` bending coefficient of the iteration.
      cost: ``(t, 3)`` (one-sided) or ``(t, 6)`` (bidirectional) objective
        terms after the iteration's last refit, ordered as
        :attr:`CoreResult.cost`.
      sinkhorn_error: ``(t,)`` column-marginal error of the last Sinkhorn
        of the iteration (rows are exact).
    """

    temp: jax.Array
    bend: jax.Array
    cost: jax.Array
    sinkhorn_error: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CoreResult:
    """Result of a TPS-RPM style registration (a pytree).

    Attributes:
      f: forward warp (source -> target), a :class:`ThinPlateSpline`.
      g: backward warp (target -> source) for bidirectional methods, else None.
      corr: ``(n, m)`` soft correspondence (inlier block) of the last E-step.
      cost: objective terms of the final fits: ``[data_f, bend_f, rot_f]``
        and, when ``g`` exists, ``[data_g, bend_g, rot_g]`` after them.  The
        normal methods document their own terms.
      trace: :class:`RPMTrace` of the annealing (or the normal methods' trace).
      normal_corr: ``(k, k')`` soft correspondence between source and target
        normals for the methods that have one, else None.
    """

    f: tps.ThinPlateSpline
    g: Optional[tps.ThinPlateSpline]
    corr: jax.Array
    cost: jax.Array
    trace: RPMTrace
    normal_corr: Optional[jax.Array] = None

    @property
    def total_cost(self) -> jax.Array:
        """Sum of :attr:`cost` (the reference's demo-selection score; lower is better)."""
        return jnp.sum(self.cost, axis=-1)


def cloud_stats(p_nd, mask_n):
    """Per-axis extent and median of a masked cloud: ``(ext_d, med_d)`` (for the init)."""
    return masked_extent(p_nd, mask_n), masked_median(p_nd, mask_n)


def median_scale_init(x_nd, y_md, x_mask_n, y_mask_m, x_stats=None, y_stats=None):
    """The reference's initial affine map: per-axis extent ratio and median alignment.

    ``x_stats``/``y_stats`` are optional precomputed :func:`cloud_stats`.

    Returns:
      ``(scale_d, trans_d)`` with ``f0(x) = scale * x + trans``.
    """
    ext_x, med_x = cloud_stats(x_nd, x_mask_n) if x_stats is None else x_stats
    ext_y, med_y = cloud_stats(y_md, y_mask_m) if y_stats is None else y_stats
    ok = (ext_x > 0) & (ext_y > 0)
    scale_d = jnp.where(ok, ext_y / jnp.where(ok, ext_x, jnp.ones_like(ext_x)),
                        jnp.ones_like(ext_x))
    trans_d = med_y - med_x * scale_d
    return scale_d, trans_d


def forward_targets(corr_nm, y_md, x_mask_n):
    """Virtual targets and weights of the reference ``prepare_fit_ThinPlateSpline``.

    Returns:
      ``(targ_nd, wt_n)``: ``targ_i = sum_j m_ij y_j / w_i`` (0 where
      ``w_i == 0``) and ``wt_i = w_i / n`` with ``n`` the valid count; weights
      below ``eps^2`` times the largest are set to 0.
    """
    dt = corr_nm.dtype
    wt_n = jnp.sum(corr_nm, axis=1)
    pos = wt_n > 0
    targ_nd = mm(corr_nm, y_md) / jnp.where(pos, wt_n, jnp.ones_like(wt_n))[:, None]
    targ_nd = jnp.where(pos[:, None], targ_nd, jnp.zeros_like(targ_nd))
    n_valid = jnp.maximum(jnp.sum(x_mask_n.astype(dt)), 1.0)
    wt_n = jnp.where(x_mask_n, wt_n, jnp.zeros_like(wt_n)) / n_valid
    # weights below eps^2 of the largest change the fit by less than rounding; flushing them
    # keeps subnormal numbers (100x slower on CPUs) out of the linear solve
    eps = jnp.finfo(dt).eps
    wt_n = jnp.where(wt_n > eps * eps * jnp.max(wt_n), wt_n, jnp.zeros_like(wt_n))
    return targ_nd, wt_n


def uniform_targets(corr_nm, y_md, fx_nd, x_mask_n):
    """Targets and weights of the uniform-weight M-step (the reference GPU path's fit).

    Every valid point gets weight ``1 / n``; its target is the correspondence
    mean ``sum_j m_ij y_j`` completed by its outlier mass ``1 - sum_j m_ij``
    at its current position ``f(x_i)`` (an unmatched point stays where it is).

    Returns:
      ``(targ_nd, wt_n)``.
    """
    dt = corr_nm.dtype
    mass_n = jnp.sum(corr_nm, axis=1)
    targ_nd = mm(corr_nm, y_md) + (1.0 - mass_n)[:, None] * fx_nd
    targ_nd = jnp.where(x_mask_n[:, None], targ_nd, jnp.zeros_like(targ_nd))
    n_valid = jnp.maximum(jnp.sum(x_mask_n.astype(dt)), 1.0)
    return targ_nd, x_mask_n.astype(dt) / n_valid


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RPMParams:
    """Continuous hyper-parameters of TPS-RPM (arrays: vmap, schedule or differentiate)."""

    bend_init: jax.Array
    bend_final: jax.Array
    temp_init: jax.Array
    temp_final: jax.Array
    rot_d: jax.Array
    outlier_prior: jax.Array
    outlier_frac: jax.Array


def translation_init(x_nd, y_md, x_mask_n, y_mask_m, x_stats=None, y_stats=None):
    """Median alignment without the per-axis scale: ``(ones_d, med_y - med_x)``.

    The reference's per-axis extent ratio (:func:`median_scale_init`) is
    undefined-to-wild on a nearly flat cloud (a sheet: its thickness is noise)
    and biased by occlusion and outliers; in jointly normalised coordinates
    (:func:`tpsn_jax.register`) the two clouds already share one scale.
    """
    _, med_x = cloud_stats(x_nd, x_mask_n) if x_stats is None else x_stats
    _, med_y = cloud_stats(y_md, y_mask_m) if y_stats is None else y_stats
    return jnp.ones_like(med_x), med_y - med_x


def identity_init(x_nd, y_md, x_mask_n, y_mask_m, x_stats=None, y_stats=None):
    """The identity map ``(ones_d, zeros_d)`` (for clouds already aligned, e.g. by
    :func:`rigid_anneal`)."""
    return jnp.ones(x_nd.shape[1], x_nd.dtype), jnp.zeros(x_nd.shape[1], x_nd.dtype)


INITS = {"median_scale": median_scale_init, "translation": translation_init,
         "identity": identity_init}


def median_spacing(p_nd, mask_n):
    """Median nearest-neighbour distance of a masked cloud (traceable; ``(n, n)`` memory).

    Returns 0 for fewer than two valid points.
    """
    d2_nn = kernels.pairwise_sqdist(p_nd, p_nd)
    n = p_nd.shape[0]
    off = mask_n[:, None] & mask_n[None, :] & ~jnp.eye(n, dtype=bool)
    big = jnp.asarray(jnp.finfo(p_nd.dtype).max, p_nd.dtype)
    nearest_n = jnp.min(jnp.where(off, d2_nn, big), axis=1)
    ok_n = mask_n & (nearest_n < big)
    med = masked_median(nearest_n, ok_n)
    return jnp.where(jnp.any(ok_n), jnp.sqrt(jnp.maximum(med, 0.0)), jnp.zeros_like(med))


def tps_rpm_core(x_nd, y_md, x_mask_n, y_mask_m, params: RPMParams, log_prior_nm=None, *,
                 n_iter: int, em_iter: int, sinkhorn_iters: int,
                 bidirectional: bool, sys_f=None, sys_g=None, x_stats=None,
                 y_stats=None, uniform_weights: bool = False, proj_f=None,
                 proj_g=None, remat: bool = False, prior_t=None,
                 init: str = "median_scale") -> CoreResult:
    """Traceable TPS-RPM (one-sided or bidirectional); arguments already validated.

    ``sys_f``/``sys_g`` (:func:`tps.prepare_tps_system` of ``x``/``y`` with
    ``params.rot_d``) and ``x_stats``/``y_stats`` (:func:`cloud_stats`) may be
    passed precomputed, e.g. once per demonstration cloud for a batch of test
    clouds (:mod:`tpsn_jax._src.batch`); the result is the same.

    ``uniform_weights`` (static) replaces the M-step by :func:`uniform_targets`
    (weights ``1/n``, the reference GPU path's approximation); its fits then
    depend on the targets only through a fixed affine map per iteration, which
    ``proj_f``/``proj_g`` may pass precomputed (``(g_tNn, h_tNd)`` stacked over
    the ``n_iter`` iterations, :func:`tps.tps_projection` of the bend schedule).

    ``prior_t`` (``(n_iter,)``, optional) replaces ``params.outlier_prior`` by
    one outlier prior per outer iteration; ``init`` (static) names the initial
    affine map (:data:`INITS`: the reference's ``"median_scale"``, or
    ``"translation"``).  The defaults are the reference algorithm.
    """
    if (proj_f is not None or proj_g is not None) and not uniform_weights:
        raise ValueError("proj_f / proj_g need uniform_weights=True")
    n, d = x_nd.shape
    m = y_md.shape[0]
    dt = x_nd.dtype
    bends_t = loglinspace(params.bend_init, params.bend_final, n_iter)
    temps_t = loglinspace(params.temp_init, params.temp_final, n_iter)
    n_valid = jnp.sum(x_mask_n.astype(dt))
    m_valid = jnp.sum(y_mask_m.astype(dt))

    if init not in INITS:
        raise ValueError(f"init must be one of {tuple(INITS)}, got {init!r}")
    scale_d, trans_d = INITS[init](x_nd, y_md, x_mask_n, y_mask_m, x_stats, y_stats)
    f0 = tps.affine_spline(x_nd, jnp.diag(scale_d), trans_d)
    g0 = tps.affine_spline(y_md, jnp.diag(1.0 / scale_d), -trans_d / scale_d)
    if sys_f is None:
        sys_f = tps.prepare_tps_system(x_nd, x_mask_n, params.rot_d)
    if not bidirectional:
        sys_g = None
    elif sys_g is None:
        sys_g = tps.prepare_tps_system(y_md, y_mask_m, params.rot_d)
    prior = jnp.zeros((n, m), dt) if log_prior_nm is None else log_prior_nm

    def fit(system, proj, targ, wt, bend):
        if proj is not None:
            return tps.apply_projection(system, proj, targ)
        return tps.solve_tps_system(system, targ, wt, bend)

    def em_step(carry, row):
        bend, temp, pf, pg, prior_i = row
        # fx_nd = f(x), gy_md = g(y): the values of the last refit (one Gram product per fit)
        f, g, fx_nd, gy_md = carry[0], carry[1], carry[5], carry[6]
        log_p_nm = annealing.point_log_affinity(
            fx_nd, y_md, temp, x_nd=x_nd, gy_md=gy_md if bidirectional else None,
            n_valid=n_valid, m_valid=m_valid)
        sk = annealing.soft_correspondence(
            log_p_nm + prior, x_mask_n, y_mask_m,
            params.outlier_prior if prior_i is None else prior_i, params.outlier_frac,
            sinkhorn_iters)
        if uniform_weights:
            targ_nd, wt_n = uniform_targets(sk.corr_nm, y_md, fx_nd, x_mask_n)
        else:
            targ_nd, wt_n = forward_targets(sk.corr_nm, y_md, x_mask_n)
        w_nd, aff_Dd = fit(sys_f, pf, targ_nd, wt_n, bend)
        f = tps.ThinPlateSpline(x_nd, w_nd, aff_Dd)
        fx_nd, cost = tps.fit_values_and_terms(sys_f, w_nd, aff_Dd, targ_nd, wt_n, bend,
                                               params.rot_d)
        if bidirectional:
            if uniform_weights:
                targ_md, wt_m = uniform_targets(sk.corr_nm.T, x_nd, gy_md, y_mask_m)
            else:
                targ_md, wt_m = forward_targets(sk.corr_nm.T, x_nd, y_mask_m)
            w_md, aff_g = fit(sys_g, pg, targ_md, wt_m, bend)
            g = tps.ThinPlateSpline(y_md, w_md, aff_g)
            gy_md, cost_g = tps.fit_values_and_terms(sys_g, w_md, aff_g, targ_md, wt_m, bend,
                                                     params.rot_d)
            cost = jnp.concatenate([cost, cost_g])
        return (f, g, sk.corr_nm, cost, sk.col_error, fx_nd, gy_md)

    def record(carry, row):
        return RPMTrace(row[1], row[0], carry[3], carry[4])

    n_terms = 6 if bidirectional else 3
    fx0_nd = tps.apply_functionals(sys_f, f0.w_nd, f0.aff_Dd)
    gy0_md = tps.apply_functionals(sys_g, g0.w_nd, g0.aff_Dd) if bidirectional else None
    init = (f0, g0 if bidirectional else None, jnp.zeros((n, m), dt), jnp.zeros((n_terms,), dt),
            jnp.zeros((), dt), fx0_nd, gy0_md)
    (f, g, corr, cost, _, _, _), trace = annealing.anneal(
        em_step, init, (bends_t, temps_t, proj_f, proj_g, prior_t), em_iter=em_iter,
        record=record, remat=remat)
    return CoreResult(f, g, corr, cost, trace)


def default_rot(d: int):
    return (1e-4, 1e-4, 1e-1) if d == 3 else (1e-4, 1e-4)


def validate_rpm_args(x, y, x_mask, y_mask, n_iter, em_iter, bend_init, bend_final, temp_init,
                      temp_final, rot_coef, outlier_prior, outlier_frac, sinkhorn_iters):
    """Eager checks of the arguments shared by every RPM entry point.

    Returns:
      ``(x_nd, y_md, x_mask_n, y_mask_m, params, counts)`` with ``counts`` the
      static ``dict(n_iter=, em_iter=, sinkhorn_iters=)``.
    """
    x_nd, y_md = validate.cloud_pair(x, "x", y, "y")
    n, d = x_nd.shape
    m = y_md.shape[0]
    dt = x_nd.dtype
    x_mask_n = validate.mask(x_mask, n, "x_mask")
    y_mask_m = validate.mask(y_mask, m, "y_mask")
    # dense (n, m) correspondence blocks and the two bordered kernel systems
    validate.dense_memory(
        dt.itemsize * (8.0 * n * m + 4.0 * (n + d + 1) ** 2 + 4.0 * (m + d + 1) ** 2),
        f"registering {n} onto {m} points",
        "use tps_rpm_bij_subsampled (farthest-point control points) or voxel_downsample the "
        "clouds first")
    counts = dict(n_iter=validate.count(n_iter, "n_iter"),
                  em_iter=validate.count(em_iter, "em_iter"),
                  sinkhorn_iters=validate.count(sinkhorn_iters, "sinkhorn_iters"))
    bend_init, bend_final = validate.schedule(bend_init, bend_final, "bend", dt)
    temp_init, temp_final = validate.schedule(temp_init, temp_final, "temp", dt)
    rot_d = validate.rot_coef(default_rot(d) if rot_coef is None else rot_coef, d, dt)
    params = RPMParams(bend_init, bend_final, temp_init, temp_final, rot_d,
                       validate.positive_scalar(outlier_prior, "outlier_prior", dt,
                                                log_domain=True),
                       validate.positive_scalar(outlier_frac, "outlier_frac", dt, log_domain=True))
    return x_nd, y_md, x_mask_n, y_mask_m, params, counts


def denormalize_spline(f: tps.ThinPlateSpline, centre, scale) -> tps.ThinPlateSpline:
    """The spline ``p -> s f((p - c) / s) + c`` expressed on the original centres (exact).

    ``-r`` (3-D) is homogeneous, so the kernel weights are unchanged; for
    ``r^2 log r`` (2-D) they scale by ``1 / s`` and the ``log s`` part of the
    kernel is a constant (by the side conditions) absorbed in the translation.
    """
    d = f.dim
    ctrl = f.ctrl_nd * scale + centre[None, :]
    lin = f.aff_Dd[1:]
    trans = scale * f.aff_Dd[0] - mm(centre, lin) + centre
    w = f.w_nd
    if d == 2:
        r2_n = jnp.sum(ctrl * ctrl, axis=1)
        trans = trans - (jnp.log(scale) / scale) * mm(r2_n, w)
        w = w / scale
    return tps.ThinPlateSpline(ctrl, w, jnp.concatenate([trans[None, :], lin], axis=0))


# ---- the robust, unit-free TPS-RPM behind ``register(method="auto")`` ----------------------------
def unit_box(x_nd, y_md, x_mask_n, y_mask_m):
    """Centre and side of the masked union's bounding box: ``(c_d, s)`` (``s > 0``)."""
    pts = jnp.concatenate([x_nd, y_md])
    mask = jnp.concatenate([x_mask_n, y_mask_m])[:, None]
    big = jnp.asarray(jnp.finfo(pts.dtype).max, pts.dtype)
    lo = jnp.min(jnp.where(mask, pts, big), axis=0)
    hi = jnp.max(jnp.where(mask, pts, -big), axis=0)
    side = jnp.max(hi - lo)
    side = jnp.where(side > 0, side, jnp.ones_like(side))
    return 0.5 * (lo + hi), side


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AutoParams:
    """Continuous hyper-parameters of ``"auto"``, in unit-box units.

    Attributes:
      bend_init, bend_final: bending-coefficient schedule (log-spaced).
      temp_init: first temperature (squared unit-box lengths: a fraction of
        the union's largest side squared).
      temp_spacing: the last temperature is ``temp_spacing * h^2``, ``h`` the
        larger of the two clouds' median nearest-neighbour spacings, but at
        least ``temp_init / temp_ratio``.
      temp_ratio: the largest ``temp_init / temp_final`` (a curve's spacing
        falls like ``1 / n``: without the cap a dense contour would be
        annealed over many decades in ``n_iter`` steps, too fast to track).
      rigid_temp_init: first temperature of the rigid stage (``rigid_iter > 0``).
      rigid_temp_end: the rigid stage ends at ``rigid_temp_end`` times the TPS
        stage's first temperature.
      rot_d: ``(d,)`` rotation coefficients.
      outlier_prior: outlier prior at the last temperature.
      prior_power: the prior of iteration ``t`` is
        ``min(1, outlier_prior * (T_t / T_final) ** prior_power)``; with
        ``d / 2`` it follows the Gaussian normalisation of a uniform outlier
        component (CPD's ``w``): the prior relative to one match's
        ``exp(-r^2 / 2T)`` grows like ``T^{d/2}``.
      outlier_frac: outlier marginal fraction of the Sinkhorn (``1``: the
        outlier row and column can take any number of points, so the
        outlier fraction is estimated by the balancing, not fixed).
    """

    bend_init: jax.Array
    bend_final: jax.Array
    temp_init: jax.Array
    temp_spacing: jax.Array
    rot_d: jax.Array
    outlier_prior: jax.Array
    prior_power: jax.Array
    outlier_frac: jax.Array
    temp_ratio: jax.Array
    rigid_temp_init: jax.Array
    rigid_temp_end: jax.Array


def auto_schedule(xu_nd, yu_md, x_mask_n, y_mask_m, hp: AutoParams, n_iter: int):
    """``(temp_init, temp_final, prior_t)`` of ``"auto"`` for clouds in the unit box."""
    dt = xu_nd.dtype
    h = jnp.maximum(median_spacing(xu_nd, x_mask_n), median_spacing(yu_md, y_mask_m))
    tiny = jnp.asarray(1e-12, dt)
    temp_final = jnp.maximum(jnp.maximum(hp.temp_spacing * h * h, hp.temp_init / hp.temp_ratio),
                             tiny)
    temp_init = jnp.maximum(hp.temp_init, temp_final)
    temps_t = loglinspace(temp_init, temp_final, n_iter)
    log_prior_t = jnp.log(hp.outlier_prior) + hp.prior_power * jnp.log(temps_t / temp_final)
    return temp_init, temp_final, jnp.exp(jnp.minimum(log_prior_t, 0.0))


def weighted_rigid_fit(x_nd, targ_nd, wt_n):
    """Least-squares rotation and translation (Kabsch) of ``x_i -> targ_i`` with weights.

    Returns:
      ``(rot_dd, trans_d)`` with ``x @ rot.T + trans`` the fit, ``det(rot) = +1``; the
      identity rotation (and the weighted-mean translation) where the weights vanish.
    """
    dt = x_nd.dtype
    total = jnp.sum(wt_n)
    safe = jnp.where(total > 0, total, jnp.ones_like(total))
    mu_x = mm(wt_n, x_nd) / safe
    mu_t = mm(wt_n, targ_nd) / safe
    cov_dd = mm(((x_nd - mu_x) * wt_n[:, None]).T, targ_nd - mu_t)  # sum w x t^T
    u_dd, _, vt_dd = jnp.linalg.svd(cov_dd)
    d = x_nd.shape[1]
    sign = jnp.sign(jnp.linalg.det(mm(u_dd, vt_dd)))
    fix_d = jnp.concatenate([jnp.ones((d - 1,), dt), jnp.where(sign == 0, 1.0, sign)[None]])
    rot_dd = mm(vt_dd.T * fix_d[None, :], u_dd.T)
    rot_dd = jnp.where(total > 0, rot_dd, jnp.eye(d, dtype=dt))
    return rot_dd, mu_t - mm(rot_dd, mu_x)


def rigid_anneal(x_nd, y_md, x_mask_n, y_mask_m, temps_t, outlier_prior, outlier_frac,
                 sinkhorn_iters: int):
    r"""Deterministic annealing of a rigid map (rotation + translation), the first stage of
    ``"auto"`` (as CPD users run rigid, then deformable registration).

    Starts at the median translation; at each temperature ``T`` of ``temps_t`` the outlier
    Sinkhorn of :math:`\exp(-|R x_i + t - y_j|^2 / 2T)` gives soft correspondences, and the
    weighted Procrustes fit of ``x_i`` onto their targets (:func:`forward_targets`) the next
    ``(R, t)``.

    Returns:
      ``(rot_dd, trans_d)``: the map ``x @ rot.T + trans``.
    """
    dt = x_nd.dtype
    d = x_nd.shape[1]
    _, trans0 = translation_init(x_nd, y_md, x_mask_n, y_mask_m)

    def step(carry, temp):
        rot_dd, trans_d = carry
        fx_nd = mm(x_nd, rot_dd.T) + trans_d
        log_p_nm = annealing.point_log_affinity(fx_nd, y_md, temp)
        sk = annealing.soft_correspondence(log_p_nm, x_mask_n, y_mask_m, outlier_prior,
                                           outlier_frac, sinkhorn_iters)
        targ_nd, wt_n = forward_targets(sk.corr_nm, y_md, x_mask_n)
        return weighted_rigid_fit(x_nd, targ_nd, wt_n)

    (rot_dd, trans_d), _ = annealing.anneal(step, (jnp.eye(d, dtype=dt), trans0), temps_t,
                                            em_iter=1, record=lambda carry, temp: None)
    return rot_dd, trans_d


def compose_rigid(f: tps.ThinPlateSpline, x_nd, rot_dd, trans_d) -> tps.ThinPlateSpline:
    """``p -> f(p @ rot.T + trans)`` on the centres ``x`` (``f``'s centres are
    ``x @ rot.T + trans``): exact, the kernels depend on distances only."""
    lin = f.aff_Dd[1:]
    trans = f.aff_Dd[0] + mm(trans_d, lin)
    return tps.ThinPlateSpline(x_nd, f.w_nd, jnp.concatenate([trans[None, :], mm(rot_dd.T, lin)],
                                                             axis=0))


def post_rigid_inverse(g: tps.ThinPlateSpline, rot_dd, trans_d) -> tps.ThinPlateSpline:
    """``q -> (g(q) - trans) @ rot`` (the inverse of the rigid map after ``g``): exact."""
    aff = jnp.asarray(g.aff_Dd).at[0].add(-trans_d)
    return tps.ThinPlateSpline(g.ctrl_nd, mm(g.w_nd, rot_dd), mm(aff, rot_dd))


def mixture_log_likelihood(fx_nd, y_md, x_mask_n, y_mask_m, temp, prior):
    """``sum_j log(prior + sum_i exp(-|f(x_i) - y_j|^2 / 2T))`` over the valid points: the
    target's log-likelihood under the warped source's Gaussian mixture plus a uniform
    outlier term (up to constants), used to choose between two annealing starts."""
    log_p_nm = annealing.point_log_affinity(fx_nd, y_md, temp)
    log_p_nm = jnp.where(x_mask_n[:, None], log_p_nm, -jnp.inf)
    log_p_nm = jnp.concatenate([log_p_nm, jnp.full((1, y_md.shape[0]), jnp.log(prior),
                                                   log_p_nm.dtype)])
    ll_m = jax.scipy.special.logsumexp(log_p_nm, axis=0)
    return jnp.sum(jnp.where(y_mask_m, ll_m, jnp.zeros_like(ll_m)))


def tps_rpm_auto_core(x_nd, y_md, x_mask_n, y_mask_m, hp: AutoParams, *, n_iter: int,
                      em_iter: int, sinkhorn_iters: int, bidirectional: bool,
                      init: str = "translation", rigid_iter: int = 0,
                      rigid_select: bool = False) -> CoreResult:
    r"""Unit-free, outlier-robust TPS-RPM: the algorithm behind ``register(method="auto")`` (traceable).

    The clouds are mapped together to the unit box (centre and largest side
    of the union's bounding box), registered there by :func:`tps_rpm_core`'s
    annealing, and the warps are rewritten exactly on the original
    coordinates (``cost`` and ``trace`` stay in unit-box units).  What differs from the reference
    defaults, each chosen on a tuning set of synthetic clouds
    (``benchmarks/accuracy.py``; values in ``tpsn_jax.Params.default("auto")``):

    * the last temperature follows the clouds' sampling density:
      ``T_final = temp_spacing * h^2``, ``h`` the larger median
      nearest-neighbour spacing, but at most ``temp_ratio`` below the first,
      annealed over 95 iterations by default (lfd: 20);
    * the outlier row and column take any number of points
      (``outlier_frac=1``): the outlier fraction is estimated by the balancing
      against the prior, not fixed at 1 %;
    * the outlier prior may follow the temperature (``prior_power``);
    * the initial map is the median translation (``init="translation"``);
      the reference's per-axis extent ratio is wild on flat clouds;
    * a rigid first stage, as CPD users run rigid, then deformable
      registration (below);
    * the rotation coefficient is uniform.

    ``rigid_iter > 0`` (static) runs :func:`rigid_anneal` first over ``rigid_iter``
    temperatures log-spaced from ``hp.rigid_temp_init`` to the TPS stage's first temperature
    times ``hp.rigid_temp_end``; the TPS annealing then starts from the rigidly moved source
    (identity init) and the warp is rewritten exactly on the original source.
    ``rigid_select`` (static) runs the annealing from ``init`` as well and keeps the result
    whose :func:`mixture_log_likelihood` at the last temperature is higher.
    """
    c, s = unit_box(x_nd, y_md, x_mask_n, y_mask_m)
    xu, yu = (x_nd - c[None, :]) / s, (y_md - c[None, :]) / s
    temp_init, temp_final, prior_t = auto_schedule(xu, yu, x_mask_n, y_mask_m, hp, n_iter)
    params = RPMParams(hp.bend_init, hp.bend_final, temp_init, temp_final, hp.rot_d,
                       hp.outlier_prior, hp.outlier_frac)
    kw = dict(n_iter=n_iter, em_iter=em_iter, sinkhorn_iters=sinkhorn_iters,
              bidirectional=bidirectional, prior_t=prior_t)
    if rigid_iter > 0:
        t_end = temp_init * hp.rigid_temp_end
        temps_r = loglinspace(jnp.maximum(hp.rigid_temp_init, t_end), t_end, rigid_iter)
        rot_dd, trans_d = rigid_anneal(xu, yu, x_mask_n, y_mask_m, temps_r, hp.outlier_prior,
                                       hp.outlier_frac, sinkhorn_iters)
        xr = mm(xu, rot_dd.T) + trans_d
        res = tps_rpm_core(xr, yu, x_mask_n, y_mask_m, params, None, init="identity", **kw)
        res = dataclasses.replace(res, f=compose_rigid(res.f, xu, rot_dd, trans_d), g=(
            None if res.g is None else post_rigid_inverse(res.g, rot_dd, trans_d)))
        if rigid_select:
            plain = tps_rpm_core(xu, yu, x_mask_n, y_mask_m, params, None, init=init, **kw)
            score = lambda r: mixture_log_likelihood(r.f(xu), yu, x_mask_n, y_mask_m,
                                                     temp_final, hp.outlier_prior)
            take = score(res) >= score(plain)
            res = jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b), res, plain)
    else:
        res = tps_rpm_core(xu, yu, x_mask_n, y_mask_m, params, None, init=init, **kw)
    f = denormalize_box(res.f, c, s)
    g = None if res.g is None else denormalize_box(res.g, c, s)
    return CoreResult(f, g, res.corr, res.cost, res.trace)


def denormalize_box(f: tps.ThinPlateSpline, centre, side) -> tps.ThinPlateSpline:
    """``p -> s f((p - c) / s) + c`` rewritten exactly on the original centres."""
    return denormalize_spline(f, centre, side)


# the rigid first stage's defaults, read from Config / Params (written once there)
RIGID_DEFAULTS = dict(rigid_iter=Config().rigid_stage[0], rigid_select=Config().rigid_stage[1],
                      rigid_temp_init=_COMMON["rigid_temp_init"],
                      rigid_temp_end=_COMMON["rigid_temp_end"])


def validate_auto_args(x, y, x_mask, y_mask, n_iter, em_iter, bend_init, bend_final, temp_init,
                       temp_spacing, rot_coef, outlier_prior, prior_power, outlier_frac,
                       sinkhorn_iters, init, temp_ratio=1e3,
                       rigid_temp_init=None, rigid_temp_end=None):
    """Eager checks of ``"auto"``'s arguments: ``(x, y, x_mask, y_mask, hp, counts)``."""
    x_nd, y_md = validate.cloud_pair(x, "x", y, "y")
    n, d = x_nd.shape
    dt = x_nd.dtype
    x_mask_n = validate.mask(x_mask, n, "x_mask")
    y_mask_m = validate.mask(y_mask, y_md.shape[0], "y_mask")
    counts = dict(n_iter=validate.count(n_iter, "n_iter"),
                  em_iter=validate.count(em_iter, "em_iter"),
                  sinkhorn_iters=validate.count(sinkhorn_iters, "sinkhorn_iters"))
    bend_init, bend_final = validate.schedule(bend_init, bend_final, "bend", dt)
    if init not in INITS:
        raise ValueError(f"init must be one of {tuple(INITS)}, got {init!r}")
    hp = AutoParams(bend_init, bend_final,
                    validate.positive_scalar(temp_init, "temp_init", dt),
                    validate.positive_scalar(temp_spacing, "temp_spacing", dt),
                    validate.rot_coef(rot_coef, d, dt),
                    validate.positive_scalar(outlier_prior, "outlier_prior", dt,
                                             log_domain=True),
                    validate.scalar(prior_power, "prior_power", dt, positive=False),
                    validate.positive_scalar(outlier_frac, "outlier_frac", dt, log_domain=True),
                    validate.positive_scalar(temp_ratio, "temp_ratio", dt),
                    validate.positive_scalar(RIGID_DEFAULTS["rigid_temp_init"] if rigid_temp_init
                                             is None else rigid_temp_init, "rigid_temp_init", dt),
                    validate.positive_scalar(RIGID_DEFAULTS["rigid_temp_end"] if rigid_temp_end
                                             is None else rigid_temp_end, "rigid_temp_end", dt))
    return x_nd, y_md, x_mask_n, y_mask_m, hp, counts
