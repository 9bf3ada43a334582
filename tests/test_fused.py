"""Fused Pallas kernels (``tpsn_jax._src.fused``) against the pure-JAX path and float64 NumPy.

The kernels run in Pallas interpret mode here (no GPU in CI): the same kernel
code, executed by XLA on the CPU.  Small clouds and ``tile=8`` (the internal
cores) keep each test within a few seconds of compilation; padding, masks and
both directions are exercised (``n != m``, padded rows and columns in both
clouds).  The public entry is ``tps_rpm_bij(..., fused=True)`` (the default
kernel options), alone and batched.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.distance import cdist

import reference
import tpsn_jax as tj
from tpsn_jax._src import anneal, batch, fused
from tpsn_jax._src.linalg import loglinspace

CFG = fused.FusedConfig(tile=8, interpret=True)
KW = dict(n_iter=4, em_iter=1, sinkhorn_iters=6)


def _pair(rng, n, m, n_pad, m_pad, d=3):
    """A source cloud, a warped noisy target, both padded with masked garbage rows."""
    base = rng.uniform(0.0, 0.3, size=(max(n, m), d)) + 0.5
    x = base[:n]
    y = base[:m] @ (np.eye(d) + 0.05 * rng.normal(size=(d, d))) + 0.02
    y = y + 0.005 * rng.normal(size=y.shape)
    xp = np.concatenate([x, rng.uniform(-5, 5, size=(n_pad, d))]).astype(np.float32)
    yp = np.concatenate([y, rng.uniform(-5, 5, size=(m_pad, d))]).astype(np.float32)
    xm = np.arange(n + n_pad) < n
    ym = np.arange(m + m_pad) < m
    # shuffle the padding among the valid rows: masks, not prefixes
    px, py = rng.permutation(n + n_pad), rng.permutation(m + m_pad)
    return xp[px], yp[py], xm[px], ym[py]


def _params(**kw):
    """tps-rpm-bij's float32 defaults as the cores' RPMParams, and the iteration counts."""
    counts = dict(KW, **kw)
    p = tj.Params.default("tps-rpm-bij", 3, np.float32)
    params = anneal.RPMParams(p.bend_init, p.bend_final, p.temp_init, p.temp_final, p.rot_coef,
                              p.outlier_prior, p.outlier_frac)
    return params, counts


def _close(a, b, rtol, atol, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, (what, a.shape, b.shape)
    err = np.max(np.abs(a - b) - rtol * np.abs(b)) if a.size else 0.0
    assert err <= atol, f"{what}: max excess error {err:.3g} (atol {atol:.1g})"


def _numpy_estep(x, y, fx, gy, xm, ym, temp, prior, frac, iters, uniform):
    """Independent float64 E-step + targets on the valid rows (padding removed)."""
    x, y, fx, gy = (np.asarray(a, float) for a in (x, y, fx, gy))
    xv, yv, fxv, gyv = x[xm], y[ym], fx[xm], gy[ym]
    n, m = len(xv), len(yv)
    num = cdist(fxv, yv, "sqeuclidean") / n + cdist(xv, gyv, "sqeuclidean") / m
    prob = np.exp(-num / (2 * temp * (1 / n + 1 / m)))
    corr, _ = reference.balance_outliers(prob, iters, prior * np.ones(n), prior * np.ones(m),
                                         frac)
    out = []
    for c, other, cur, cnt in ((corr, yv, fxv, n), (corr.T, xv, gyv, m)):
        mass = c.sum(1)
        if uniform:
            targ = c @ other + (1 - mass)[:, None] * cur
            wt = np.ones(cnt) / cnt
        else:
            targ = (c / mass[:, None]) @ other
            wt = mass / cnt
        out += [targ, wt]
    return out + [corr]


@pytest.mark.parametrize("uniform,tile,recompute", [(False, 8, False), (True, 8, True),
                                                   (False, 32, False)])
def test_estep_matches_float64_numpy_on_padded_masked_pairs(rng, uniform, tile, recompute):
    """``tile`` 8: loops over 3 x 3 blocks through device-memory scratch (or rebuilt at each
    read: ``recompute``); 32: one block held in registers."""
    x, y, xm, ym = _pair(rng, 19, 13, 4, 6)
    fx = x * 1.02 + 0.01
    gy = y * 0.98 - 0.01
    temp, prior, frac = 2e-3, 0.1, 1e-2
    targ_f, wt_f, targ_g, wt_g, err, corr = jax.jit(
        lambda *a: fused.estep_fused(*a, temp, prior, frac, sinkhorn_iters=8,
                                     uniform_weights=uniform, with_corr=True,
                                     config=dataclasses.replace(CFG, tile=tile,
                                                                recompute=recompute))
    )(x, y, fx, gy, xm, ym)
    rt_f, rw_f, rt_g, rw_g, rcorr = _numpy_estep(x, y, fx, gy, xm, ym, temp, prior, frac, 8,
                                                 uniform)
    _close(np.asarray(corr)[np.ix_(xm, ym)], rcorr, 1e-4, 1e-6, "corr")
    assert np.all(np.asarray(corr)[~xm] == 0) and np.all(np.asarray(corr)[:, ~ym] == 0)
    _close(np.asarray(targ_f)[xm], rt_f, 1e-4, 1e-5, "forward targets")
    _close(np.asarray(wt_f)[xm], rw_f, 1e-4, 1e-7, "forward weights")
    _close(np.asarray(targ_g)[ym], rt_g, 1e-4, 1e-5, "backward targets")
    _close(np.asarray(wt_g)[ym], rw_g, 1e-4, 1e-7, "backward weights")
    assert np.all(np.asarray(wt_f)[~xm] == 0) and np.all(np.asarray(wt_g)[~ym] == 0)
    assert np.isfinite(float(err))


def _compare_results(res, ref, what, masks, rtol=2e-4, atol=2e-5, corr_atol=5e-5):
    """Fused vs pure-JAX float32 results.

    The kernel weights ``w`` solve a system of condition ~1e3-1e4, so float32
    rounding moves them by ~1e-4 of their scale in either implementation
    (the pure-JAX path's own float32-vs-float64 error is of that size); they
    are checked at 1e-3 of their largest entry, and what they produce, the
    warped points of both directions, at 1e-4 of the cloud extent, the
    issue's float32-vs-float64 bound (summation order differs between the two
    float32 paths and each iteration's refit amplifies it: on an AMD EPYC CPU
    the two paths differed by up to 7.9e-5 of the extent in the exact n < m
    case with the rebuilt matrix, each 6.9e-5 (fused) and 1.9e-5 (pure JAX)
    from a float64 run; the pure-JAX path's own float32-vs-float64 error is
    3.7e-5 of the extent at N = 150).  Correspondences are checked to 5e-5
    absolute: on these small pairs the pure-JAX float32 path's own error
    against its float64 run reaches 1.3e-4 (uniform weights, ``em_iter`` 2),
    and the two float32 paths sum in different orders (``corr_atol``).
    """
    _close(res.corr, ref.corr, rtol, corr_atol, f"{what}: corr")
    for name, mask in zip(("f", "g"), masks):
        a, b = getattr(res, name), getattr(ref, name)
        _close(a.w_nd, b.w_nd, 0.0, 1e-3 * max(1e-3, float(jnp.max(jnp.abs(b.w_nd)))),
               f"{what}: {name}.w")
        _close(a.aff_Dd, b.aff_Dd, rtol, atol, f"{what}: {name}.aff")
        pts = np.asarray(b.ctrl_nd)[np.asarray(mask)]
        ext = float(jnp.max(jnp.ptp(pts, axis=0)))
        _close(a(pts), b(pts), 0.0, 1e-4 * ext, f"{what}: {name}(points)")
    _close(res.cost, ref.cost, 1e-3, 1e-9, f"{what}: cost")
    _close(res.trace.cost, ref.trace.cost, 1e-3, 1e-9, f"{what}: trace cost")
    _close(res.trace.temp, ref.trace.temp, 1e-6, 0.0, f"{what}: trace temp")


@pytest.mark.parametrize("uniform,sizes,tile,recompute", [
    (False, (19, 13, 4, 6), 8, False), (True, (19, 13, 4, 6), 8, False),
    (False, (11, 17, 0, 3), 8, True), (True, (11, 17, 0, 3), 8, False),
    (True, (19, 13, 4, 6), 32, False)])
def test_fused_core_equals_pure_jax_loop(rng, uniform, sizes, tile, recompute):
    """Both directions, n > m and n < m, padded and not, exact and uniform M-steps; tiled
    (``tile`` 8, the matrix stored or rebuilt at each read) and one register-held block
    (32)."""
    x, y, xm, ym = _pair(rng, *sizes)
    cfg = dataclasses.replace(CFG, tile=tile, recompute=recompute)
    params, counts = _params(n_iter=3, em_iter=2 if uniform else 1)

    def run_fused(x, y, xm, ym):
        return fused.tps_rpm_bij_fused_core(x, y, xm, ym, params, uniform_weights=uniform,
                                            config=cfg, **counts)

    def run_ref(x, y, xm, ym):
        return anneal.tps_rpm_core(x, y, xm, ym, params, None, bidirectional=True,
                                   uniform_weights=uniform, **counts)

    res = jax.jit(run_fused)(x, y, xm, ym)
    ref = jax.jit(run_ref)(x, y, xm, ym)
    # the two float32 paths may differ by up to twice the float32 error of either, measured
    # here on this device (GPU reductions sum in other orders than the CPU's), and 5e-5 at least
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float64), params)
        ref64 = jax.jit(lambda *a: anneal.tps_rpm_core(
            *a, p64, None, bidirectional=True, uniform_weights=uniform, **counts))(
                x.astype(np.float64), y.astype(np.float64), xm, ym)
        own = float(np.max(np.abs(np.asarray(ref.corr, np.float64) - np.asarray(ref64.corr))))
    _compare_results(res, ref, f"uniform={uniform}", (xm, ym), corr_atol=max(5e-5, 2 * own))


def test_public_fused_entry_matches_float64_reference(rng):
    """``tps_rpm_bij(..., fused=True)`` against the independent float64 NumPy loop."""
    x = rng.uniform(0.0, 0.3, size=(14, 3)) + 0.5
    y = x @ (np.eye(3) + 0.05 * rng.normal(size=(3, 3))) + 0.01
    kw = dict(n_iter=5, sinkhorn_iters=8)
    res = tj.tps_rpm_bij(x.astype(np.float32), y.astype(np.float32), fused=True, **kw)
    ref = reference.tps_rpm_reference(x, y, bidirectional=True, **kw)
    _close(res.correspondence, ref["corr"], 1e-3, 1e-5, "corr")
    _close(res.warp.aff_Dd[1:], ref["f"][1], 1e-3, 1e-4, "f linear part")
    _close(res.inverse.aff_Dd[1:], ref["g"][1], 1e-3, 1e-4, "g linear part")
    _close(res.cost, ref["cost"], 1e-2, 1e-9, "cost")


def _batch_case(rng):
    demos = [_pair(rng, n, n, 0, 0)[0] for n in (12, 10, 9)]
    x_knd, mask_kn, _ = tj.clouds.pad_clouds(demos, size=12)
    x_knd = x_knd.astype(np.float32)
    tests = [_pair(rng, 11, 11, 0, 0)[0] * 1.01, _pair(rng, 9, 9, 0, 0)[0]]
    y_bmd, ym_bm, _ = tj.clouds.pad_clouds(tests, size=11)
    y_bmd = y_bmd.astype(np.float32)
    # a gentler schedule than the default (two iterations from bend 0.1 straight to 1e-4
    # would leave the fits at float32's conditioning limit, ~1e-4 of the extent apart in
    # either float32 path)
    kw = dict(n_iter=2, bend_init=0.1, bend_final=1e-2, sinkhorn_iters=4, temp_final=1e-3)
    return x_knd, mask_kn, y_bmd, ym_bm, kw


@pytest.mark.parametrize("uniform", [False, True])
def test_batch_of_sources_fused_equals_pure_jax(rng, uniform):
    x_knd, mask_kn, y_bmd, ym_bm, kw = _batch_case(rng)
    sources = tj.Cloud.create(x_knd, mask=mask_kn)
    target = tj.Cloud.create(y_bmd[0], mask=ym_bm[0])
    one = tj.tps_rpm_bij(sources, target, batch="sources", fused=True, uniform_weights=uniform,
                         **kw)
    one_ref = tj.tps_rpm_bij(sources, target, batch="sources", uniform_weights=uniform, **kw)
    assert one.total_cost.shape == (3,)
    _close(one.total_cost, one_ref.total_cost, 1e-3, 1e-9, "sources cost")
    _close(one.correspondence, one_ref.correspondence, 2e-4, 1e-5, "sources corr")
    _close(one.inverse.aff_Dd, one_ref.inverse.aff_Dd, 2e-4, 2e-5, "sources g.aff")


def _warped(f, g, mask_kn, ym_bm):
    """Both directions of a (sources, targets) batch at their own centres, valid rows only."""
    at_centres = jax.vmap(jax.vmap(lambda s: s(s.ctrl_nd)))
    pf = np.asarray(at_centres(f), float)          # (k, b, n, d)
    pg = np.asarray(at_centres(g), float)          # (k, b, m, d)
    return np.moveaxis(pf, 1, 0)[:, mask_kn], np.moveaxis(pg, 0, 2)[ym_bm]


@pytest.mark.parametrize("uniform", [False, True])
def test_product_batch_fused_equals_pure_jax(rng, uniform):
    """A (3 sources, 2 targets) product, padded sources and targets, exact and uniform M-steps."""
    x_knd, mask_kn, y_bmd, ym_bm, kw = _batch_case(rng)
    sources = tj.Cloud.create(x_knd, mask=mask_kn)
    targets = tj.Cloud.create(y_bmd, mask=ym_bm)
    many = tj.tps_rpm_bij(sources, targets, batch="product", fused=True, uniform_weights=uniform,
                          **kw)
    many_ref = tj.tps_rpm_bij(sources, targets, batch="product", uniform_weights=uniform, **kw)
    assert many.total_cost.shape == (3, 2)
    _close(many.total_cost, many_ref.total_cost, 1e-3, 1e-9, "product cost")
    _close(many.correspondence, many_ref.correspondence, 2e-4, 1e-5, "product corr")
    ext = float(np.max(np.ptp(x_knd[mask_kn], axis=0)))
    got = _warped(many.warp, many.inverse, mask_kn, ym_bm)
    want = _warped(many_ref.warp, many_ref.inverse, mask_kn, ym_bm)
    for side, a, b in zip(("f", "g"), got, want):
        _close(a, b, 0.0, 5e-5 * ext, f"product {side}(p)")


@pytest.mark.parametrize("uniform", [False, True])
def test_demo_bank_fused_cores_equal_pure_jax(rng, uniform):
    """The internal demonstration bank (systems precomputed once): fused vs pure-JAX cores."""
    x_knd, mask_kn, y_bmd, ym_bm, kw = _batch_case(rng)
    params, counts = _params(n_iter=kw["n_iter"], sinkhorn_iters=kw["sinkhorn_iters"])
    params = dataclasses.replace(params, bend_final=jnp.float32(kw["bend_final"]),
                                 temp_final=jnp.float32(kw["temp_final"]))
    bends_t = loglinspace(params.bend_init, params.bend_final, kw["n_iter"]) if uniform else None
    bank = batch.prepare_demos_core(jnp.asarray(x_knd), jnp.asarray(mask_kn), params.rot_d,
                                    bends_t)
    many = jax.jit(lambda b, y, ym: fused.register_many_fused_core(
        b, y, ym, params, config=CFG, **counts))(bank, y_bmd, ym_bm)
    many_ref = jax.jit(lambda b, y, ym: batch.register_many_core(b, y, ym, params, **counts))(
        bank, y_bmd, ym_bm)
    assert many.total_cost.shape == (2, 3)  # (targets, demonstrations)
    _close(many.total_cost, many_ref.total_cost, 1e-3, 1e-9, "bank cost")
    _close(many.corr, many_ref.corr, 2e-4, 1e-5, "bank corr")
    swap = lambda t: jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), t)  # noqa: E731
    ext = float(np.max(np.ptp(x_knd[mask_kn], axis=0)))
    got = _warped(swap(many.f), swap(many.g), mask_kn, ym_bm)
    want = _warped(swap(many_ref.f), swap(many_ref.g), mask_kn, ym_bm)
    for side, a, b in zip(("f", "g"), got, want):
        _close(a, b, 0.0, 5e-5 * ext, f"bank {side}(p)")


@pytest.mark.parametrize("uniform", [False, True])
def test_grad_goes_through_the_pure_jax_adjoint(rng, uniform):
    """custom_vjp: the fused forward's gradient equals the pure-JAX loop's gradient."""
    x, y, xm, ym = _pair(rng, 10, 9, 2, 0)
    params, counts = _params(n_iter=2, sinkhorn_iters=4)

    def loss(core, x, y, temp_init):
        p = anneal.RPMParams(params.bend_init, params.bend_final, temp_init, params.temp_final,
                             params.rot_d, params.outlier_prior, params.outlier_frac)
        if core == "fused":
            res = fused.tps_rpm_bij_fused_core(x, y, xm, ym, p, uniform_weights=uniform,
                                               config=CFG, **counts)
        else:
            res = anneal.tps_rpm_core(x, y, xm, ym, p, None, bidirectional=True,
                                      uniform_weights=uniform, **counts)
        return res.total_cost + jnp.sum(res.f(x)[:, 0] * xm)

    t0 = jnp.float32(0.01)
    g_fused = jax.jit(jax.grad(lambda *a: loss("fused", *a), argnums=(0, 1, 2)))(x, y, t0)
    g_ref = jax.jit(jax.grad(lambda *a: loss("ref", *a), argnums=(0, 1, 2)))(x, y, t0)
    for a, b, name in zip(g_fused, g_ref, ("x", "y", "temp_init")):
        assert np.all(np.isfinite(np.asarray(a))), name
        # the backward pass is the reference's, evaluated at the same inputs; the loss's own
        # partials (of f(x) in x) are taken at the fused forward's outputs, so the two agree
        # to that forward's float32 rounding
        _close(a, b, 1e-3, 1e-4 * max(1.0, float(jnp.max(jnp.abs(b)))), f"grad {name}")
    assert float(jnp.max(jnp.abs(g_fused[1]))) > 0


def test_validation_errors(rng):
    x = rng.uniform(size=(10, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="at most 256"):
        tj.tps_rpm_bij(np.zeros((300, 3), np.float32), x, fused=True)
    with pytest.raises(ValueError, match="d in"):
        fused.tps_rpm_bij_fused_core(
            jnp.zeros((10, 4), jnp.float32), jnp.ones((10, 4), jnp.float32), jnp.ones(10, bool),
            jnp.ones(10, bool), _params()[0], n_iter=2, em_iter=1, sinkhorn_iters=2)
    with pytest.raises(ValueError, match="log_prior"):
        tj.tps_rpm_bij(x, x, fused=True, log_prior=np.zeros((10, 10)))
    with pytest.raises(ValueError, match="tps-rpm-bij"):
        tj.tps_rpm(x, x, fused=True)
    with pytest.raises(TypeError, match="fused"):
        tj.tps_rpm_bij(x, x, fused="fast")
    with pytest.raises(ValueError, match="power of two"):
        fused.FusedConfig(tile=12)
    with pytest.raises(TypeError, match="float32"):
        with jax.enable_x64(True):
            fused.tps_rpm_bij_fused_core(
                jnp.asarray(x, jnp.float64), jnp.asarray(x, jnp.float64), jnp.ones(10, bool),
                jnp.ones(10, bool), _params()[0], n_iter=2, em_iter=1, sinkhorn_iters=2)
