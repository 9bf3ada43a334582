r"""Trajectory-aware registration of several demonstrations.

"Learning Manipulation of Deformable Objects from Multiple Demonstrations" (H. Lu), §3.3.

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

* ``"multistart"`` (default): (3.3), with TPS-RPM's rotation term in each registration cost,
  evaluated at ``2 + K`` starts in one batched call -- the K independent bidirectional TPS-RPM
  registrations, TPS-RPM's affine start, and for every demo ``h`` a consensus start (each demo
  refit with its own last correspondences and its trajectory held at demo ``h``'s warped
  trajectory, :func:`consensus_refit`) -- then every start descended by majorise-minimise
  iterations (:func:`mm_descent`: the soft-chamfer term replaced by its tangent, a weighted
  least-squares majoriser, and the resulting quadratic in the K warps minimised exactly and
  jointly; a step is kept only if (3.3) does not increase), and the lowest objective among
  starts and descents returned: ``J(result) <= min_s J(start_s)`` by construction.  The
  result records every start's objective and every descent's (``start_objectives``,
  ``descent_objectives``) and the trace of the best start's descent.  Without the variance
  term (``mode="ablated"``) every demo is its own problem and picks its own best candidate.
* ``"gradient"``: one fixed-count ``lax.scan`` over the optax updates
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
  with the registration term ``d`` of TPS-RPM (the document: "minimizing pairwise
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
SOLVERS = ("multistart", "gradient", "gradient_affine", "joint_rpm", "consensus")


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
        data term and ``bandwidth`` the square root of the temperature; for
        ``solver="multistart"`` the descent from the best start).
      objective: objective (3.3) of the returned warps with the registration
        term at ``bandwidth_final`` (without the variance term in the
        ablation; for ``single_demo`` that of the K independent
        registrations), scalar.
      start_objectives: ``(S,)`` the same objective at every start the solver
        evaluated (:func:`start_labels` names the S starts of
        ``"multistart"``; the other solvers have one start: the independent
        registrations for ``"gradient"``, ``"consensus"`` and
        ``single_demo``, the affine start for ``"gradient_affine"`` and
        ``"joint_rpm"``); ``objective <= min(start_objectives)`` holds for
        ``"multistart"`` by construction.
      descent_starts: ``(M,)`` indices into ``start_objectives`` of the starts
        that were descended (``(M, K)`` in the ablation, where every demo
        descends its own best starts).
      descent_objectives: ``(M,)`` the objective at the end of each descent.
    """

    warps: tps.ThinPlateSpline
    warped_trajectories: jax.Array
    mean_trajectory: jax.Array
    weights: jax.Array
    aligned_trajectories: jax.Array
    init_cost: jax.Array
    chosen: jax.Array
    trace: MultiDemoTrace
    objective: jax.Array
    start_objectives: jax.Array
    descent_starts: jax.Array
    descent_objectives: jax.Array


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


def _rotation_term(aff_kDd, rot_d):
    """TPS-RPM's rotation term of each warp, ``sum_a r_a sum_g (B_ga - delta_ga)^2``: ``(K,)``."""
    lin_dev = aff_kDd[:, 1:] - jnp.eye(aff_kDd.shape[-1], dtype=aff_kDd.dtype)
    return jnp.sum(rot_d[None, :, None] * lin_dev * lin_dev, axis=(1, 2))


def make_objective(clouds_knd, cloud_masks_kn, aligned_ktd, w_t, test_md, test_mask_m,
                   params: MultiDemoParams, mode: str, registration: str,
                   per_demo: bool = False, rot_d=None):
    """The terms of objective (3.3) as a function of the K warps' parameters.

    Returns:
      ``(terms, weights_of)``: ``terms((g_knd, aff_kDd), bandwidth)`` gives
      ``(registration, bending, variance, warped_trajectories_ktd)`` (``per_demo``: the
      registration and bending terms of each demo, ``(K,)`` each, instead of their sums), and
      ``weights_of(g_knd)`` the projected kernel weights.  ``rot_d`` given: the bending term
      also holds TPS-RPM's rotation term ``sum_a r_a sum_g (B_ga - delta_ga)^2`` of each warp
      (part of the pairwise registration cost of TPS-RPM that (3.3) sums).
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
        if rot_d is not None:
            bend = bend + _rotation_term(aff, rot_d) / params.bend_coef
        warped_traj = (jnp.einsum("ktn,knd->ktd", k_ktn, w, precision=hp)
                       + jnp.einsum("ktD,kDd->ktd", hom_ktD, aff, precision=hp))
        dev = warped_traj - jnp.mean(warped_traj, axis=0, keepdims=True)
        var_t = jnp.sum(jnp.mean(dev * dev, axis=0), axis=-1)
        reg_term = params.reg_coef * (reg if per_demo else jnp.sum(reg))
        bend_term = params.bend_coef * (bend if per_demo else jnp.sum(bend))
        var_term = params.var_coef * jnp.sum(w_t * var_t) if use_var else jnp.zeros((), dt)
        return reg_term, bend_term, var_term, warped_traj

    return terms, weights_of


class JointSystems(NamedTuple):
    """The centre-only parts of the joint EM solvers' fits (built once per call)."""

    centres_kNd: jax.Array  # demo cloud, then the aligned trajectory: (K, n + T, d)
    sys_f: tps.TPSSystem  # leading axis K
    sys_g: tps.TPSSystem  # of the test cloud (shared by the K backward fits)
    traj_weight_kt: jax.Array  # eta * w_t / K, 0 in the ablation
    masks_kN: jax.Array  # valid centres: the cloud mask, then the steps of positive weight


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
    return JointSystems(centres, sys_f, sys_g, jnp.broadcast_to(tw_t, (n_demo, t_len)), masks)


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
                   registration: str = "soft_chamfer", solver: str = "multistart",
                   em_steps: int = 10, sinkhorn_iters: int = 10, n_descents=None):
    """Traceable trajectory-aware registration; arguments already validated."""
    n_demo, n, d = clouds_knd.shape
    dt = clouds_knd.dtype
    t_len = traj_ktd.shape[1]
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
    if solver == "multistart" and mode != "single_demo":
        return _multistart_solve(clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m,
                                 params, f0, corr0, init_cost, rpm.rot_d, n_steps=n_steps,
                                 mode=mode, registration=registration, n_descents=n_descents)
    js = joint_systems(clouds_knd, cloud_masks_kn, aligned, step_mask, w_t, test_md, test_mask_m,
                       rpm.rot_d, params.var_coef, use_var)
    pad_t = jnp.zeros((n_demo, t_len, d), dt)

    def affine_part(x, xm):
        scale_d, trans_d = anneal.median_scale_init(x, test_md, xm, test_mask_m)
        return jnp.concatenate([trans_d[None, :], jnp.diag(scale_d)], axis=0)

    if mode == "single_demo" or solver in ("gradient", "gradient_affine"):
        res = _gradient_solve(clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m,
                              params, optimizer, f0, init_cost, n_steps=n_steps, mode=mode,
                              registration=registration, solver=solver)
        w_res = jnp.concatenate([res.warps.w_nd, pad_t], axis=1)
        if solver == "gradient_affine" and mode != "single_demo":
            start = (jnp.zeros_like(w_res), jax.vmap(affine_part)(clouds_knd, cloud_masks_kn))
        else:
            start = (jnp.concatenate([f0.w_nd, pad_t], axis=1), f0.aff_Dd)
        if mode == "single_demo":  # (no optimisation: the result's warps are the start's)
            w_res = start[0]
        return _with_objectives(res, js, n, cloud_masks_kn, w_t, test_md, test_mask_m, params,
                                use_var, registration, start, (w_res, res.warps.aff_Dd),
                                rpm.rot_d)
    if solver == "joint_rpm":
        aff0 = jax.vmap(affine_part)(clouds_knd, cloud_masks_kn)
        fx0 = jax.vmap(lambda x, a: homogeneous(x) @ a)(clouds_knd, aff0)
        gy0 = jax.vmap(lambda a: (test_md - a[0]) / jnp.diag(a[1:]))(aff0)
        start = (jnp.zeros((n_demo, n + t_len, d), dt), aff0)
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
        start = (jnp.concatenate([f0.w_nd, pad_t], axis=1), f0.aff_Dd)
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
    zero = jnp.zeros((), dt)
    res = MultiDemoResult(warps, warped_traj, jnp.mean(warped_traj, axis=0), w_t, aligned,
                          init_cost, chosen, trace, zero, zero[None], jnp.zeros((1,), jnp.int32),
                          zero[None])
    return _with_objectives(res, js, n, cloud_masks_kn, w_t, test_md, test_mask_m, params,
                            use_var, registration, start, (w, aff), rpm.rot_d)


def _with_objectives(res, js, n, cloud_masks_kn, w_t, test_md, test_mask_m, params, use_var,
                     registration, start, final, rot_d):
    """Fills the objective fields of a one-start solver's result (``start``/``final``: kernel
    weights on the centres of ``js`` and affine parts)."""
    terms, _ = make_centre_objective(js, n, cloud_masks_kn, w_t, test_md, test_mask_m, params,
                                     use_var, registration, rot_d)
    j_of = lambda theta: sum(terms(theta, params.bandwidth_final)[:3])
    j_final = j_of(final)
    return res._replace(objective=j_final, start_objectives=j_of(start)[None],
                        descent_starts=jnp.zeros((1,), jnp.int32),
                        descent_objectives=j_final[None])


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
    zero = jnp.zeros((), dt)
    return MultiDemoResult(warps, warped_traj, mean, w_t, aligned, init_cost, chosen, trace, zero,
                           zero[None], jnp.zeros((1,), jnp.int32), zero[None])


def make_centre_objective(js: JointSystems, n_cloud: int, cloud_masks_kn, w_t, test_md,
                          test_mask_m, params: MultiDemoParams, use_var: bool, registration: str,
                          rot_d=None):
    """Objective (3.3) for warps whose centres are the demo cloud *and* its aligned trajectory.

    ``js`` (:func:`joint_systems`) gives the centres ``(K, N, d)`` (cloud rows first, then the
    ``T`` trajectory rows) and their mask.  By the representer theorem the minimiser of (3.3)
    over all thin plate splines is of this form: the objective evaluates each warp only at its
    cloud and at its trajectory.  The parameters are ``theta = (g_kNd, aff_kDd)`` with kernel
    weights ``w = Proj g`` (:func:`_projector` over the valid centres).

    Returns:
      ``(terms, weights_of)``: ``terms(theta, bandwidth)`` gives ``(registration, bending,
      variance, warped_trajectories_ktd)``; ``weights_of(g_kNd)`` the projected weights.
    """
    dt = js.centres_kNd.dtype
    hp = jax.lax.Precision.HIGHEST
    proj_kNN = jax.vmap(_projector)(js.centres_kNd, js.masks_kN)
    # evaluation rows at every centre (a masked trajectory step is still evaluated); columns of
    # masked centres carry no weight
    k_kNN = jax.vmap(lambda c, m: jnp.where(m[None, :], kernels.kernel_matrix(c, c), 0.0))(
        js.centres_kNd, js.masks_kN)
    hom_kND = jax.vmap(homogeneous)(js.centres_kNd)

    def weights_of(g_kNd):
        return jnp.einsum("kij,kjd->kid", proj_kNN, g_kNd, precision=hp)

    def terms(theta, bandwidth):
        g, aff = theta
        w = weights_of(g)
        values = (jnp.einsum("kij,kjd->kid", k_kNN, w, precision=hp)
                  + jnp.einsum("kiD,kDd->kid", hom_kND, aff, precision=hp))
        warped_cloud, warped_traj = values[:, :n_cloud], values[:, n_cloud:]
        reg = jax.vmap(REGISTRATION_TERMS[registration], in_axes=(0, 0, None, None, None))(
            warped_cloud, cloud_masks_kn, test_md, test_mask_m, bandwidth)
        bend = jnp.einsum("kid,kij,kjd->k", w, k_kNN, w, precision=hp)
        if rot_d is not None:  # (as in make_objective)
            bend = bend + _rotation_term(aff, rot_d) / params.bend_coef
        dev = warped_traj - jnp.mean(warped_traj, axis=0, keepdims=True)
        var_t = jnp.sum(jnp.mean(dev * dev, axis=0), axis=-1)
        reg_term = params.reg_coef * jnp.sum(reg)
        bend_term = params.bend_coef * jnp.sum(bend)
        var_term = params.var_coef * jnp.sum(w_t * var_t) if use_var else jnp.zeros((), dt)
        return reg_term, bend_term, var_term, warped_traj

    return terms, weights_of


def trajectory_fit(x_nd, mask_n, q_td, targ_nd, wt_n, traj_wt_t, bend, rot_d=None):
    r"""A cloud-centred TPS fit with extra trajectory rows, as an affine function of their targets.

    The thin plate spline with centres on the cloud ``x`` minimising

    .. math:: \sum_i \omega_i |f(x_i) - \hat y_i|^2 + \sum_t \tau_t |f(q_t) - c_t|^2
              + \lambda \operatorname{tr}(W^T K W) + \sum_a r_a \sum_g (B_{ga} - \delta_{ga})^2

    is affine in the trajectory targets ``c``: this returns that affine map.  The trajectory
    points are evaluation points, not centres (the parametrisation of the optax solvers).
    Solved through the normal equations in centred coordinates, the side conditions as
    constraints (one ``(n + 2D)`` factorisation); a ridge at float rounding on the affine block
    maps an axis along which neither the cloud nor the trajectory extends by the identity.

    Args:
      x_nd, mask_n: the cloud (centres) and its mask.
      q_td: the trajectory points.
      targ_nd, wt_n: targets and weights ``omega`` of the cloud rows.
      traj_wt_t: ``tau``, weights of the trajectory rows (0 on invalid steps).
      bend: ``lambda``.
      rot_d: ``r``, TPS-RPM's rotation coefficients (default 0).

    Returns:
      ``(w0_nd, aff0_Dd, w_nt, aff_Dt, b_td, m_tt)``: for targets ``c`` (``(T, d)``) the fit
      is ``w = w0 + w_nt c`` and ``aff = aff0 + aff_Dt c`` (raw coordinates:
      ``f(x) = K(x) w + [1, x] aff``), and its values on the trajectory are ``b + m_tt c``.
    """
    dt = x_nd.dtype
    hp = jax.lax.Precision.HIGHEST
    n, d = x_nd.shape
    big_d = d + 1
    tol = 100.0 * jnp.finfo(dt).eps
    mf = mask_n.astype(dt)
    centre = jnp.sum(mf[:, None] * x_nd, axis=0) / jnp.maximum(jnp.sum(mf), 1.0)
    k_xx = jnp.where(mask_n[:, None] & mask_n[None, :], kernels.kernel_matrix(x_nd, x_nd), 0.0)
    k_qx = jnp.where(mask_n[None, :], kernels.kernel_matrix(q_td, x_nd), 0.0)
    p_x = homogeneous(x_nd - centre) * mf[:, None]
    p_q = homogeneous(q_td - centre)
    om = wt_n * mf
    rows_a = jnp.concatenate([k_xx, k_qx])  # (n + T, n)
    rows_b = jnp.concatenate([p_x, p_q])  # (n + T, D)
    om_r = jnp.concatenate([om, traj_wt_t])
    wa = rows_a * om_r[:, None]
    wb = rows_b * om_r[:, None]
    ata = mm(wa.T, rows_a) + bend * k_xx
    atb = mm(wa.T, rows_b)
    btb = mm(wb.T, rows_b)
    ridge = tol * jnp.maximum(jnp.trace(btb), jnp.finfo(dt).tiny)
    a_id = jnp.concatenate([centre[None, :], jnp.eye(d, dtype=dt)])  # the identity, centred
    rot_D = jnp.zeros((big_d,), dt) if rot_d is None else jnp.concatenate(
        [jnp.zeros((1,), dt), jnp.asarray(rot_d, dt)])
    zeros_dd = jnp.zeros((big_d, big_d), dt)
    lhs = jnp.block([[ata + jnp.diag(1.0 - mf), atb, p_x],
                     [atb.T, btb + jnp.diag(ridge + rot_D), zeros_dd],
                     [p_x.T, zeros_dd, -tol * jnp.eye(big_d, dtype=dt)]])
    w_targ = om[:, None] * targ_nd
    rhs_targ = jnp.concatenate([mm(k_xx.T, w_targ), mm(p_x.T, w_targ)
                                + (ridge + rot_D)[:, None] * a_id,
                                jnp.zeros((big_d, d), dt)])
    rhs_traj = jnp.concatenate([k_qx.T * traj_wt_t[None, :], p_q.T * traj_wt_t[None, :],
                                jnp.zeros((big_d, q_td.shape[0]), dt)])
    sol = lu_solve_square(lhs, jnp.concatenate([rhs_targ, rhs_traj], axis=1))
    w_all = sol[:n] * mf[:, None]
    a_all = sol[n:n + big_d]
    # centred -> raw: f(x) = [1, x - centre] a = [1, x] (a with row 0 shifted)
    a_all = a_all.at[0].add(-mm(centre[None, :], a_all[1:])[0])
    vals = mm(k_qx, w_all) + mm(homogeneous(q_td), a_all)
    return (w_all[:, :d], a_all[:, :d], w_all[:, d:], a_all[:, d:], vals[:, :d], vals[:, d:])


def consensus_refit(clouds_knd, cloud_masks_kn, aligned_ktd, targ_knd, wt_kn, traj_wt_kt,
                    bend, consensus_htd, rot_d=None):
    """Each demo refit (:func:`trajectory_fit`) with its trajectory rows held at each of the H
    consensus trajectories ``consensus_htd``: the M-step of (3.3) for fixed correspondences and
    a fixed consensus.

    Returns:
      ``(w_hknd, aff_hkDd)``.
    """
    hp = jax.lax.Precision.HIGHEST
    w0, a0, w_nt, a_dt, _, _ = jax.vmap(trajectory_fit,
                                        in_axes=(0, 0, 0, 0, 0, 0, None, None))(
        clouds_knd, cloud_masks_kn, aligned_ktd, targ_knd, wt_kn, traj_wt_kt, bend, rot_d)
    w = w0[None] + jnp.einsum("knt,htd->hknd", w_nt, consensus_htd, precision=hp)
    aff = a0[None] + jnp.einsum("kDt,htd->hkDd", a_dt, consensus_htd, precision=hp)
    return w, aff


def soft_chamfer_targets(fx_nd, x_mask_n, y_md, y_mask_m, bandwidth):
    """The tangent majoriser of :func:`soft_chamfer` at the warped cloud ``fx``.

    :func:`soft_chamfer` is a sum of soft minima, each concave in the squared distances, so it
    lies below its tangent ``sum_ij a_ij |f(x_i) - y_j|^2 + const`` with ``a_ij`` the
    row-softmax over ``n`` plus the column-softmax over ``m`` at ``fx``; equality holds at
    ``fx``.  Returns ``(targ_nd, wt_n)``: ``wt_i = sum_j a_ij`` and ``targ_i = sum_j a_ij y_j /
    wt_i``, so the tangent is ``sum_i wt_i |f(x_i) - targ_i|^2`` up to a constant.
    """
    dt = fx_nd.dtype
    d2 = kernels.pairwise_sqdist(fx_nd, y_md)
    pair = x_mask_n[:, None] & y_mask_m[None, :]
    temp = 2.0 * bandwidth * bandwidth
    logits = jnp.where(pair, -d2 / temp, -jnp.inf)
    row = jnp.where(pair, jax.nn.softmax(logits, axis=1, where=pair), 0.0)
    col = jnp.where(pair, jax.nn.softmax(logits, axis=0, where=pair), 0.0)
    n_valid = jnp.maximum(jnp.sum(x_mask_n.astype(dt)), 1.0)
    m_valid = jnp.maximum(jnp.sum(y_mask_m.astype(dt)), 1.0)
    a_nm = row / n_valid + col / m_valid
    wt_n = jnp.sum(a_nm, axis=1)
    pos = wt_n > 0
    targ = mm(a_nm, y_md) / jnp.where(pos, wt_n, jnp.ones_like(wt_n))[:, None]
    return jnp.where(pos[:, None], targ, jnp.zeros_like(targ)), jnp.where(pos, wt_n, 0.0)


def mm_descent(clouds_knd, cloud_masks_kn, aligned_ktd, w_t, test_md, test_mask_m,
               params: MultiDemoParams, objective, project, theta0, bandwidths_s, *,
               use_var: bool, rot_d=None):
    r"""Majorise-minimise descent of objective (3.3) with the soft-chamfer registration term.

    Each iteration replaces the registration term by its tangent majoriser at the current warps
    (:func:`soft_chamfer_targets`: a weighted least-squares fit, exact at the current point)
    and minimises the resulting quadratic in ``(f^1 .. f^K)`` exactly and jointly: with
    ``tr Cov = min_c (1/K) sum_k |f^k(q^k_t) - c_t|^2``, each warp is affine in ``c``
    (:func:`trajectory_fit`), and stationarity in ``c`` is the ``(T, T)`` system
    ``(I - mean_k M_k) c = mean_k b_k``.  A step is kept only if ``objective`` (the exact (3.3)
    at the final bandwidth) does not increase, so the objective never increases along the
    iterations (in exact arithmetic every step decreases it; the check guards float rounding).
    ``project`` maps kernel weights onto the side conditions (the optax solvers'
    parametrisation), so the warps the objective judges are the ones carried on.
    ``bandwidths_s``: the bandwidth of each iteration (coarse to fine, as TPS-RPM's
    temperature); ``objective(theta, bandwidth)`` gives the per-demo registration and bending
    terms ``(K,)`` and the variance term, checked at the iteration's bandwidth.  Without the
    variance term (``use_var`` false) the demos are independent problems and each keeps or
    rejects its own step, so the ablation is exactly K independent descents.

    Returns:
      ``((w_knd, aff_kDd), trace)``: the last accepted warps and a :class:`MultiDemoTrace`
      row per iteration (the terms after the iteration, at its bandwidth).
    """
    n_demo, n, d = clouds_knd.shape
    dt = clouds_knd.dtype
    t_len = aligned_ktd.shape[1]
    hp = jax.lax.Precision.HIGHEST
    tw = params.var_coef * w_t / n_demo if use_var else jnp.zeros_like(w_t)
    tw_kt = jnp.broadcast_to(tw, (n_demo, t_len))
    k_knn = jax.vmap(lambda x, m: jnp.where(m[None, :], kernels.kernel_matrix(x, x), 0.0))(
        clouds_knd, cloud_masks_kn)
    hom_knD = jax.vmap(homogeneous)(clouds_knd)

    def step(theta, bandwidth):
        w, aff = theta
        fx = (jnp.einsum("kij,kjd->kid", k_knn, w, precision=hp)
              + jnp.einsum("kiD,kDd->kid", hom_knD, aff, precision=hp))
        targ, wt = jax.vmap(soft_chamfer_targets, in_axes=(0, 0, None, None, None))(
            fx, cloud_masks_kn, test_md, test_mask_m, bandwidth)
        w0, a0, w_nt, a_dt, b_td, m_tt = jax.vmap(
            trajectory_fit, in_axes=(0, 0, 0, 0, 0, 0, None, None))(
                clouds_knd, cloud_masks_kn, aligned_ktd, targ, params.reg_coef * wt, tw_kt,
                params.bend_coef, rot_d)
        a_tt = jnp.eye(t_len, dtype=dt) - jnp.mean(m_tt, axis=0)
        c = lu_solve_square(a_tt, jnp.mean(b_td, axis=0))
        w_new = w0 + jnp.einsum("knt,td->knd", w_nt, c, precision=hp)
        aff_new = a0 + jnp.einsum("kDt,td->kDd", a_dt, c, precision=hp)
        w_new = project(w_new)
        reg_o, bend_o, var_o = objective(theta, bandwidth)
        reg_n, bend_n, var_n = objective((w_new, aff_new), bandwidth)
        if use_var:  # one objective couples the demos: one decision
            j_old = jnp.sum(reg_o) + jnp.sum(bend_o) + var_o
            j_new = jnp.sum(reg_n) + jnp.sum(bend_n) + var_n
            keep = jnp.broadcast_to(jnp.isfinite(j_new) & (j_new <= j_old), (n_demo,))
        else:  # without the variance term the demos are independent: one decision each
            j_old, j_new = reg_o + bend_o, reg_n + bend_n
            keep = jnp.isfinite(j_new) & (j_new <= j_old)
        theta = (jnp.where(keep[:, None, None], w_new, w),
                 jnp.where(keep[:, None, None], aff_new, aff))
        reg_t, bend_t = jnp.where(keep, reg_n, reg_o), jnp.where(keep, bend_n, bend_o)
        var_t = jnp.where(keep[0], var_n, var_o)
        return theta, MultiDemoTrace(bandwidth, jnp.sum(reg_t), jnp.sum(bend_t), var_t,
                                     jnp.sum(reg_t) + jnp.sum(bend_t) + var_t)

    return jax.lax.scan(step, theta0, bandwidths_s)


# multipliers of the trajectory rows' weights of (3.3) in the consensus refits: 1 is the M-step of
# (3.3) itself; a strong pull moves a demo whose registration landed on the wrong object
CONSENSUS_PULLS = (1.0,)


def start_labels(n_demos: int, mode: str = "trajectory_aware") -> tuple[str, ...]:
    """Names of the starts of ``solver="multistart"``, in the order of
    :attr:`MultiDemoResult.start_objectives` (in the ablation, and with one demo, a single
    refit replaces the consensus starts)."""
    if mode != "trajectory_aware" or n_demos == 1:
        return ("independent", "affine", "refit")
    return ("independent", "affine") + tuple(
        f"consensus_{h}" + ("" if pull == 1 else f"_pull{pull:g}")
        for pull in CONSENSUS_PULLS for h in range(n_demos))


def multistart_starts(clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m, params,
                      f0, corr0, *, mode, registration, rot_d=None):
    """The starts of ``solver="multistart"`` and the objective they are judged by.

    Returns:
      ``(terms, weights_of, starts)``: the :func:`make_objective` pair (per-demo registration
      and bending terms) and ``starts = (w_SkNd, aff_SkDd)`` in the order of
      :func:`start_labels`.
    """
    n_demo = clouds_knd.shape[0]
    use_var = mode == "trajectory_aware" and n_demo > 1  # (one demo: tr Cov is 0)
    terms, weights_of = make_objective(clouds_knd, cloud_masks_kn, aligned, w_t, test_md,
                                       test_mask_m, params, mode, registration, per_demo=True,
                                       rot_d=rot_d)

    def affine_start(x, xm):
        scale_d, trans_d = anneal.median_scale_init(x, test_md, xm, test_mask_m)
        return jnp.concatenate([trans_d[None, :], jnp.diag(scale_d)], axis=0)

    aff_aff = jax.vmap(affine_start)(clouds_knd, cloud_masks_kn)
    targ0, wt0 = jax.vmap(anneal.forward_targets, in_axes=(0, None, 0))(corr0, test_md,
                                                                       cloud_masks_kn)
    warped0 = jax.vmap(lambda f, q: f(q))(f0, aligned)
    # the weights of objective (3.3): its variance term is eta w_t (1/K) sum_k |f^k - c|^2
    tw = params.var_coef * w_t / n_demo if use_var else jnp.zeros_like(w_t)
    # without the variance term the refit does not depend on the consensus: one start, the
    # same as a demo registered alone has
    consensus = warped0 if use_var else warped0[:1]
    w_con, aff_con = [], []
    for pull in CONSENSUS_PULLS if use_var else (1.0,):
        w_p, aff_p = consensus_refit(clouds_knd, cloud_masks_kn, aligned, targ0,
                                     params.reg_coef * wt0,
                                     jnp.broadcast_to(pull * tw, aligned.shape[:2]),
                                     params.bend_coef, consensus, rot_d)
        w_con.append(w_p)
        aff_con.append(aff_p)
    # a start's kernel weights already satisfy the side conditions: Proj w = w
    starts = (jnp.concatenate([f0.w_nd[None], jnp.zeros_like(f0.w_nd)[None]] + w_con),
              jnp.concatenate([f0.aff_Dd[None], aff_aff[None]] + aff_con))
    return terms, weights_of, starts


def _multistart_solve(clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m, params,
                      f0, corr0, init_cost, rot_d, *, n_steps, mode, registration, n_descents):
    """Objective (3.3) at several batched starts, descent from the best, lowest objective wins.

    Starts (:func:`multistart_starts`, each a full set of K warps): the K independent
    bidirectional TPS-RPM registrations; TPS-RPM's affine start; for every demo ``h`` a
    consensus start (each demo refit with its own last correspondences and the trajectory rows
    of (3.3) held at demo ``h``'s independently warped trajectory, :func:`consensus_refit`).
    The objective is evaluated at the final bandwidth at every start; the ``n_descents`` lowest
    are descended (``n_steps`` optimiser steps, bandwidth annealed from ``bandwidth_init`` to
    ``bandwidth_final``), and the lowest of starts and descents is returned, so
    ``J(result) <= min_s J(start_s)`` by construction.
    """
    terms, weights_of, starts = multistart_starts(
        clouds_knd, cloud_masks_kn, aligned, w_t, test_md, test_mask_m, params, f0, corr0,
        mode=mode, registration=registration, rot_d=rot_d)
    s_final = params.bandwidth_final
    use_var = mode == "trajectory_aware" and clouds_knd.shape[0] > 1
    finite = lambda j: jnp.where(jnp.isfinite(j), j, jnp.full_like(j, jnp.inf))

    def per_demo_objective(theta):
        reg_k, bend_k, var_term, _ = terms(theta, s_final)
        return finite(reg_k + bend_k), var_term

    j_starts_k, var_starts = jax.vmap(per_demo_objective)(starts)
    j_starts = finite(jnp.sum(j_starts_k, axis=1) + var_starts)

    # -- descents from the best starts
    if use_var:
        order = jnp.argsort(j_starts)[:n_descents]  # (None: every start)
        theta0 = jax.tree_util.tree_map(lambda a: a[order], starts)
    else:  # every demo its own problem: its own best starts, (M, K)
        order = jnp.argsort(j_starts_k, axis=0)[:n_descents]
        theta0 = jax.tree_util.tree_map(
            lambda a: jax.vmap(lambda a_k, o_k: a_k[o_k], in_axes=(1, 1), out_axes=1)(a, order),
            starts)
    bandwidths = loglinspace(params.bandwidth_init, params.bandwidth_final, n_steps)
    parts_of = lambda th, s: terms(th, s)[:3]
    descend = lambda th: mm_descent(clouds_knd, cloud_masks_kn, aligned, w_t, test_md,
                                    test_mask_m, params, parts_of, weights_of, th, bandwidths,
                                    use_var=use_var, rot_d=rot_d)
    theta_d, traces = jax.vmap(descend)(theta0)
    j_desc_k, var_desc = jax.vmap(per_demo_objective)(theta_d)
    j_desc = finite(jnp.sum(j_desc_k, axis=1) + var_desc)
    # -- the lowest of every start and every descent
    cand = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), starts, theta_d)
    if use_var:
        j_cand = jnp.concatenate([j_starts, j_desc])
        best_k = jnp.broadcast_to(jnp.argmin(j_cand), (clouds_knd.shape[0],))
        objective = jnp.min(j_cand)
    else:  # (3.3) without the variance term is a sum of independent problems: the best of each
        j_cand_k = jnp.concatenate([j_starts_k, j_desc_k])
        best_k = jnp.argmin(j_cand_k, axis=0)
        objective = jnp.sum(jnp.min(j_cand_k, axis=0))
    pick = lambda a: jax.vmap(lambda a_k, b: a_k[b], in_axes=(1, 0))(a, best_k)
    g, aff = pick(cand[0]), pick(cand[1])
    w = weights_of(g)
    _, _, _, warped_traj = terms((g, aff), s_final)
    trace = jax.tree_util.tree_map(lambda a: a[0], traces)
    return MultiDemoResult(tps.ThinPlateSpline(clouds_knd, w, aff), warped_traj,
                           jnp.mean(warped_traj, axis=0), w_t, aligned, init_cost,
                           jnp.argmin(init_cost), trace, objective, j_starts, order, j_desc)


REGISTRATION_TERMS = {"gmm_l2": gmm_l2, "soft_chamfer": soft_chamfer}
_DEFAULT_OPTIMIZER = optax.adam(3e-3)

_multidemo_jit = jax.jit(multidemo_core, static_argnames=("optimizer", "n_steps", "n_iter", "mode",
                                                         "registration", "solver", "em_steps",
                                                         "n_descents"))


def trajectory_aware_registration(demo_clouds, demo_trajectories, test_cloud, *,
                                  demo_cloud_masks=None, demo_lengths=None, test_mask=None,
                                  mode="trajectory_aware", optimizer=None, n_steps=10,
                                  reg_coef=1.0, bend_coef=1e-4, var_coef=0.1,
                                  bandwidth_init=0.01, bandwidth_final=0.01, weight_sigma=0.1,
                                  init_n_iter=20, init_bend=(0.1, 1e-4), init_temp=(0.01, 1e-4),
                                  init_rot_coef=None,
                                  registration="soft_chamfer", solver="multistart",
                                  em_steps=10, n_descents=3) -> MultiDemoResult:
    r"""Jointly registers K demonstrations to a test scene so their warped trajectories agree.

    See the module docstring for the objective, parametrisation and solver.  The defaults are
    the configuration chosen on the tuning scenes of ``benchmarks/results/multidemo3``
    (``solver="multistart"``, ``n_steps=10``, ``n_descents=3``, ``var_coef=0.1``,
    ``bend_coef=1e-4``, a fixed 1 cm bandwidth); the optax solvers need their own schedule
    (``"gradient"``: e.g. ``n_steps=200, bandwidth_init=0.05``; ``"gradient_affine"``:
    ``n_steps=400, bandwidth_init=0.1``).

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
      n_steps: optimiser steps, or majorise-minimise iterations per descent of
        ``"multistart"`` (static).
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
        ``"multistart"`` (default: batched starts, majorise-minimise descents,
        the lowest objective returned; ``n_steps`` iterations per descent,
        the bandwidth log-spaced from ``bandwidth_init`` to
        ``bandwidth_final``; its objective holds TPS-RPM's rotation term with
        ``init_rot_coef``; ``optimizer`` unused),
        ``"gradient"`` (optax from the K independent registrations),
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
      n_descents: ``solver="multistart"``: how many of the starts, lowest
        objective first, are descended (static; ``None``: every one).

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
    # checked under their own names first (validate_rpm_args knows them as n_iter / rot_coef)
    init_n_iter = validate.count(init_n_iter, "init_n_iter")
    if init_rot_coef is not None:
        validate.rot_coef(init_rot_coef, d, jnp.float32, "init_rot_coef")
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
    n_starts = len(start_labels(n_demo, mode))
    if solver == "multistart" and registration != "soft_chamfer":
        raise ValueError(f"solver='multistart' descends the soft-chamfer objective; registration "
                         f"must be 'soft_chamfer', got {registration!r}")
    if n_descents is not None:
        n_descents = validate.count(n_descents, "n_descents")
    if solver == "multistart" and n_descents is not None and n_descents > n_starts:
        raise ValueError(f"n_descents must be at most the number of starts ({n_starts} for "
                         f"{n_demo} demos), got {n_descents}")
    params = MultiDemoParams(
        validate.scalar(reg_coef, "reg_coef", dt, allow_zero=True),
        validate.positive_scalar(bend_coef, "bend_coef", dt),
        validate.scalar(var_coef, "var_coef", dt, allow_zero=True),
        *validate.schedule(bandwidth_init, bandwidth_final, "bandwidth", dt),
        validate.positive_scalar(weight_sigma, "weight_sigma", dt))
    optimizer = _DEFAULT_OPTIMIZER if optimizer is None else optimizer
    return _multidemo_jit(clouds, masks, traj, lengths, y_md, test_mask_m, rpm, params, optimizer,
                          n_steps=n_steps, n_iter=counts["n_iter"], mode=mode,
                          registration=registration, solver=solver, em_steps=em_steps,
                          n_descents=n_descents)
