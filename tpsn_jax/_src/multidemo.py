r"""Trajectory-aware registration of several demonstrations (seed 001 §3.3).

K thin plate splines ``f^1 .. f^K`` (demo ``k``'s cloud to the test cloud) are
optimised jointly:

.. math:: \min_{f^1..f^K} \sum_k \big[ \rho\, d_{L_2}(P', P^k, f^k)
          + \lambda \operatorname{tr}(W_k^T K_k W_k) \big]
          + \eta \sum_t w_t \operatorname{tr}\operatorname{Cov}_k f^k(q^k_t)
          \qquad (3.3)

* **Registration term** (no hard correspondences; two choices):

  - ``"soft_chamfer"`` (default): the symmetric soft-assignment energy at the
    fixed temperature ``T = 2 s^2`` of each step: the mean over warped demo
    points of ``softmin_T_j |f(x_i) - y_j|^2`` plus the mean over test points
    of ``softmin_T_i |f(x_i) - y_j|^2`` (squared length).  It is the free
    energy of TPS-RPM's row- and column-normalised assignments, so the
    TPS-RPM initialisation starts near one of its stationary points, and the
    two directions keep the warp from collapsing onto part of the target.
  - ``"gmm_l2"``: the L2 distance between the Gaussian mixtures of the warped
    demo cloud and the test cloud (Jian and Vemuri, the document's ``d_L2``),
    bandwidth ``s``, scaled by ``(4 pi s^2)^{d/2}`` to be dimensionless
    (in ``[0, 2]``):
    ``mean G(f(x_i) - f(x_j)) - 2 mean G(f(x_i) - y_j) + mean G(y_i - y_j)``,
    ``G(r) = exp(-|r|^2 / 4 s^2)``; robust to outliers (an L2E estimator).

  In both, the bandwidth ``s`` is annealed from coarse to fine inside the
  scan, as TPS-RPM's temperature.  On our two experiments the soft chamfer
  kept the TPS-RPM initialisation better (``benchmarks/RESULTS.md``).
* **Bending term**: ``lambda tr(W^T K W)`` with the TPS kernel of
  :mod:`tpsn_jax._src.tps`.
* **Variance term**: ``w_t tr Cov`` of the K warped gripper positions at each
  time step of the (DTW-aligned) trajectories; ``Cov`` is the ML covariance
  over demos, and ``w_t = (1/K) sum_k exp(-d_kt^2 / sigma^2)`` (eq. 3.4) with
  ``d_kt`` the distance from demo ``k``'s gripper at ``t`` to its own cloud.

**Parametrisation** (optax solvers): each warp is ``f(x) = K(x) w + [1, x] a`` with
``w = m * (I - P (P^T P)^{-1} P^T) g`` (``m`` the cloud mask), the orthogonal
projection of a free ``g`` onto the side conditions ``P^T w = 0`` with zero
weight on padded centres, so every iterate is a valid spline.

**Solvers** (``solver=``; all keep every iterate a valid spline):

* ``"gradient"`` (default): one fixed-count ``lax.scan`` over the optax updates
  of all K warps at once (any ``optax.GradientTransformation``; L-BFGS's line
  search receives the objective), the bandwidth annealed geometrically inside
  the scan; initialised from K independent bidirectional TPS-RPM
  registrations (batched).  The objective is non-convex in the
  correspondences: a demo whose independent registration lands on the wrong
  object stays there.
* ``"gradient_affine"``: the same scan from TPS-RPM's affine start (median
  alignment, no independent registrations), so that with a coarse
  ``bandwidth_init`` the variance term acts from the first, smooth step.
* ``"joint_rpm"``: TPS-RPM's deterministic annealing applied to (3.3) itself,
  with the registration term ``d`` of TPS-RPM (seed 001: "minimizing pairwise
  registration costs from 2.3.1").  Each iteration runs the bidirectional
  soft-assignment E-step of every demo and then the M-step for the fixed
  correspondences, which is a quadratic in ``(f^1 .. f^K)`` and solved exactly
  and jointly (:func:`joint_fit`: ``tr Cov = min_c (1/K) sum_k |f^k - c|^2``,
  each warp affine in ``c``, one ``(T, T)`` system for ``c``).  The variance
  term is active from the first, coarsest temperature.  The forward warps get
  the aligned trajectory points as extra centres (the objective evaluates
  them there); the backward warps are TPS-RPM-bij's.  Without the variance
  term it is exactly K independent :func:`~tpsn_jax.tps_rpm_bij`.
* ``"consensus"``: the K independent registrations, then every demo refit
  (with its last correspondences) onto the medoid of the warped trajectories
  (:func:`consensus_trajectory`), then ``em_steps`` joint EM iterations over
  the second half of TPS-RPM's temperature and bend schedule.

``mode="ablated"`` drops the variance term; ``mode="single_demo"`` transfers
only the demo with the lowest independent TPS-RPM cost.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tpsn_jax._src import anneal, annealing, dtw, kernels, tps, validate
from tpsn_jax._src.linalg import homogeneous, loglinspace, lu_solve_square, mm

MODES = ("trajectory_aware", "ablated", "single_demo")
SOLVERS = ("gradient", "gradient_affine", "joint_rpm", "consensus")


class MultiDemoTrace(NamedTuple):
    """One row per optimiser step (the objective at the step's starting point).

    Attributes:
      bandwidth: ``(s,)`` mixture bandwidth ``s`` of the step.
      registration: ``(s,)`` sum over demos of ``rho * d_L2``.
      bending: ``(s,)`` sum over demos of ``lambda tr(W^T K W)``.
      variance: ``(s,)`` ``eta * sum_t w_t tr Cov``.
      total: ``(s,)`` the objective.
    """

    bandwidth: jax.Array
    registration: jax.Array
    bending: jax.Array
    variance: jax.Array
    total: jax.Array


class MultiDemoResult(NamedTuple):
    """Result of :func:`trajectory_aware_registration`.

    Attributes:
      warps: the K :class:`~tpsn_jax.ThinPlateSpline` (leading axis K); centres
        ``(K, n, d)`` (the demo clouds), or ``(K, n + T, d)`` (clouds, then the
        aligned trajectories) for the joint EM solvers.
      warped_trajectories: ``(K, T, d)`` ``f^k(q^k_t)`` on the common timeline.
      mean_trajectory: ``(T, d)`` eq. (3.5) (or the single demo's, in that mode).
      weights: ``(T,)`` the variance weights ``w_t`` (eq. 3.4).
      aligned_trajectories: ``(K, T, d)`` demo trajectories after DTW to demo 1.
      init_cost: ``(K,)`` TPS-RPM cost of each demo's independent registration;
        for ``solver="joint_rpm"`` (which runs none) the same cost terms of
        each demo's final registration.
      chosen: index of the demo used by ``single_demo`` (lowest init cost).
      trace: :class:`MultiDemoTrace` (zeros of length ``n_steps`` for
        ``single_demo``, which runs no optimisation; one row per EM iteration
        for the joint EM solvers, whose ``registration`` is TPS-RPM's forward
        data term and ``bandwidth`` the square root of the temperature).
    """

    warps: tps.ThinPlateSpline
    warped_trajectories: jax.Array
    mean_trajectory: jax.Array
    weights: jax.Array
    aligned_trajectories: jax.Array
    init_cost: jax.Array
    chosen: jax.Array
    trace: MultiDemoTrace


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MultiDemoParams:
    """Continuous hyper-parameters (arrays: sweep them with vmap)."""

    reg_coef: jax.Array
    bend_coef: jax.Array
    var_coef: jax.Array
    bandwidth_init: jax.Array
    bandwidth_final: jax.Array
    weight_sigma: jax.Array


def gmm_l2(a_nd, a_mask, b_md, b_mask, bandwidth):
    """Scaled L2 distance between the Gaussian mixtures of two masked clouds (in [0, 2])."""
    dt = a_nd.dtype
    inv = 1.0 / (4.0 * bandwidth * bandwidth)

    def mean_kernel(p, pm, q, qm):
        g = jnp.exp(-kernels.pairwise_sqdist(p, q) * inv)
        w = (pm[:, None] & qm[None, :]).astype(dt)
        return jnp.sum(g * w) / jnp.maximum(jnp.sum(w), 1.0)

    return (mean_kernel(a_nd, a_mask, a_nd, a_mask) - 2.0 * mean_kernel(a_nd, a_mask, b_md, b_mask)
            + mean_kernel(b_md, b_mask, b_md, b_mask))


def soft_chamfer(a_nd, a_mask, b_md, b_mask, bandwidth):
    """Symmetric soft-assignment energy: mean over each cloud of the softmin squared distance
    to the other, at temperature ``2 s^2`` (length^2)."""
    from tpsn_jax._src.linalg import softmin

    d2 = kernels.pairwise_sqdist(a_nd, b_md)
    d2 = jnp.where(a_mask[:, None] & b_mask[None, :], d2, jnp.full_like(d2, jnp.inf))
    temp = 2.0 * bandwidth * bandwidth
    fwd = softmin(d2, temp, axis=1)
    bwd = softmin(d2, temp, axis=0)
    fwd = jnp.where(a_mask, fwd, jnp.zeros_like(fwd))
    bwd = jnp.where(b_mask, bwd, jnp.zeros_like(bwd))
    dt = a_nd.dtype
    return (jnp.sum(fwd) / jnp.maximum(jnp.sum(a_mask.astype(dt)), 1.0)
            + jnp.sum(bwd) / jnp.maximum(jnp.sum(b_mask.astype(dt)), 1.0))


def variance_weights(traj_ktd, clouds_knd, cloud_masks_kn, step_mask_t, sigma):
    """Eq. (3.4): ``w_t = (1/K) sum_k exp(-d_kt^2 / sigma^2)``, 0 on invalid steps: ``(T,)``."""
    def min_d2(traj, cloud, mask):
        d2 = kernels.pairwise_sqdist(traj, cloud)
        return jnp.min(jnp.where(mask[None, :], d2, jnp.full_like(d2, jnp.inf)), axis=1)

    d2_kt = jax.vmap(min_d2)(traj_ktd, clouds_knd, cloud_masks_kn)
    w_t = jnp.mean(jnp.exp(-d2_kt / (sigma * sigma)), axis=0)
    return jnp.where(step_mask_t, w_t, jnp.zeros_like(w_t))


def _projector(x_nd, mask_n):
    """``m * (I - P (P^T P)^{-1} P^T)`` on kernel weights, in centred coordinates: ``(n, n)``."""
    centre, scale, degenerate = tps.centre_and_scale(x_nd, mask_n)
    _, p_nD = tps.point_affine_rows(x_nd, mask_n, centre, scale, degenerate)
    gram = mm(p_nD.T, p_nD)
    reg = gram + jnp.asarray(100.0 * jnp.finfo(x_nd.dtype).eps, x_nd.dtype) * jnp.eye(
        gram.shape[0], dtype=x_nd.dtype)
    proj = jnp.eye(x_nd.shape[0], dtype=x_nd.dtype) - mm(p_nD, jnp.linalg.solve(reg, p_nD.T))
    return proj * mask_n.astype(x_nd.dtype)[:, None]


def align_to_first(traj_ktd, lengths_k):
    """DTW-aligns every trajectory to the first (positions, Euclidean cost).

    Returns:
      ``(aligned_ktd, step_mask_t)``: trajectories resampled on demo 1's
      timeline and the mask of its valid steps.
    """
    t_len = traj_ktd.shape[1]

    def one(traj, length):
        cost = dtw.trajectory_cost_matrix({"position": traj_ktd[0]}, {"position": traj})
        res = dtw.dtw(cost, len_a=lengths_k[0], len_b=length)
        return traj[dtw.alignment_index(res, t_len)]

    aligned = jax.vmap(one)(traj_ktd, lengths_k)
    return aligned, jnp.arange(t_len) < lengths_k[0]


def make_objective(clouds_knd, cloud_masks_kn, aligned_ktd, w_t, test_md, test_mask_m,
                   params: MultiDemoParams, mode: str, registration: str):
    """The terms of objective (3.3) as a function of the K warps' parameters.

    Returns:
      ``(terms, weights_of)``: ``terms((g_knd, aff_kDd), bandwidth)`` gives
      ``(registration, bending, variance, warped_trajectories_ktd)``, and
      ``weights_of(g_knd)`` the projected kernel weights.
    """
    dt = clouds_knd.dtype
    proj_knn = jax.vmap(_projector)(clouds_knd, cloud_masks_kn)
    k_knn = jax.vmap(lambda x, m: jnp.where(m[:, None] & m[None, :], kernels.kernel_matrix(x, x),
                                            0.0))(clouds_knd, cloud_masks_kn)
    hom_knD = jax.vmap(homogeneous)(clouds_knd)
    k_ktn = jax.vmap(lambda q, x: kernels.kernel_matrix(q, x))(aligned_ktd, clouds_knd)
    hom_ktD = jax.vmap(homogeneous)(aligned_ktd)
    use_var = mode == "trajectory_aware"
    hp = jax.lax.Precision.HIGHEST

    def weights_of(g_knd):
        return jnp.einsum("kij,kjd->kid", proj_knn, g_knd, precision=hp)

    def terms(theta, bandwidth):
        g, aff = theta
        w = weights_of(g)
        warped_cloud = (jnp.einsum("kij,kjd->kid", k_knn, w, precision=hp)
                        + jnp.einsum("kiD,kDd->kid", hom_knD, aff, precision=hp))
        reg = jax.vmap(REGISTRATION_TERMS[registration], in_axes=(0, 0, None, None, None))(
            warped_cloud, cloud_masks_kn, test_md, test_mask_m, bandwidth)
        bend = jnp.einsum("kid,kij,kjd->k", w, k_knn, w, precision=hp)
        warped_traj = (jnp.einsum("ktn,knd->ktd", k_ktn, w, precision=hp)
                       + jnp.einsum("ktD,kDd->ktd", hom_ktD, aff, precision=hp))
        dev = warped_traj - jnp.mean(warped_traj, axis=0, keepdims=True)
        var_t = jnp.sum(jnp.mean(dev * dev, axis=0), axis=-1)
        reg_term = params.reg_coef * jnp.sum(reg)
        bend_term = params.bend_coef * jnp.sum(bend)
        var_term = params.var_coef * jnp.sum(w_t * var_t) if use_var else jnp.zeros((), dt)
        return reg_term, bend_term, var_term, warped_traj

    return terms, weights_of


class JointSystems(NamedTuple):
    """The centre-only parts of the joint EM solvers' fits (built once per call)."""

    centres_kNd: jax.Array  # demo cloud, then the aligned trajectory: (K, n + T, d)
    sys_f: tps.TPSSystem  # leading axis K
    sys_g: tps.TPSSystem  # of the test cloud (shared by the K backward fits)
    traj_weight_kt: jax.Array  # eta * w_t / K, 0 in the ablation


def joint_systems(clouds_knd, cloud_masks_kn, aligned_ktd, step_mask_t, w_t, test_md,
                  test_mask_m, rot_d, var_coef, use_var: bool) -> JointSystems:
    """Centres ``x^k`` and ``q^k_t`` of each forward warp (the objective evaluates the warps at
    both), their systems, and the trajectory rows' weights ``eta w_t / K``."""
    n_demo, t_len = aligned_ktd.shape[:2]
    dt = clouds_knd.dtype
    tw_t = var_coef * w_t / n_demo if use_var else jnp.zeros_like(w_t)
    eps = jnp.finfo(dt).eps
    tw_t = jnp.where(step_mask_t & (tw_t > eps * eps * jnp.max(tw_t)), tw_t, jnp.zeros_like(tw_t))
    # a trajectory step of zero weight is no centre: with the rotation term, a zero-weight
    # centre would change the fit (the affine part depends on the centres), and the ablation
    # is then exactly K independent bidirectional TPS-RPM registrations
    centres = jnp.concatenate([clouds_knd, aligned_ktd], axis=1)
    masks = jnp.concatenate([cloud_masks_kn, jnp.broadcast_to(tw_t > 0, (n_demo, t_len))], axis=1)
    sys_f = jax.vmap(tps.prepare_tps_system, in_axes=(0, 0, None))(centres, masks, rot_d)
    sys_g = tps.prepare_tps_system(test_md, test_mask_m, rot_d)
    return JointSystems(centres, sys_f, sys_g, jnp.broadcast_to(tw_t, (n_demo, t_len)))


def joint_fit(js: JointSystems, targ_knd, wt_kn, bend, reg_coef, consensus_td=None):
    r"""The M-step of objective (3.3) for fixed soft correspondences: exact and joint.

    With the correspondences fixed, the registration term of demo ``k`` is TPS-RPM's weighted
    residual :math:`
ho \sum_i \omega_{ki} |f^k(x_i) - \hat y_{ki}|^2` and
    :math:`\operatorname{tr}\operatorname{Cov}_k f^k(q_t) = \min_c rac1K \sum_k
    |f^k(q^k_t) - c_t|^2`, so (3.3) is a quadratic in ``(f^1 .. f^K, c)``.  For a given ``c``
    each ``f^k`` is one weighted TPS fit (trajectory rows with weight ``eta w_t / K`` and target
    ``c_t``), affine in ``c``: ``f^k(q^k) = b_k + M_k c``.  Stationarity in ``c`` is
    ``c = mean_k f^k(q^k)``, i.e. ``(I - mean_k M_k) c = mean_k b_k``, a ``(T, T)`` system.
    ``consensus_td`` given: ``c`` is held there instead.

    Returns:
      ``(w_kNd, aff_kDd, values_kNd, c_td)``; ``values`` are the warps at their centres
      (cloud rows, then trajectory rows).
    """
    n = targ_knd.shape[1]
    t_len = js.traj_weight_kt.shape[1]
    d = targ_knd.shape[2]
    dt = targ_knd.dtype
    big_n = n + t_len

    def per_demo(s, targ, wt, tw):
        wt_full = jnp.concatenate([reg_coef * wt, tw])
        lhs = tps._system_lhs(s, wt_full, bend)
        big_d = s.p_ND.shape[1]
        data = jnp.concatenate([reg_coef * wt[:, None] * targ, jnp.zeros((t_len, d), dt)])
        rhs0 = jnp.concatenate([data + mm(s.zr_ND, s.a0_Dd), -s.delta * s.a0_Dd])
        rhs1 = jnp.concatenate([jnp.zeros((n, t_len), dt), jnp.diag(tw),
                                jnp.zeros((big_d, t_len), dt)])
        sol = lu_solve_square(lhs, jnp.concatenate([rhs0, rhs1], axis=1))

        def traj_values(x):
            w, aff = tps._unscale(s, x, big_n)
            return mm(s.k_NN[n:], w) + mm(s.p_raw_ND[n:], aff)

        return sol[:, :d], sol[:, d:], traj_values(sol[:, :d]), traj_values(sol[:, d:])

    x0, x1, b_ktd, m_ktt = jax.vmap(per_demo)(js.sys_f, targ_knd, wt_kn, js.traj_weight_kt)
    if consensus_td is None:
        a_tt = jnp.eye(t_len, dtype=dt) - jnp.mean(m_ktt, axis=0)
        consensus_td = lu_solve_square(a_tt, jnp.mean(b_ktd, axis=0))
    sol = x0 + jnp.einsum("kNt,td->kNd", x1, consensus_td, precision=jax.lax.Precision.HIGHEST)
    w, aff = jax.vmap(tps._unscale, in_axes=(0, 0, None))(js.sys_f, sol, big_n)
    values = jax.vmap(tps.apply_functionals)(js.sys_f, w, aff)
    return w, aff, values, consensus_td


def _e_step(x_nd, x_mask_n, fx_nd, y_md, y_mask_m, gy_md, temp, rpm, sinkhorn_iters):
    """Bidirectional TPS-RPM E-step (as :func:`~tpsn_jax._src.anneal.tps_rpm_core`)."""
    dt = x_nd.dtype
    n_valid = jnp.sum(x_mask_n.astype(dt))
    m_valid = jnp.sum(y_mask_m.astype(dt))
    log_p_nm = annealing.point_log_affinity(fx_nd, y_md, temp, x_nd=x_nd, gy_md=gy_md,
                                            n_valid=n_valid, m_valid=m_valid)
    sk = annealing.soft_correspondence(log_p_nm, x_mask_n, y_mask_m, rpm.outlier_prior,
                                       rpm.outlier_frac, sinkhorn_iters)
    targ_nd, wt_n = anneal.forward_targets(sk.corr_nm, y_md, x_mask_n)
    targ_md, wt_m = anneal.forward_targets(sk.corr_nm.T, x_nd, y_mask_m)
    return targ_nd, wt_n, targ_md, wt_m


def joint_em(js: JointSystems, clouds_knd, cloud_masks_kn, test_md, test_mask_m, rpm,
             params: "MultiDemoParams", fx_knd, gy_kmd, bends_t, temps_t, *, sinkhorn_iters: int):
    """Deterministic annealing of objective (3.3): TPS-RPM's bidirectional E-step per demo, then
    the exact joint M-step (:func:`joint_fit`) with the variance term, at every temperature.

    ``fx_knd``/``gy_kmd``: the forward warps at the demo clouds and the backward warps at the
    test cloud to start from.

    Returns:
      ``((w_kNd, aff_kDd, fx_knd, gy_kmd, g_w_kmd, g_aff_kDd, cost_k), trace)``; ``cost_k`` is each
      demo's registration cost (forward and backward data, bend and rotation terms, the trace
      of TPS-RPM's ``total_cost``) after the last step.
    """
    n_demo, n, d = clouds_knd.shape
    dt = clouds_knd.dtype
    t_len = js.traj_weight_kt.shape[1]

    def step(carry, sched):
        fx, gy = carry[2], carry[3]
        bend, temp = sched
        targ, wt, targ_g, wt_g = jax.vmap(
            _e_step, in_axes=(0, 0, 0, None, None, 0, None, None, None))(
                clouds_knd, cloud_masks_kn, fx, test_md, test_mask_m, gy, temp, rpm,
                sinkhorn_iters)
        w, aff, values, _ = joint_fit(js, targ, wt, bend, params.reg_coef)
        fx = values[:, :n]
        warped_traj = values[:, n:]
        g_w, g_aff = jax.vmap(tps.solve_tps_system, in_axes=(None, 0, 0, None))(
            js.sys_g, targ_g, wt_g, bend)
        gy, cost_g = jax.vmap(tps.fit_values_and_terms, in_axes=(None, 0, 0, 0, 0, None, None))(
            js.sys_g, g_w, g_aff, targ_g, wt_g, bend, rpm.rot_d)
        res = fx - targ
        data_k = jnp.sum(wt[..., None] * res * res, axis=(1, 2))
        kw = jnp.einsum("kNM,kMd->kNd", js.sys_f.k_NN, w, precision=jax.lax.Precision.HIGHEST)
        bend_k = bend * jnp.sum(w * kw, axis=(1, 2))
        lin_dev = aff[:, 1:] - jnp.eye(d, dtype=dt)
        rot_k = jnp.sum(rpm.rot_d[None, :, None] * lin_dev * lin_dev, axis=(1, 2))
        cost_k = data_k + bend_k + rot_k + jnp.sum(cost_g, axis=-1)
        dev = warped_traj - jnp.mean(warped_traj, axis=0, keepdims=True)
        var = jnp.sum(js.traj_weight_kt * jnp.sum(dev * dev, axis=-1))
        reg_term = params.reg_coef * jnp.sum(data_k)
        bend_term = jnp.sum(bend_k)
        row = MultiDemoTrace(jnp.sqrt(temp), reg_term, bend_term, var, reg_term + bend_term + var)
        return (w, aff, fx, gy, g_w, g_aff, cost_k), row

    big_n = n + t_len
    init = (jnp.zeros((n_demo, big_n, d), dt), jnp.zeros((n_demo, d + 1, d), dt), fx_knd, gy_kmd,
            jnp.zeros((n_demo,) + test_md.shape, dt), jnp.zeros((n_demo, d + 1, d), dt),
            jnp.zeros((n_demo,), dt))
    return jax.lax.scan(step, init, (bends_t, temps_t))


def consensus_trajectory(warped_ktd, w_t):
    """The medoid of the warped trajectories under the weighted squared distance of (3.3).

    Returns:
      ``(c_td, h)``: demo ``h``'s warped trajectory, ``h`` minimising
      ``sum_k sum_t w_t |f^h(q^h_t) - f^k(q^k_t)|^2``.
    """
    diff = warped_ktd[:, None] - warped_ktd[None, :]
    score = jnp.sum(w_t * jnp.sum(diff * diff, axis=-1), axis=(1, 2))
    h = jnp.argmin(score)
    return warped_ktd[h], h


def multidemo_core(clouds_knd, cloud_masks_kn, traj_ktd, lengths_k, test_md, test_mask_m, rpm,
                   params: MultiDemoParams, optimizer, *, n_steps: int, n_iter: int, mode: str,
                   registration: str = "soft_chamfer", solver: str = "gradient",
                   em_steps: int = 10, sinkhorn_iters: int = 10):
    """Traceable trajectory-aware registration; arguments already validated."""
    n_demo, n, d = clouds_knd.shape
    dt = clouds_knd.dtype
    aligned, step_mask = align_to_first(traj_ktd, lengths_k)
    w_t = variance_weights(aligned, clouds_knd, cloud_masks_kn, step_mask, params.weight_sigma)
    use_var = mode == "trajectory_aware"
    if mode == "single_demo" or solver != "joint_rpm":
        def init_one(x, xm):
            res = anneal.tps_rpm_core(x, test_md, xm, test_mask_m, rpm, None, n_iter=n_iter,
                                      em_iter=1, sinkhorn_iters=sinkhorn_iters,
                                      bidirectional=True)
            return res.f, res.g, res.corr, res.total_cost

        f0, g0, corr0, init_cost = jax.vmap(init_one)(clouds_knd, cloud_masks_kn)
    if mode == "single_demo" or solver in ("gradient", "gradient_affine"):
        return _gradient_solve(clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m,
                               params, optimizer, f0, init_cost, n_steps=n_steps, mode=mode,
                               registration=registration, solver=solver)
    js = joint_systems(clouds_knd, cloud_masks_kn, aligned, step_mask, w_t, test_md, test_mask_m,
                       rpm.rot_d, params.var_coef, use_var)
    if solver == "joint_rpm":
        def affine_start(x, xm):
            scale_d, trans_d = anneal.median_scale_init(x, test_md, xm, test_mask_m)
            return x * scale_d + trans_d, (test_md - trans_d) / scale_d

        fx0, gy0 = jax.vmap(affine_start)(clouds_knd, cloud_masks_kn)
        bends = loglinspace(rpm.bend_init, rpm.bend_final, n_iter)
        temps = loglinspace(rpm.temp_init, rpm.temp_final, n_iter)
    else:  # consensus
        targ, wt = jax.vmap(anneal.forward_targets, in_axes=(0, None, 0))(corr0, test_md,
                                                                          cloud_masks_kn)
        warped0 = jax.vmap(lambda f, q: f(q))(f0, aligned)
        c0, _ = consensus_trajectory(warped0, w_t)
        _, _, values0, _ = joint_fit(js, targ, wt, rpm.bend_final, params.reg_coef,
                                     consensus_td=c0)
        fx0 = values0[:, :n]
        gy0 = jax.vmap(lambda g: g(test_md))(g0)
        # the second half of TPS-RPM's schedule (geometric mid-point to the final values)
        bends = loglinspace(jnp.sqrt(rpm.bend_init * rpm.bend_final), rpm.bend_final, em_steps)
        temps = loglinspace(jnp.sqrt(rpm.temp_init * rpm.temp_final), rpm.temp_final, em_steps)
    (w, aff, _, _, _, _, cost_k), trace = joint_em(
        js, clouds_knd, cloud_masks_kn, test_md, test_mask_m, rpm, params, fx0, gy0, bends, temps,
        sinkhorn_iters=sinkhorn_iters)
    if solver == "joint_rpm":
        init_cost = cost_k
    warps = tps.ThinPlateSpline(js.centres_kNd, w, aff)
    warped_traj = jax.vmap(lambda f, q: f(q))(warps, aligned)
    chosen = jnp.argmin(init_cost)
    return MultiDemoResult(warps, warped_traj, jnp.mean(warped_traj, axis=0), w_t, aligned,
                           init_cost, chosen, trace)


def _gradient_solve(clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m, params,
                    optimizer, f0, init_cost, *, n_steps, mode, registration, solver):
    """The optax solvers (and ``single_demo``), on the cloud-centred parametrisation."""
    n_demo, n, d = clouds_knd.shape
    dt = clouds_knd.dtype
    chosen = jnp.argmin(init_cost)
    terms, weights_of = make_objective(clouds_knd, cloud_masks_kn, aligned, w_t, test_md,
                                       test_mask_m, params, mode, registration)
    bandwidths = loglinspace(params.bandwidth_init, params.bandwidth_final, n_steps)

    def loss(theta, bandwidth):
        reg_term, bend_term, var_term, _ = terms(theta, bandwidth)
        return reg_term + bend_term + var_term

    if solver == "gradient_affine" and mode != "single_demo":
        def affine_start(x, xm):
            scale_d, trans_d = anneal.median_scale_init(x, test_md, xm, test_mask_m)
            return jnp.concatenate([trans_d[None, :], jnp.diag(scale_d)], axis=0)

        theta0 = (jnp.zeros_like(clouds_knd), jax.vmap(affine_start)(clouds_knd, cloud_masks_kn))
    else:
        theta0 = (f0.w_nd, f0.aff_Dd)
    if mode == "single_demo":
        theta = theta0
        trace = MultiDemoTrace(*(jnp.zeros((n_steps,), dt) for _ in range(5)))
    else:
        tx = optax.with_extra_args_support(optimizer)
        state0 = tx.init(theta0)

        def with_terms(th, bandwidth):
            reg_term, bend_term, var_term, _ = terms(th, bandwidth)
            return reg_term + bend_term + var_term, (reg_term, bend_term, var_term)

        def step(carry, bandwidth):
            theta, state = carry
            (value, parts), grad = jax.value_and_grad(with_terms, has_aux=True)(theta, bandwidth)
            updates, state = tx.update(grad, state, theta, value=value, grad=grad,
                                       value_fn=lambda th: loss(th, bandwidth))
            theta = optax.apply_updates(theta, updates)
            return (theta, state), MultiDemoTrace(bandwidth, *parts, value)

        (theta, _), trace = jax.lax.scan(step, (theta0, state0), bandwidths)
    g, aff = theta
    w = weights_of(g)
    warps = tps.ThinPlateSpline(clouds_knd, w, aff)
    _, _, _, warped_traj = terms((g, aff), bandwidths[-1])
    if mode == "single_demo":
        mean = warped_traj[chosen]
    else:
        mean = jnp.mean(warped_traj, axis=0)
    return MultiDemoResult(warps, warped_traj, mean, w_t, aligned, init_cost, chosen, trace)


REGISTRATION_TERMS = {"gmm_l2": gmm_l2, "soft_chamfer": soft_chamfer}
_DEFAULT_OPTIMIZER = optax.adam(3e-3)

_multidemo_jit = jax.jit(multidemo_core, static_argnames=("optimizer", "n_steps", "n_iter", "mode",
                                                         "registration", "solver", "em_steps"))


def trajectory_aware_registration(demo_clouds, demo_trajectories, test_cloud, *,
                                  demo_cloud_masks=None, demo_lengths=None, test_mask=None,
                                  mode="trajectory_aware", optimizer=None, n_steps=200,
                                  reg_coef=1.0, bend_coef=1e-4, var_coef=0.3,
                                  bandwidth_init=0.05, bandwidth_final=0.01, weight_sigma=0.1,
                                  init_n_iter=20, init_bend=(0.1, 1e-4), init_temp=(0.01, 1e-4),
                                  init_rot_coef=None,
                                  registration="soft_chamfer", solver="gradient",
                                  em_steps=10) -> MultiDemoResult:
    r"""Jointly registers K demonstrations to a test scene so their warped trajectories agree.

    See the module docstring for the objective, parametrisation and solver.

    Args:
      demo_clouds: ``(K, n, d)`` demonstration clouds (padded; ``demo_cloud_masks``).
      demo_trajectories: ``(K, T, d)`` gripper positions in each demo's scene
        (padded in time; ``demo_lengths``); they are DTW-aligned to demo 1.
      test_cloud: ``(m, d)`` test cloud.
      demo_cloud_masks: ``(K, n)`` bool.
      demo_lengths: ``(K,)`` valid trajectory lengths (default ``T``).
      test_mask: ``(m,)`` bool.
      mode: ``"trajectory_aware"``, ``"ablated"`` (no variance term) or
        ``"single_demo"`` (the demo with the lowest TPS-RPM cost, alone).
      optimizer: an ``optax.GradientTransformation`` (default
        ``optax.adam(3e-3)``).  It is a static argument: build it once and
        reuse the same object, or every call recompiles.
      n_steps: optimiser steps (static).
      reg_coef: ``rho``, weight of the registration term.
      bend_coef: ``lambda``.
      var_coef: ``eta`` (with ``"soft_chamfer"`` both terms are squared
        lengths and ``eta`` is unitless; a 1 cm spread at a weight-1 step
        costs ``eta * 1e-4`` m^2).
      bandwidth_init, bandwidth_final: mixture bandwidth ``s`` (length),
        log-spaced over the steps.
      weight_sigma: ``sigma`` of eq. (3.4) (length).
      init_n_iter, init_bend, init_temp, init_rot_coef: the TPS-RPM schedule
        (iterations, bend and temperature schedules, rotation coefficients; see
        :func:`~tpsn_jax.tps_rpm_bij`) of the independent registrations and,
        with ``solver="joint_rpm"``, of the joint annealing itself.
      registration: ``"soft_chamfer"`` (default) or ``"gmm_l2"`` (see the
        module docstring); the registration term of the optax solvers.
      solver: how (3.3) is solved (static; see the module docstring):
        ``"gradient"`` (default, optax from the K independent registrations),
        ``"gradient_affine"`` (optax from TPS-RPM's affine start, for a coarse
        ``bandwidth_init``), ``"joint_rpm"`` (deterministic annealing with the
        exact joint M-step, from the affine start, ``init_n_iter`` iterations)
        or ``"consensus"`` (every demo refit onto the medoid of the
        independently warped trajectories, then ``em_steps`` joint EM steps at
        the final temperature).  The joint solvers use TPS-RPM's energy and
        bend schedule, not ``registration``, ``bend_coef``, the bandwidths or
        ``optimizer``; their warps have the demo cloud *and* the aligned
        trajectory as centres (``(K, n + T, d)``).
      em_steps: joint EM steps of ``solver="consensus"`` (static).

    Returns:
      :class:`MultiDemoResult`.
    """
    validate.choice(mode, MODES, "mode")
    validate.choice(solver, SOLVERS, "solver")
    validate.choice(registration, tuple(REGISTRATION_TERMS), "registration")
    if optimizer is not None and not (callable(getattr(optimizer, "init", None))
                                      and callable(getattr(optimizer, "update", None))):
        raise TypeError(f"optimizer must be an optax.GradientTransformation (with init and "
                        f"update), got {type(optimizer).__name__}")
    init_bend = validate.pair(init_bend, "init_bend")
    init_temp = validate.pair(init_temp, "init_temp")
    clouds = validate._as_array(demo_clouds, "demo_clouds")
    if clouds.ndim != 3 or clouds.shape[-1] not in (2, 3) or clouds.shape[0] < 1 \
            or clouds.shape[1] < 1:
        raise ValueError(f"demo_clouds must be (K, n, d) with d in (2, 3), got {tuple(clouds.shape)}")
    n_demo, n, d = clouds.shape
    x0, y_md, _, test_mask_m, rpm, counts = anneal.validate_rpm_args(
        clouds[0], test_cloud, None, test_mask, init_n_iter, 1, init_bend[0], init_bend[1],
        init_temp[0], init_temp[1], init_rot_coef, 0.1, 1e-2, 10)
    dt = x0.dtype
    validate._check_finite(clouds, "demo_clouds", dt)
    clouds = jnp.asarray(clouds, dt)
    traj = validate.array(demo_trajectories, "demo_trajectories", ndim=3, dtype=dt)
    if traj.shape[0] != n_demo or traj.shape[2] != d or traj.shape[1] < 1:
        raise ValueError(f"demo_trajectories must be ({n_demo}, T, {d}) with T >= 1, got "
                         f"{tuple(traj.shape)}")
    t_len = traj.shape[1]
    masks = validate.bool_masks(demo_cloud_masks, (n_demo, n), "demo_cloud_masks")
    lengths = validate.lengths(demo_lengths, n_demo, t_len, "demo_lengths")
    n_steps = validate.count(n_steps, "n_steps")
    em_steps = validate.count(em_steps, "em_steps")
    params = MultiDemoParams(
        validate.scalar(reg_coef, "reg_coef", dt, allow_zero=True),
        validate.positive_scalar(bend_coef, "bend_coef", dt),
        validate.scalar(var_coef, "var_coef", dt, allow_zero=True),
        *validate.schedule(bandwidth_init, bandwidth_final, "bandwidth", dt),
        validate.positive_scalar(weight_sigma, "weight_sigma", dt))
    optimizer = _DEFAULT_OPTIMIZER if optimizer is None else optimizer
    return _multidemo_jit(clouds, masks, traj, lengths, y_md, test_mask_m, rpm, params, optimizer,
                          n_steps=n_steps, n_iter=counts["n_iter"], mode=mode,
                          registration=registration, solver=solver, em_steps=em_steps)
