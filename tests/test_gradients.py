"""Gradients of every differentiable entry point against finite differences (x64).

Complements ``test_conformance.py`` (which checks points, ``temp_init``,
``bend_init``, the outlier prior and ``beta``): here the schedule *endpoints*,
weights, normal temperatures, outlier fractions, the pose warp and the
multi-demo solver, the gradient modes (``grad_mode=`` of one call), and
finiteness at low temperatures in float32.  Finite differences: central, step
``1e-6`` (relative for positive scalars) in float64, along one random
direction per argument, against the reverse-mode gradient of a random linear
functional of the outputs (one compiled gradient and one compiled forward per
test, which keeps these checks fast).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj

TOL = dict(rtol=1e-5)
FAST = dict(n_iter=2, sinkhorn_iters=4)


def check_grads(fn, args, order=1, modes=("rev",), rtol=1e-5, eps=1e-6, seed=0):
    """Reverse-mode gradient vs central differences, one random direction per argument."""
    del order, modes
    rng = np.random.default_rng(seed)
    args = tuple(np.asarray(a, np.float64) for a in args)
    shapes = jax.eval_shape(fn, *args)
    w = jax.tree.map(lambda s: rng.normal(size=s.shape), shapes)

    def loss(*a):
        out = fn(*a)
        return sum(jnp.vdot(wi, oi) for wi, oi in zip(jax.tree.leaves(w), jax.tree.leaves(out)))

    grads = jax.jit(jax.grad(loss, argnums=tuple(range(len(args)))))(*args)
    value = jax.jit(loss)
    for i, (a, g) in enumerate(zip(args, grads)):
        g = np.asarray(g)
        assert np.all(np.isfinite(g)), f"argument {i}: non-finite gradient"
        v = rng.normal(size=a.shape)
        if a.ndim == 0:  # positive hyper-parameter: relative step
            v = np.asarray(a * (1.0 if v > 0 else -1.0))
        lo = list(args)
        hi = list(args)
        lo[i], hi[i] = a - eps * v, a + eps * v
        fd = (float(value(*hi)) - float(value(*lo))) / (2 * eps)
        an = float(np.sum(g * v))
        scale = max(abs(an), abs(fd), 1e-8)
        assert abs(fd - an) <= rtol * scale + 1e-9, (i, an, fd)


def _scene(n=8, d=2, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.3, size=(n, d))
    lin = np.eye(d) + 0.1 * rng.normal(size=(d, d))
    y = x @ lin.T + 0.02 + 0.005 * rng.normal(size=(n, d))
    return x, y


def _normals(x, y, k=4, seed=1):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(k, x.shape[1]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = u + 0.1 * rng.normal(size=u.shape)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return x[:k], u, y[:k], v


def _clouds(x, y, xs, xu, ys, yv):
    """Source and target clouds with normals ``xu`` at ``xs`` and ``yv`` at ``ys``."""
    return tj.Cloud.create(x, xu, sites=xs), tj.Cloud.create(y, yv, sites=ys)


def _probe(d):
    return np.random.default_rng(5).uniform(0.0, 0.3, size=(3, d))


def test_fit_tps_wrt_weights_and_bend():
    with jax.enable_x64(True):
        x, y = _scene(d=3)
        wt = np.linspace(0.5, 1.0, len(x))
        fn = lambda y, wt, bend, rot: tj.fit_tps(x, y, bend_coef=bend, rot_coef=rot,
                                                 weights=wt)(_probe(3))
        check_grads(fn, (y, wt, 0.01, 0.05), order=1, modes=["rev"], **TOL)


def test_fit_tpsn_wrt_normal_weights_and_coefficient():
    with jax.enable_x64(True):
        x, y = _scene(d=3)
        xs, xu, _, v = _normals(x, y)
        fn = lambda xu, v, nwt, coef: tj.fit_tpsn(x, y, xs, xu, v, bend_coef=0.01,
                                                  normal_coef=coef, normal_weights=nwt)(_probe(3))
        check_grads(fn, (xu, v, np.linspace(0.5, 1.5, 4), 0.3), order=1, modes=["rev"], **TOL)


def test_outlier_sinkhorn_wrt_priors_and_fraction():
    with jax.enable_x64(True):
        x, y = _scene()
        log_p = -np.asarray(tj.pairwise_sqdist(x, y)) / 0.01
        fn = lambda lp, rp, cp, frac: tj.outlier_sinkhorn(lp, row_prior=rp, col_prior=cp,
                                                          outlier_frac=frac, n_iter=5)
        check_grads(fn, (log_p, 0.1, np.full(len(y), 0.05), 0.05), order=1, modes=["rev"], **TOL)


@pytest.mark.parametrize("entry", [tj.tps_rpm, tj.tps_rpm_bij])
def test_rpm_wrt_schedule_endpoints_and_outliers(entry):
    with jax.enable_x64(True):
        x, y = _scene()
        def fn(y, bend_final, temp_final, frac, rot):
            res = entry(x, y, bend_init=0.1, bend_final=bend_final, temp_init=0.02,
                        temp_final=temp_final, outlier_frac=frac, rot_coef=rot, **FAST)
            return res.warp(_probe(2)), res.total_cost
        check_grads(fn, (y, 1e-3, 2e-3, 0.02, 1e-3), order=1, modes=["rev"], **TOL)


def test_tpsn_rpm_wrt_normal_temperatures_beta_and_normal_outliers():
    with jax.enable_x64(True):
        x, y = _scene()
        xs, xu, ys, yv = _normals(x, y)
        def fn(yv, nt0, nt1, beta_final, nprior, temp_final):
            res = tj.tpsn_rpm(*_clouds(x, y, xs, xu, ys, yv), temp_init=0.02,
                              temp_final=temp_final, normal_temp_init=nt0, normal_temp_final=nt1,
                              beta_init=1e-4, beta_final=beta_final, normal_outlier_prior=nprior,
                              **FAST)
            return res.warp(_probe(2))
        check_grads(fn, (yv, 0.5, 0.1, 1e-2, 0.1, 2e-3), order=1, modes=["rev"], **TOL)


def test_then_tpsn_and_rpma_wrt_their_parameters():
    with jax.enable_x64(True):
        x, y = _scene(n=6)
        xs, xu, ys, yv = _normals(x, y)
        then = lambda xu, beta, bf: tj.tps_rpm_then_tpsn(
            *_clouds(x, y, xs, xu, ys, yv), beta=beta, bend_final=bf, temp_init=0.02,
            temp_final=2e-3, **FAST).warp(_probe(2))
        check_grads(then, (xu, 1e-2, 1e-3), order=1, modes=["rev"], **TOL)
        rpma = lambda yv, eps, tf: tj.tps_rpma(*_clouds(x, y, xs, xu, ys, yv), eps=eps,
                                               temp_init=0.02, temp_final=tf,
                                               **FAST).warp(_probe(2))
        check_grads(rpma, (yv, 0.02, 2e-3), order=1, modes=["rev"], **TOL)


def test_warp_poses_wrt_spline_and_poses():
    with jax.enable_x64(True):
        x, y = _scene(d=3)
        ang = 0.3
        rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
        poses = np.tile(np.eye(4), (2, 1, 1))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = _probe(3)[:2]
        def fn(y, poses):
            f = tj.fit_tps(x, y, bend_coef=0.01)
            return tj.warp_poses(f, poses)
        check_grads(fn, (y, poses), order=1, modes=["rev"], **TOL)


def test_trajectory_aware_registration_wrt_test_cloud_and_coefficients():
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        x, y = _scene(n=6)
        clouds = np.stack([x, x + 0.01 * rng.normal(size=x.shape)])
        trajs = np.stack([np.linspace([0.0, 0.0], [0.3, 0.3], 4)] * 2)
        import optax
        opt = optax.sgd(1e-2)
        def fn(y, bend, var):
            res = tj.trajectory_aware_registration(
                clouds, trajs, y, optimizer=opt, n_steps=3, bend_coef=bend, var_coef=var,
                init_n_iter=2, solver="gradient", bandwidth_init=0.05)
            return res.mean_trajectory, res.warped_trajectories
        check_grads(fn, (y, 1e-3, 0.3), order=1, modes=["rev"], rtol=1e-4)


def test_multistart_trajectory_aware_registration_wrt_test_cloud_and_coefficients():
    # through the batched starts, the majorise-minimise descents (linear solves) and the
    # selection of the lowest objective (piecewise constant)
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        x, y = _scene(n=6)
        clouds = np.stack([x, x + 0.01 * rng.normal(size=x.shape)])
        trajs = np.stack([np.linspace([0.0, 0.0], [0.3, 0.3], 4)] * 2)

        def fn(y, bend, var):
            res = tj.trajectory_aware_registration(clouds, trajs, y, n_steps=3, bend_coef=bend,
                                                   var_coef=var, init_n_iter=2)
            return res.mean_trajectory, res.objective
        # (the descents' normal equations, condition ~1e9, leave float64 finite differences
        # ~2e-4 relative from the reverse-mode gradient)
        check_grads(fn, (y, 1e-3, 0.3), order=1, modes=["rev"], rtol=1e-3)


def test_remat_gradient_equals_unrolled():
    # bidirectional: the one-sided scan is the same code path with g = None
    with jax.enable_x64(True):
        x, y = _scene()
        def loss(y, tf, mode):
            res = tj.tps_rpm_bij(x, y, grad_mode=mode, temp_init=0.02, temp_final=tf, **FAST)
            return jnp.sum(res.warp(_probe(2)) ** 2)
        grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
        g_u, g_r = grad(y, 2e-3, "unroll"), grad(y, 2e-3, "remat")
        for a, b in zip(g_u, g_r):
            np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)
        # the forward values do not depend on the gradient mode
        public = tj.tps_rpm(x, y, temp_init=0.02, temp_final=2e-3, **FAST)
        ours = tj.tps_rpm(x, y, grad_mode="remat", temp_init=0.02, temp_final=2e-3, **FAST)
        np.testing.assert_allclose(ours.warp.w_nd, public.warp.w_nd, rtol=1e-12, atol=1e-12)


def test_implicit_gradient_matches_unrolled_at_a_converged_fixed_point():
    # n_iter=1 runs em_iter E/M steps at the final values: the unrolled gradient of a long,
    # converged run is the fixed point's, which the implicit mode computes in one step's memory
    with jax.enable_x64(True):
        x, y = _scene(n=6)
        def loss(y, tf, bf, prior, mode):
            res = tj.tps_rpm(x, y, grad_mode=mode, n_iter=1, em_iter=30, temp_final=tf,
                             bend_final=bf, outlier_prior=prior, sinkhorn_iters=5,
                             implicit_iters=30)
            return jnp.sum(res.warp(_probe(2)) ** 2)
        args = (y, 2e-3, 1e-3, 0.1)
        grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)), static_argnums=4)
        g_u, g_i = grad(*args, "unroll"), grad(*args, "implicit")
        for a, b in zip(g_u, g_i):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 * np.max(np.abs(g_u[0])))
        # the start of the schedule only picks the fixed point: zero implicit gradient
        g0 = jax.grad(lambda t0: jnp.sum(tj.tps_rpm(
            x, y, grad_mode="implicit", temp_init=t0, temp_final=2e-3,
            **FAST).warp(_probe(2))))(0.02)
        assert float(g0) == 0.0


def test_tpsn_rpm_normal_weights():
    # per-source-normal fit weights: the hook the sim's tuning learns (tpsn_jax.sim.methods)
    from tpsn_jax.sim import methods

    with jax.enable_x64(True):
        x, y = _scene()
        xs, xu, ys, yv = _normals(x, y)
        ones = jax.jit(lambda w: methods.register("tpsn-rpm", x, y, xs, xu, ys, yv,
                                                  grad_mode="remat", normal_weights=w,
                                                  **FAST))(np.ones(4))
        public = tj.tpsn_rpm(*_clouds(x, y, xs, xu, ys, yv), **FAST)
        np.testing.assert_allclose(ones.w_nd, public.warp.w_nd, rtol=1e-12, atol=1e-12)
        fn = lambda w: methods.register("tpsn-rpm", x, y, xs, xu, ys, yv, grad_mode="remat",
                                        normal_weights=w, temp_init=0.02, temp_final=2e-3,
                                        **FAST)(_probe(2))
        check_grads(fn, (np.linspace(0.5, 1.5, 4),), order=1, modes=["rev"], **TOL)


def test_gradient_modes_reject_bad_arguments():
    x, y = _scene()
    with pytest.raises(ValueError, match="grad_mode"):
        tj.tps_rpm(x, y, grad_mode="adjoint")
    with pytest.raises(ValueError, match="grad_mode='implicit'"):
        tj.tps_rpm_bij(x, y, grad_mode="implicit")
    xs, xu, ys, yv = _normals(x, y)
    src, tgt = _clouds(x, y, xs, xu, ys, yv)
    from tpsn_jax.sim import methods

    with pytest.raises(ValueError, match="normal_weights"):
        methods.register("tpsn-rpm", x, y, xs, xu, ys, yv, grad_mode="remat",
                         normal_weights=np.ones(3))
    with pytest.raises(ValueError, match="normal_weights"):
        methods.register("tpsn-rpm", x, y, xs, xu, ys, yv, grad_mode="remat",
                         normal_weights=-np.ones(4))
    with pytest.raises(ValueError, match="grad_mode"):
        tj.tpsn_rpm(src, tgt, grad_mode="implicit")
    with pytest.raises(ValueError, match="beta_init"):
        tj.tpsn_rpm(src, tgt, beta_init=1.0, beta_final=0.1)


@pytest.mark.parametrize("mode", ["unroll", "implicit"])  # remat: same ops as unroll
def test_gradients_finite_at_low_temperature_in_float32(mode):
    x, y = _scene(n=12)
    x, y = x.astype(np.float32), y.astype(np.float32)
    def loss(y, tf, bf):
        res = tj.tps_rpm(x, y, grad_mode=mode, temp_init=1e-2, temp_final=tf, bend_final=bf,
                         n_iter=8)
        return jnp.sum(res.warp(x) ** 2)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(y, np.float32(1e-7), np.float32(1e-6))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))


def test_normal_method_gradients_finite_at_low_temperature_in_float32():
    x, y = _scene(n=10, d=3)
    xs, xu, ys, yv = (a.astype(np.float32) for a in _normals(x, y))
    x, y = x.astype(np.float32), y.astype(np.float32)
    def loss(yv, tf, ntf):
        res = tj.tpsn_rpm(*_clouds(x, y, xs, xu, ys, yv), temp_init=1e-2, temp_final=tf,
                          normal_temp_init=0.5, normal_temp_final=ntf, n_iter=8)
        return jnp.sum(res.warp(x) ** 2)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(yv, np.float32(1e-7), np.float32(1e-5))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
