"""Clouds beyond the dense limit: register farthest-point subsets, refit on the full clouds.

Every RPM iteration holds dense ``(n + 1) x (m + 1)`` correspondence blocks
and solves ``(n + d + 1)^2`` spline systems, so time grows as ``N^3`` over
the whole anneal.  For clouds of many thousands of points,
:func:`tps_rpm_bij_subsampled` registers *farthest-point subsets* of at most
``max_points`` points of each cloud with :func:`tpsn_jax.tps_rpm_bij`
(farthest-point sampling spreads the subset over the whole cloud), then, with
``refine=True``, runs one final E/M step on the **full** clouds at the final
temperature and bend: soft correspondences of every source point (one dense
``n x m`` outlier-Sinkhorn, once) and a weighted TPS fit to all ``n`` virtual
targets whose kernel centres are the subset (a reduced basis: the
``(s + d + 1)`` normal equations of the data term plus the bending energy
``tr(w^T K_ss w)`` with ``P_s^T w = 0``, so the cost is ``O(n s^2)``).  The
subset registration alone is limited by the sampling resolution (matched
points of two independent subsets lie up to a sample spacing apart); the
refit recovers most of the dense accuracy.  Measured in
``benchmarks/bench_large.py`` (RMSE of the warped full cloud against the known
warp, next to the dense registration where it fits).
"""

from __future__ import annotations


import numpy as np

import jax
import jax.numpy as jnp

from tpsn_jax._src import anneal, annealing, kernels, tps, validate
from tpsn_jax._src.linalg import homogeneous, mm


def farthest_point_indices(points, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` points chosen by greedy farthest-point sampling.

    Starting from ``points[start]``, each next index is the point farthest
    (Euclidean) from those chosen so far; ties go to the lowest index.

    Args:
      points: ``(n, d)`` array.
      count: how many indices, ``1 <= count``; all ``n`` if ``count >= n``.
      start: the first index.

    Returns:
      ``(min(count, n),)`` int array of distinct indices, in the order chosen.
    """
    pts = np.asarray(validate._as_array(points, "points"))
    if pts.dtype.kind not in "biuf":
        raise TypeError(f"points must be a real array, got dtype {pts.dtype}")
    pts = pts.astype(np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise ValueError(f"points must be a non-empty (n, d) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contains NaN or inf")
    count = validate.count(count, "count")
    n = pts.shape[0]
    if not 0 <= int(start) < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    count = min(int(count), n)
    chosen = np.empty(count, np.int64)
    chosen[0] = int(start)
    dist = np.sum((pts - pts[chosen[0]]) ** 2, axis=1)
    dist[chosen[0]] = -1.0  # chosen points are never picked again (duplicates stay distinct)
    for i in range(1, count):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.sum((pts - pts[chosen[i]]) ** 2, axis=1))
        dist[chosen[: i + 1]] = -1.0
    return chosen


def refit_on_full_clouds(f: tps.ThinPlateSpline, x_nd, y_md, *, temp, bend, outlier_prior=0.1,
                         outlier_frac=1e-2, sinkhorn_iters=10) -> tps.ThinPlateSpline:
    """One E/M step of TPS-RPM on full clouds with the kernel centres of ``f`` kept.

    Args:
      f: a spline whose centres (``f.ctrl_nd``, ``s`` points) span the basis.
      x_nd: ``(n, d)`` full source cloud; y_md: ``(m, d)`` full target cloud.
      temp: temperature of the E-step (m^2); bend: bending coefficient.
      outlier_prior, outlier_frac, sinkhorn_iters: as in :func:`tpsn_jax.tps_rpm`.

    Returns:
      A :class:`~tpsn_jax.ThinPlateSpline` on the same centres minimising
      ``sum_i wt_i |t_i - f(x_i)|^2 + bend tr(w^T K_ss w)`` over all ``n``
      virtual targets ``t_i`` (weights ``wt_i`` as in the reference M-step),
      with ``P_s^T w = 0``.
    """
    n, d = x_nd.shape
    m = y_md.shape[0]
    dt = x_nd.dtype
    log_p_nm = annealing.point_log_affinity(f(x_nd), y_md, temp)
    sk = annealing.soft_correspondence(log_p_nm, jnp.ones(n, bool), jnp.ones(m, bool),
                                       outlier_prior, outlier_frac, sinkhorn_iters)
    targ_nd, wt_n = anneal.forward_targets(sk.corr_nm, y_md, jnp.ones(n, bool))
    ctrl_sd = f.ctrl_nd
    s = ctrl_sd.shape[0]
    p_sD = homogeneous(ctrl_sd)
    q_ss, _ = jnp.linalg.qr(p_sD, mode="complete")
    z_sr = q_ss[:, d + 1:]                                   # basis of {w : P_s^T w = 0}
    basis_nb = jnp.concatenate([mm(kernels.kernel_matrix(x_nd, ctrl_sd, "tps"), z_sr),
                                homogeneous(x_nd)], axis=1)   # (n, s) unknowns: z, affine
    bend_rr = mm(z_sr.T, mm(kernels.kernel_matrix(ctrl_sd, ctrl_sd, "tps"), z_sr))
    lhs_bb = mm(basis_nb.T, basis_nb * wt_n[:, None])
    lhs_bb = lhs_bb.at[: s - d - 1, : s - d - 1].add(bend * bend_rr)
    scale = jnp.max(jnp.abs(jnp.diagonal(lhs_bb)))
    scale = jnp.where(scale > 0, scale, jnp.ones_like(scale))  # all-zero system: see below
    lhs_bb = lhs_bb + 100.0 * jnp.finfo(dt).eps * scale * jnp.eye(s, dtype=dt)
    theta_bd = jnp.linalg.solve(lhs_bb, mm(basis_nb.T, targ_nd * wt_n[:, None]))
    new = tps.ThinPlateSpline(ctrl_sd, mm(z_sr, theta_bd[: s - d - 1]), theta_bd[s - d - 1:])
    # no source point has a match (every one an outlier): keep f rather than a 0 map
    matched = jnp.sum(wt_n) > 0
    return jax.tree.map(lambda a, b: jnp.where(matched, a, b), new, f)
