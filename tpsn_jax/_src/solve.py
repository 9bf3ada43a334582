"""``solve(source, target, config, params)``: the traceable registration core of every method.

No validation and no ``jit`` here: the public boundary (``tpsn_jax.register``)
checks the arguments once and compiles; composing code (a ``vmap`` over
clouds or hyper-parameters, a ``grad`` through the registration) calls
:func:`solve` directly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tpsn_jax._src import anneal, implicit, normal_anneal, normals, tps
from tpsn_jax._src.cloud import Cloud
from tpsn_jax._src.config import KNOWN_CORRESPONDENCE, Config, Params
from tpsn_jax._src.register import Registration, _tps_cost, _tpsn_cost, denormalize

BATCH_AXES = {"sources": (0, None), "targets": (None, 0), "pairs": (0, 0)}


def _rpm_params(p: Params) -> anneal.RPMParams:
    return anneal.RPMParams(p.bend_init, p.bend_final, p.temp_init, p.temp_final, p.rot_coef,
                            p.outlier_prior, p.outlier_frac)


def _normal_params(p: Params) -> normal_anneal.NormalParams:
    return normal_anneal.NormalParams(p.normal_temp_init, p.normal_temp_final, p.beta_init,
                                      p.beta_final, p.normal_outlier_prior, p.normal_outlier_frac)


def _known(method, x, y, xs, xu, yv, xm, nm, p: Params, wt_n=None):
    """Known correspondences (``tps`` / ``tpsn``): one weighted fit (``wt_n``: the pairs'
    weights, None for all 1; padded rows get 0 from the mask)."""
    dt = x.dtype
    corr = jnp.where(xm[:, None], jnp.eye(x.shape[0], dtype=dt), 0.0)
    if wt_n is None:
        wt_n = xm.astype(dt)
    else:  # a pair of weight 0 is a removed pair (also for the system's scaling and bend units)
        wt_n = jnp.where(xm, wt_n.astype(dt), 0.0)
        xm = wt_n > 0
    bend, rot_d = p.bend_final, p.rot_coef
    if method == "tps":
        system = tps.prepare_tps_system(x, xm, rot_d)
        w_nd, aff = tps.solve_tps_system(system, y, wt_n, bend)
        f = tps.ThinPlateSpline(x, w_nd, aff)
        return f, None, corr, None, _tps_cost(f, x, y, wt_n, bend, rot_d), None
    nwt_k = p.normal_coef * nm.astype(dt)
    system = normals.prepare_tpsn_system(x, xm, xs, xu, nm, rot_d)
    f = normals.solve_tpsn(system, x, xs, xu, y, wt_n, yv, nwt_k, bend)
    cost = _tpsn_cost(f, x, y, wt_n, xs, xu, yv, nwt_k, bend, rot_d)
    return f, None, corr, jnp.eye(xs.shape[0], dtype=dt), cost, None


def solve(source: Cloud, target: Cloud, config: Config, params: Params,
          log_prior=None) -> Registration:
    """Registers ``source`` onto ``target`` (traceable; arguments are not checked).

    Args:
      source: the source (demonstration) :class:`~tpsn_jax.Cloud`, ``(n, d)``
        points; normal methods need its ``sites``/``normals``.
      target: the target (test) cloud, ``(m, d)`` points in the same units
        (``m = n`` for known correspondences; ``"tpsn"``: ``target.normals``
        is the image of each source normal).
      config: a :class:`~tpsn_jax.Config` (static under ``jit``).
      params: a :class:`~tpsn_jax.Params` (arrays: ``vmap``/``grad`` over it).
      log_prior: optional ``(n, m)`` log prior added to the E-step
        (``"tps-rpm"``/``"tps-rpm-bij"``).

    Returns:
      A :class:`~tpsn_jax.Registration` in the caller's units.
    """
    method = config.method
    x, y, xm, ym = source.points, target.points, source.mask, target.mask
    xs, xu, nm = source.sites, source.normals, source.normal_mask
    ys, yv, ym_k = target.sites, target.normals, target.normal_mask
    counts = dict(n_iter=config.iterations, em_iter=config.em_iter,
                  sinkhorn_iters=config.sinkhorn_iters)
    box = config.normalize and method != "auto"  # "auto" works in the unit box itself
    wt_n = None
    if method in KNOWN_CORRESPONDENCE:
        weights = [c.weights for c in (source, target) if c.weights is not None]
        wt_n = None if not weights else (weights[0] if len(weights) == 1
                                         else weights[0] * weights[1])
    if box:
        # a pair of weight 0 is a removed pair: it does not widen the unit box either
        keep = True if wt_n is None else wt_n > 0
        centre, side = anneal.unit_box(x, y, xm & keep, ym & keep)
        unit = lambda p: None if p is None else (p - centre) / side  # noqa: E731
        x, y, xs, ys = unit(x), unit(y), unit(xs), unit(ys)
    remat = config.grad_mode == "remat"
    if method in KNOWN_CORRESPONDENCE:
        f, g, corr, ncorr, cost, trace = _known(method, x, y, xs, xu, yv, xm, nm, params, wt_n)
    elif method == "auto":
        hp = anneal.AutoParams(params.bend_init, params.bend_final, params.temp_init,
                               params.temp_spacing, params.rot_coef, params.outlier_prior,
                               params.prior_power, params.outlier_frac, params.temp_ratio,
                               params.rigid_temp_init, params.rigid_temp_end)
        rigid_iter, rigid_select = config.rigid_stage
        res = anneal.tps_rpm_auto_core(x, y, xm, ym, hp, bidirectional=False,
                                       init=config.initial_map, rigid_iter=rigid_iter,
                                       rigid_select=rigid_select, **counts)
        f, g, corr, ncorr, cost, trace = res.f, res.g, res.corr, None, res.cost, res.trace
    elif method in ("tps-rpm", "tps-rpm-bij"):
        rpm = _rpm_params(params)
        if config.fused:
            from tpsn_jax._src import fused  # noqa: PLC0415 (Pallas only when asked for)

            res = fused.tps_rpm_bij_fused_core(x, y, xm, ym, rpm,
                                               uniform_weights=config.uniform_weights, **counts)
        elif config.grad_mode == "implicit":
            res = implicit.tps_rpm_implicit_core(x, y, xm, ym, rpm,
                                                 implicit_iters=config.implicit_iters, **counts)
        else:
            res = anneal.tps_rpm_core(x, y, xm, ym, rpm, log_prior,
                                      bidirectional=method == "tps-rpm-bij",
                                      uniform_weights=config.uniform_weights, remat=remat,
                                      init=config.initial_map, **counts)
        f, g, corr, ncorr, cost, trace = res.f, res.g, res.corr, None, res.cost, res.trace
    elif method == "tpsn-rpm":
        res = normal_anneal.tpsn_rpm_core(x, y, xs, xu, ys, yv, xm, ym, nm, ym_k,
                                          _rpm_params(params), _normal_params(params),
                                          sign_invariant=config.sign_invariant, remat=remat,
                                          normal_scale=config.normal_scale, **counts)
        f, g, corr, ncorr, cost, trace = res.f, None, res.corr, res.normal_corr, res.cost, res.trace
    elif method == "tps-rpm-then-tpsn":
        res = normal_anneal.tps_rpm_then_tpsn_core(
            x, y, xs, xu, ys, yv, xm, ym, nm, ym_k, _rpm_params(params), params.beta,
            params.normal_gate, sign_invariant=config.sign_invariant, **counts)
        f, g, corr, ncorr, cost, trace = res.f, None, res.corr, res.normal_corr, res.cost, res.trace
    else:  # "tps-rpma"
        res = normal_anneal.tps_rpma_core(x, y, xs, xu, ys, yv, xm, ym, nm, ym_k,
                                          _rpm_params(params), params.eps, **counts)
        f, g, corr, ncorr, cost, trace = res.f, None, res.corr, res.normal_corr, res.cost, res.trace
    if box:
        f = denormalize(f, centre, side)
        g = None if g is None else denormalize(g, centre, side)
    return Registration(warp=f, inverse=g, correspondence=corr, normal_correspondence=ncorr,
                        cost=cost, trace=trace, source_mask=source.mask, method=method,
                        normalized=config.normalize)


def solve_batch(source: Cloud, target: Cloud, config: Config, params: Params,
                batch: str) -> Registration:
    """:func:`solve` over a batch axis (traceable).

    Args:
      source, target: clouds; the batched one(s) have a leading axis.
      config, params: as in :func:`solve` (one setting for the whole batch;
        ``jax.vmap`` over ``params`` yourself for a sweep).
      batch: ``"sources"`` (``(b, n, d)`` sources onto one target),
        ``"targets"`` (one source onto ``(b, m, d)`` targets), ``"pairs"``
        (source ``i`` onto target ``i``) or ``"product"`` (every source onto
        every target: leading axes ``(b_sources, b_targets)``).

    Returns:
      A :class:`~tpsn_jax.Registration` with leading batch axes on every array.
    """
    one = lambda s, t: solve(s, t, config, params)  # noqa: E731
    if batch == "product":
        return jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None))(source, target)
    if batch not in BATCH_AXES:
        raise ValueError(f"batch must be one of {tuple(BATCH_AXES) + ('product',)}, got {batch!r}")
    return jax.vmap(one, in_axes=BATCH_AXES[batch])(source, target)
