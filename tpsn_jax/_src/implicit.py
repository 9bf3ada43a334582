r"""Reverse-mode differentiation through the annealed registrations, three ways.

Every registration of the toolkit is a fixed-count ``lax.scan``, so plain
``jax.grad`` works ("unroll").  Its cost is memory: reverse mode stores the
residuals of every Sinkhorn sweep of every E/M step, ``O(n_iter * em_iter *
sinkhorn_iters * n * m)`` floats.  This module offers two alternatives with the
same forward values:

* ``"remat"``: each outer iteration is wrapped in ``jax.checkpoint``; reverse
  mode keeps one carry per outer iteration and recomputes the inside, about
  ``sinkhorn_iters`` times less memory for one more forward pass.  The
  gradient is exactly the unrolled one (up to rounding).
* ``"implicit"`` (one-sided TPS-RPM only): the warp coefficients
  :math:`z = (W, A)` of the annealed result are treated as the fixed point
  :math:`z^* = T(z^*, \theta)` of one E/M step :math:`T` at the *final*
  temperature and bend.  By the implicit function theorem

  .. math:: \bar\theta = \Big(\frac{\partial T}{\partial \theta}\Big)^{\!T} u,
            \qquad u = \bar z + \Big(\frac{\partial T}{\partial z}\Big)^{\!T} u,

  with :math:`u` found by ``implicit_iters`` fixed-point sweeps of the
  adjoint equation (a Neumann series, convergent when the E/M step is a
  contraction at the solution).  Memory is that of one E/M step, whatever
  ``n_iter``.  The gradient is that of the final stage's fixed point: it is
  exact when the anneal ends converged at its final temperature (enough
  ``em_iter`` at the end), approximate otherwise, and it is *zero* for the
  start of the schedules (``bend_init``, ``temp_init``), which only decide
  which fixed point is reached.  ``result.corr``, ``cost`` and ``trace`` are
  returned without gradient in this mode.

Measured trade-offs (``benchmarks/bench_gradients.py``, results in
``benchmarks/results/gradients_cpu.json``; 2-core CPU, float32, 3-D TPS-RPM,
n = m = 200, 80 outer iterations, 10 Sinkhorn sweeps): XLA temporary memory of
the gradient program 339 MiB unrolled, 4.7 MiB with remat, 5.5 MiB implicit;
one gradient 1.25 s, 1.67 s and 0.12 s (the forward pass alone 0.11 s).
Remat trades about 1.3x the time for 70x less memory; implicit is both
cheaper and lighter but differentiates the final stage only.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from tpsn_jax._src import anneal, annealing, tps

def final_em_step(z, theta, *, sinkhorn_iters: int):
    """One one-sided TPS-RPM E/M step at the final temperature and bend (traceable).

    Args:
      z: ``(w_nd, aff_Dd)`` coefficients of the current forward spline.
      theta: ``(x_nd, y_md, xmask_n, ymask_m, params)`` with the masks as
        floats (1 valid, 0 padding) and ``params`` an ``RPMParams``.

    Returns:
      The refit ``(w_nd, aff_Dd)``.
    """
    w_nd, aff_Dd = z
    x_nd, y_md, xm_n, ym_m, params = theta
    x_mask_n, y_mask_m = xm_n > 0.5, ym_m > 0.5
    system = tps.prepare_tps_system(x_nd, x_mask_n, params.rot_d)
    fx_nd = tps.apply_functionals(system, w_nd, aff_Dd)
    log_p_nm = annealing.point_log_affinity(fx_nd, y_md, params.temp_final)
    sk = annealing.soft_correspondence(log_p_nm, x_mask_n, y_mask_m, params.outlier_prior,
                                       params.outlier_frac, sinkhorn_iters)
    targ_nd, wt_n = anneal.forward_targets(sk.corr_nm, y_md, x_mask_n)
    return tps.solve_tps_system(system, targ_nd, wt_n, params.bend_final)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _fixed_point(z, theta, sinkhorn_iters, implicit_iters):
    return z


def _fixed_point_fwd(z, theta, sinkhorn_iters, implicit_iters):
    return z, (z, theta)


def _fixed_point_bwd(sinkhorn_iters, implicit_iters, res, z_bar):
    z, theta = res
    step = functools.partial(final_em_step, sinkhorn_iters=sinkhorn_iters)
    _, vjp_z = jax.vjp(lambda zz: step(zz, theta), z)

    def sweep(u, _):
        return jax.tree.map(jnp.add, z_bar, vjp_z(u)[0]), None

    u, _ = jax.lax.scan(sweep, z_bar, None, length=implicit_iters)
    _, vjp_theta = jax.vjp(lambda th: step(z, th), theta)
    (theta_bar,) = vjp_theta(u)
    return jax.tree.map(jnp.zeros_like, z), theta_bar


_fixed_point.defvjp(_fixed_point_fwd, _fixed_point_bwd)


def tps_rpm_implicit_core(x_nd, y_md, x_mask_n, y_mask_m, params: anneal.RPMParams, *,
                          n_iter: int, em_iter: int, sinkhorn_iters: int,
                          implicit_iters: int) -> anneal.CoreResult:
    """Traceable one-sided TPS-RPM with the implicit gradient of its final fixed point."""
    stop = jax.lax.stop_gradient
    fwd = anneal.tps_rpm_core(stop(x_nd), stop(y_md), x_mask_n, y_mask_m,
                              jax.tree.map(stop, params), None, n_iter=n_iter, em_iter=em_iter,
                              sinkhorn_iters=sinkhorn_iters, bidirectional=False)
    dt = x_nd.dtype
    theta = (x_nd, y_md, x_mask_n.astype(dt), y_mask_m.astype(dt), params)
    w_nd, aff_Dd = _fixed_point((fwd.f.w_nd, fwd.f.aff_Dd), theta, sinkhorn_iters,
                                implicit_iters)
    f = tps.ThinPlateSpline(x_nd, w_nd, aff_Dd)
    return dataclasses.replace(fwd, f=f)
