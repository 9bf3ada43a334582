r"""TPSN-RPM (paper Algorithm 2) and the two normal-aware baselines of Table I.

**TPSN-RPM** registers points and normals with two soft correspondence
matrices.  Each E/M step at temperature ``T``, bend ``lambda``, normal
temperature ``T_N`` and normal weight ``beta``:

1. ``M`` exactly as in :func:`~tpsn_jax.tps_rpm`:
   ``m_ij ∝ exp(-|f(x_i) - y_j|^2 / 2T)``, balanced with outliers; point
   targets ``ŷ_i = sum_j m_ij y_j / w_i``, weights ``w_i / n``.
2. Normalisation coefficients (eq. 13) ``alpha_k = |J_f~(s_k) u_k|`` from
   ``f~`` = the point-only fit to this step's point targets (the paper's "point
   registration without the normals information"), and the current warped
   unit normals ``û_k = J_f(s_k) u_k / |J_f(s_k) u_k|``.
3. ``Q`` (eq. 16-17): ``q_kl ∝ pi_kl exp(-|v_l - û_k|^2 / 2T_N)`` with the site
   prior ``pi_kl = exp(-|t_l - f(s_k)|^2 / 2T)`` at the *point* temperature,
   balanced with its own outlier prior and fraction.  With
   ``sign_invariant=True`` (PCA normals whose sign is arbitrary) the distance
   is ``min(|v_l - û_k|^2, |v_l + û_k|^2)`` and each ``v_l`` enters the targets
   with the sign closer to ``û_k``.
4. The weighted TPSN refit (eq. 18-19) with *unit* normal targets.

**Why unit targets (the M-step for the normals).**  Eq. 15 compares unit
vectors: ``n_k = J_f(s_k) u_k / alpha_k`` is the warped normal normalised by
eq. 13, and ``|v - n|^2 = 2 (1 - cos)`` (eq. 12) holds only for unit ``n``.
For fixed ``Q`` and unit ``n_k``, with ``r_k = sum_l q_kl v_l``,

    sum_l q_kl |v_l - n_k|^2 = 2 w̃_k - 2 n_k . r_k
                              = |r_k| |n_k - r_k / |r_k||^2 + 2 (w̃_k - |r_k|),

so the normal term is minimised by ``n_k = r_k / |r_k|`` with weight
``|r_k|`` (the resultant length: 1 for one confident match, less for a
spread of directions, 0 for cancelling ones).  Writing ``n_k`` as
``J_f(s_k) u_k / alpha_k`` keeps the fit least squares: ``J_f(s_k) u_k`` is fit
to ``alpha_k r_k / |r_k|`` with weight ``beta |r_k| / (k alpha_k^2)`` (``k`` the
number of valid normals).  Fitting instead to the soft *mean*
``v̂_k = r_k / w̃_k`` (length < 1 while ``Q`` is soft) asks every refit to
shorten ``J_f u_k``; and with ``alpha_k`` taken from the previous warp each
refit feeds the next (``|J u| -> alpha |v̂| -> ...``), a ratchet that collapses
or folds the warp at large ``beta`` (measured on the insertion scene: point
errors of 4-7 cm and det J down to 0.01 when the scene is registered onto
itself).  With ``alpha_k`` from the point-only fit and unit targets the
normal term constrains the directions of ``J_f u_k`` and leaves their lengths
to the points; ``normal_scale="previous_warp"`` (core only) keeps the
previous-warp ``alpha_k`` for that ablation.

Annealing (Algorithm 2): ``n_iter`` outer iterations, ``T``, ``lambda`` and
``T_N`` log-spaced downwards, ``beta`` log-spaced upwards, ``em_iter`` E/M steps
each.  Temperatures enter as ``exp(-d^2 / 2T)``, the convention of the
reference TPS-RPM (the paper writes ``exp(-d^2 / T)``: its ``T`` is twice ours).
The initial warp is the median/scale affine map of :func:`~tpsn_jax.tps_rpm`.
``beta`` has units of length^2 (an angle cost ``|v - u|^2`` of 1 weighs like a
squared point error of ``beta``); ``lambda`` has the TPS kernel's units (see
:mod:`tpsn_jax._src.normals`).

**TPS-RPM then TPSN** runs :func:`~tpsn_jax.tps_rpm`, reuses its point
correspondences for the normals (``q_kl = m_{i(k) j(l)}`` with ``i(k)`` the
source point nearest to site ``k``, ``j(l)`` the target point nearest to site
``l``; exact when sites coincide with points; among the normals of two
matched sites only pairs with agreeing directions, see ``normal_gate``), and
makes one TPSN fit with the final bend and ``beta``, with unit normal targets
as above and ``alpha_k`` from the TPS-RPM warp.

**TPS-RPMA** adds artificial points ``s_k + eps u_k`` and ``t_l + eps v_l`` to
the clouds and runs plain TPS-RPM on the augmented clouds.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from tpsn_jax._src import anneal, annealing, kernels, normals, tps, validate
from tpsn_jax._src.linalg import einsum, loglinspace, mm


class TPSNTrace(NamedTuple):
    """One row per outer iteration of TPSN-RPM.

    Attributes:
      temp, bend, normal_temp, beta: ``(t,)`` schedules.
      cost: ``(t, 4)`` terms after the iteration's last refit, ordered as
        the result's ``cost``: point residual, normal residual (with beta),
        bend term, rotation term.
      sinkhorn_error: ``(t,)`` column error of the point Sinkhorn.
      normal_sinkhorn_error: ``(t,)`` column error of the normal Sinkhorn.
      normal_length: ``(t, 2)`` smallest and largest ``|J_f(s_k) u_k|`` over the
        valid normals after the iteration (1 for a warp that keeps the normals'
        lengths; a collapsing warp drives it towards 0).
    """

    temp: jax.Array
    bend: jax.Array
    normal_temp: jax.Array
    beta: jax.Array
    cost: jax.Array
    sinkhorn_error: jax.Array
    normal_sinkhorn_error: jax.Array
    normal_length: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NormalParams:
    """Continuous normal hyper-parameters (arrays)."""

    normal_temp_init: jax.Array
    normal_temp_final: jax.Array
    beta_init: jax.Array
    beta_final: jax.Array
    normal_outlier_prior: jax.Array
    normal_outlier_frac: jax.Array


def directional_jacobian(f, sites_kd, dirs_kd):
    """``J_f(s_k) u_k`` for any spline with a ``.jacobian``: ``(k, d)``."""
    return einsum("kga,ka->kg", f.jacobian(sites_kd), dirs_kd)


def safe_norm(v_kd):
    """Row norms ``(k,)`` of ``v_kd``, 0 for zero rows, with finite gradients there."""
    sq_k = jnp.sum(v_kd * v_kd, axis=1)
    pos = sq_k > jnp.finfo(v_kd.dtype).tiny
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq_k, jnp.ones_like(sq_k))),
                     jnp.zeros_like(sq_k))


def normal_targets(f, x_sites_kd, x_dirs_kd, y_sites_ld, y_dirs_ld, temp, normal_temp, nparams,
                   x_nmask_k, y_nmask_l, sinkhorn_iters, sign_invariant, alpha_k=None):
    """The Q-update of TPSN-RPM and the unit normal targets it implies.

    ``alpha_k`` (``(k,)``) overrides the normalisation coefficients
    ``|J_f(s_k) u_k|`` of the current warp.

    Returns:
      ``(q_kl, target_kd, resultant_k, alpha_k, col_error)``: unit targets
      ``r_k / |r_k|`` and resultant lengths ``|r_k|`` (see the module docstring).
    """
    dt = x_sites_kd.dtype
    tiny = jnp.finfo(dt).tiny
    ju_kd = directional_jacobian(f, x_sites_kd, x_dirs_kd)
    ju_len = safe_norm(ju_kd)
    if alpha_k is None:
        alpha_k = ju_len
    alpha_k = jnp.where(alpha_k > tiny, alpha_k, jnp.ones_like(alpha_k))
    uhat_kd = ju_kd / jnp.where(ju_len > tiny, ju_len, jnp.ones_like(ju_len))[:, None]
    log_prior_kl = -kernels.pairwise_sqdist(f(x_sites_kd), y_sites_ld) / (2.0 * temp)
    dist_kl = kernels.pairwise_sqdist(uhat_kd, y_dirs_ld)
    if sign_invariant:
        dist_kl = jnp.minimum(dist_kl, kernels.pairwise_sqdist(-uhat_kd, y_dirs_ld))
    logits = log_prior_kl - dist_kl / (2.0 * normal_temp)
    sk = annealing.soft_correspondence(logits, x_nmask_k, y_nmask_l,
                                       nparams.normal_outlier_prior,
                                       nparams.normal_outlier_frac, sinkhorn_iters)
    q_kl = sk.corr_nm
    target_kd, resultant_k = unit_normal_targets(q_kl, uhat_kd, y_dirs_ld, sign_invariant)
    return q_kl, target_kd, resultant_k, alpha_k, sk.col_error


def unit_normal_targets(q_kl, uhat_kd, y_dirs_ld, sign_invariant):
    """Unit normal targets ``r_k / |r_k|`` and resultants ``|r_k|``, ``r_k = sum_l q_kl v_l``.

    With ``sign_invariant`` each ``v_l`` enters with the sign closer to
    ``uhat_k``.  Where ``r_k = 0`` (no mass, or cancelling normals) the target
    is 0 and so is its resultant (and hence its fit weight).
    """
    if sign_invariant:
        sign_kl = jnp.where(mm(uhat_kd, y_dirs_ld.T) >= 0, 1.0, -1.0).astype(q_kl.dtype)
        r_kd = mm(q_kl * sign_kl, y_dirs_ld)
    else:
        r_kd = mm(q_kl, y_dirs_ld)
    sq_k = jnp.sum(r_kd * r_kd, axis=1)
    pos = sq_k > jnp.finfo(q_kl.dtype).tiny
    len_k = jnp.sqrt(jnp.where(pos, sq_k, jnp.ones_like(sq_k)))  # no NaN gradient at r = 0
    target_kd = r_kd / len_k[:, None]
    return jnp.where(pos[:, None], target_kd, jnp.zeros_like(target_kd)), jnp.where(
        pos, len_k, jnp.zeros_like(len_k))


def _normal_fit_weights(resultant_k, alpha_k, beta, x_nmask_k):
    dt = resultant_k.dtype
    count = jnp.maximum(jnp.sum(x_nmask_k.astype(dt)), 1.0)
    return jnp.where(x_nmask_k, beta * resultant_k / (count * alpha_k * alpha_k),
                     jnp.zeros_like(resultant_k))


def _tpsn_cost(system, f, targ_nd, wt_n, vt_kd, nwt_k, bend, rot_d):
    n = targ_nd.shape[0]
    c_Nd = jnp.concatenate([f.w_nd, f.v_kd])
    vals = tps.apply_functionals(system, c_Nd, f.aff_Dd)
    res_n, res_k = vals[:n] - targ_nd, vals[n:] - vt_kd
    terms = tps.objective_terms(system, c_Nd, f.aff_Dd, jnp.concatenate([targ_nd, vt_kd]),
                                jnp.concatenate([wt_n, nwt_k]), bend, rot_d)
    return jnp.stack([jnp.sum(wt_n[:, None] * res_n * res_n),
                      jnp.sum(nwt_k[:, None] * res_k * res_k), terms[1], terms[2]])


def tpsn_rpm_core(x_nd, y_md, xs_kd, xu_kd, ys_ld, yv_ld, x_mask_n, y_mask_m, x_nmask_k,
                  y_nmask_l, params: anneal.RPMParams, nparams: NormalParams, *, n_iter: int,
                  em_iter: int, sinkhorn_iters: int, sign_invariant: bool,
                  remat: bool = False, normal_weight_k=None,
                  normal_scale: str = "point_fit") -> anneal.CoreResult:
    """Traceable TPSN-RPM; arguments already validated.

    ``remat=True`` wraps each outer iteration in ``jax.checkpoint``;
    ``normal_weight_k`` (``(k,)``, default all 1) multiplies each source
    normal's fit weight (learned weights, see :mod:`tpsn_jax.sim.tuning`);
    ``normal_scale`` is ``"point_fit"`` (the algorithm) or ``"previous_warp"``
    (the ablation of the module docstring).
    """
    if normal_scale not in ("point_fit", "previous_warp"):
        raise ValueError(f"normal_scale must be 'point_fit' or 'previous_warp', got "
                         f"{normal_scale!r}")
    n, d = x_nd.shape
    k = xs_kd.shape[0]
    dt = x_nd.dtype
    bends_t = loglinspace(params.bend_init, params.bend_final, n_iter)
    temps_t = loglinspace(params.temp_init, params.temp_final, n_iter)
    ntemps_t = loglinspace(nparams.normal_temp_init, nparams.normal_temp_final, n_iter)
    betas_t = loglinspace(nparams.beta_init, nparams.beta_final, n_iter)
    scale_d, trans_d = anneal.median_scale_init(x_nd, y_md, x_mask_n, y_mask_m)
    f0 = normals.affine_tpsn(x_nd, xs_kd, xu_kd, jnp.diag(scale_d), trans_d)
    system = normals.prepare_tpsn_system(x_nd, x_mask_n, xs_kd, xu_kd, x_nmask_k, params.rot_d)

    def em_step(carry, row):
        bend, temp, ntemp, beta = row
        f = carry[0]
        c_Nd = jnp.concatenate([f.w_nd, f.v_kd])
        fx_nd = tps.apply_functionals(system, c_Nd, f.aff_Dd)[:n]
        log_p = annealing.point_log_affinity(fx_nd, y_md, temp)
        sk = annealing.soft_correspondence(log_p, x_mask_n, y_mask_m, params.outlier_prior,
                                           params.outlier_frac, sinkhorn_iters)
        targ_nd, wt_n = anneal.forward_targets(sk.corr_nm, y_md, x_mask_n)
        alpha_k = None
        if normal_scale == "point_fit":  # eq. 13 with f~ the point-only fit of this step
            f_pts = normals.solve_tpsn(system, x_nd, xs_kd, xu_kd, targ_nd, wt_n,
                                       jnp.zeros_like(xs_kd), jnp.zeros((k,), dt), bend)
            ju_pts = tps.apply_functionals(system, jnp.concatenate([f_pts.w_nd, f_pts.v_kd]),
                                           f_pts.aff_Dd)[n:]
            alpha_k = safe_norm(ju_pts)
        q_kl, unit_kd, res_k, alpha_k, nerr = normal_targets(
            f, xs_kd, xu_kd, ys_ld, yv_ld, temp, ntemp, nparams, x_nmask_k, y_nmask_l,
            sinkhorn_iters, sign_invariant, alpha_k)
        vt_kd = alpha_k[:, None] * unit_kd
        nwt_k = _normal_fit_weights(res_k, alpha_k, beta, x_nmask_k)
        if normal_weight_k is not None:  # hook: learned per-normal weights
            nwt_k = nwt_k * normal_weight_k
        f = normals.solve_tpsn(system, x_nd, xs_kd, xu_kd, targ_nd, wt_n, vt_kd, nwt_k, bend)
        cost = _tpsn_cost(system, f, targ_nd, wt_n, vt_kd, nwt_k, bend, params.rot_d)
        return (f, sk.corr_nm, q_kl, cost, sk.col_error, nerr)

    def record(carry, row):
        bend, temp, ntemp, beta = row
        f = carry[0]
        len_k = safe_norm(tps.apply_functionals(system, jnp.concatenate([f.w_nd, f.v_kd]),
                                                f.aff_Dd)[n:])
        big = jnp.asarray(jnp.finfo(dt).max, dt)
        lengths = jnp.stack([jnp.min(jnp.where(x_nmask_k, len_k, big)),
                             jnp.max(jnp.where(x_nmask_k, len_k, -big))])
        return TPSNTrace(temp, bend, ntemp, beta, carry[3], carry[4], carry[5], lengths)

    init = (f0, jnp.zeros((n, y_md.shape[0]), dt), jnp.zeros((k, ys_ld.shape[0]), dt),
            jnp.zeros((4,), dt), jnp.zeros((), dt), jnp.zeros((), dt))
    (f, corr, q, cost, _, _), trace = annealing.anneal(
        em_step, init, (bends_t, temps_t, ntemps_t, betas_t), em_iter=em_iter, record=record,
        remat=remat)
    return anneal.CoreResult(f, None, corr, cost, trace, q)


def _nearest_valid(p_kd, cloud_nd, mask_n):
    d2 = kernels.pairwise_sqdist(p_kd, cloud_nd)
    d2 = jnp.where(mask_n[None, :], d2, jnp.full_like(d2, jnp.inf))
    return jnp.argmin(d2, axis=1)


def tps_rpm_then_tpsn_core(x_nd, y_md, xs_kd, xu_kd, ys_ld, yv_ld, x_mask_n, y_mask_m, x_nmask_k,
                           y_nmask_l, params: anneal.RPMParams, beta, normal_gate, *, n_iter: int,
                           em_iter: int, sinkhorn_iters: int,
                           sign_invariant: bool) -> anneal.CoreResult:
    """Traceable "TPS-RPM then TPSN" baseline."""
    rpm = anneal.tps_rpm_core(x_nd, y_md, x_mask_n, y_mask_m, params, None, n_iter=n_iter,
                              em_iter=em_iter, sinkhorn_iters=sinkhorn_iters, bidirectional=False)
    corr_nm = rpm.corr
    ix_k = _nearest_valid(xs_kd, x_nd, x_mask_n)
    iy_l = _nearest_valid(ys_ld, y_md, y_mask_m)
    q_kl = corr_nm[ix_k][:, iy_l]
    cos_kl = mm(xu_kd, yv_ld.T)
    if sign_invariant:
        cos_kl = jnp.abs(cos_kl)
    q_kl = jnp.where(x_nmask_k[:, None] & y_nmask_l[None, :] & (cos_kl >= normal_gate), q_kl,
                     jnp.zeros_like(q_kl))
    ju_kd = directional_jacobian(rpm.f, xs_kd, xu_kd)
    tiny = jnp.finfo(x_nd.dtype).tiny
    alpha_k = safe_norm(ju_kd)
    alpha_k = jnp.where(alpha_k > tiny, alpha_k, jnp.ones_like(alpha_k))
    unit_kd, res_k = unit_normal_targets(q_kl, ju_kd / alpha_k[:, None], yv_ld, sign_invariant)
    targ_nd, wt_n = anneal.forward_targets(corr_nm, y_md, x_mask_n)
    vt_kd = alpha_k[:, None] * unit_kd
    nwt_k = _normal_fit_weights(res_k, alpha_k, beta, x_nmask_k)
    system = normals.prepare_tpsn_system(x_nd, x_mask_n, xs_kd, xu_kd, x_nmask_k, params.rot_d)
    f = normals.solve_tpsn(system, x_nd, xs_kd, xu_kd, targ_nd, wt_n, vt_kd, nwt_k,
                           params.bend_final)
    cost = _tpsn_cost(system, f, targ_nd, wt_n, vt_kd, nwt_k, params.bend_final, params.rot_d)
    return anneal.CoreResult(f, None, corr_nm, cost, rpm.trace, q_kl)


def tps_rpma_core(x_nd, y_md, xs_kd, xu_kd, ys_ld, yv_ld, x_mask_n, y_mask_m, x_nmask_k,
                  y_nmask_l, params: anneal.RPMParams, eps, *, n_iter: int, em_iter: int,
                  sinkhorn_iters: int) -> anneal.CoreResult:
    """Traceable TPS-RPMA baseline (artificial points along the normals)."""
    n, m = x_nd.shape[0], y_md.shape[0]
    x_aug = jnp.concatenate([x_nd, xs_kd + eps * xu_kd])
    y_aug = jnp.concatenate([y_md, ys_ld + eps * yv_ld])
    rpm = anneal.tps_rpm_core(x_aug, y_aug, jnp.concatenate([x_mask_n, x_nmask_k]),
                              jnp.concatenate([y_mask_m, y_nmask_l]), params, None, n_iter=n_iter,
                              em_iter=em_iter, sinkhorn_iters=sinkhorn_iters, bidirectional=False)
    return anneal.CoreResult(rpm.f, None, rpm.corr[:n, :m], rpm.cost, rpm.trace,
                                     rpm.corr[n:, m:])


def validate_normal_params(normal_temp_init, normal_temp_final, beta_init, beta_final,
                           normal_outlier_prior, normal_outlier_frac, dt) -> NormalParams:
    """Checks TPSN-RPM's normal schedule, beta schedule and normal outlier parameters."""
    ntemp_init, ntemp_final = validate.schedule(normal_temp_init, normal_temp_final,
                                                "normal_temp", dt)
    beta_init = validate.positive_scalar(beta_init, "beta_init", dt)
    beta_final = validate.positive_scalar(beta_final, "beta_final", dt)
    if validate.is_concrete(beta_init) and validate.is_concrete(beta_final) and (
            float(beta_init) > float(beta_final)):
        raise ValueError(f"beta_init must be <= beta_final (beta increases), got "
                         f"beta_init={float(beta_init)} > beta_final={float(beta_final)}")
    return NormalParams(ntemp_init, ntemp_final, beta_init, beta_final,
                        validate.positive_scalar(normal_outlier_prior, "normal_outlier_prior", dt,
                                                 log_domain=True),
                        validate.positive_scalar(normal_outlier_frac, "normal_outlier_frac", dt,
                                                 log_domain=True))
