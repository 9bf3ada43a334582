"""Fused Pallas kernels (``tpsn_jax._src.fused``) against the pure-JAX path and float64 NumPy.

The kernels run in Pallas interpret mode here (no GPU in CI): the same kernel
code, executed by XLA on the CPU.  Small clouds and ``tile=8`` keep each test
within a few seconds of compilation; padding, masks and both directions are
exercised (``n != m``, padded rows and columns in both clouds).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.distance import cdist

import reference
import tpsn_jax as tj
from tpsn_jax._src import anneal, batch, fused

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


def _params(x, y, xm, ym, **kw):
    counts = dict(KW, **kw)
    out = anneal.validate_rpm_args(x, y, xm, ym, counts["n_iter"], counts["em_iter"], 0.1, 1e-4,
                                   0.01, 1e-4, None, 0.1, 1e-2, counts["sinkhorn_iters"])
    return out[4], counts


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


@pytest.mark.parametrize("uniform", [False, True])
def test_estep_matches_float64_numpy_on_padded_masked_pairs(rng, uniform):
    x, y, xm, ym = _pair(rng, 19, 13, 4, 6)
    fx = x * 1.02 + 0.01
    gy = y * 0.98 - 0.01
    temp, prior, frac = 2e-3, 0.1, 1e-2
    targ_f, wt_f, targ_g, wt_g, err, corr = jax.jit(
        lambda *a: fused.estep_fused(*a, temp, prior, frac, sinkhorn_iters=8,
                                     uniform_weights=uniform, with_corr=True, config=CFG)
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


def _compare_results(res, ref, what, masks, rtol=2e-4, atol=2e-5):
    """Fused vs pure-JAX float32 results.

    The kernel weights ``w`` solve a system of condition ~1e3-1e4, so float32
    rounding moves them by ~1e-4 of their scale in either implementation
    (the pure-JAX path's own float32-vs-float64 error is of that size); they
    are checked at 1e-3 of their largest entry, and what they produce, the
    warped points of both directions, at 5e-5 of the cloud extent (summation
    order differs between the two float32 paths and each iteration's refit
    amplifies it; the pure-JAX path's own float32-vs-float64 error is
    3.7e-5 of the extent at N = 150).
    """
    _close(res.corr, ref.corr, rtol, 1e-5, f"{what}: corr")
    for name, mask in zip(("f", "g"), masks):
        a, b = getattr(res, name), getattr(ref, name)
        _close(a.w_nd, b.w_nd, 0.0, 1e-3 * max(1e-3, float(jnp.max(jnp.abs(b.w_nd)))),
               f"{what}: {name}.w")
        _close(a.aff_Dd, b.aff_Dd, rtol, atol, f"{what}: {name}.aff")
        pts = np.asarray(b.ctrl_nd)[np.asarray(mask)]
        ext = float(jnp.max(jnp.ptp(pts, axis=0)))
        _close(a(pts), b(pts), 0.0, 5e-5 * ext, f"{what}: {name}(points)")
    _close(res.cost, ref.cost, 1e-3, 1e-9, f"{what}: cost")
    _close(res.trace.cost, ref.trace.cost, 1e-3, 1e-9, f"{what}: trace cost")
    _close(res.trace.temp, ref.trace.temp, 1e-6, 0.0, f"{what}: trace temp")


@pytest.mark.parametrize("uniform", [False, True])
@pytest.mark.parametrize("sizes", [(19, 13, 4, 6), (11, 17, 0, 3)])
def test_fused_core_equals_pure_jax_loop(rng, uniform, sizes):
    """Both directions, n > m and n < m, padded and not, exact and uniform M-steps."""
    x, y, xm, ym = _pair(rng, *sizes)
    params, counts = _params(x, y, xm, ym, n_iter=3, em_iter=2 if uniform else 1)

    def run_fused(x, y, xm, ym):
        return fused.tps_rpm_bij_fused_core(x, y, xm, ym, params, uniform_weights=uniform,
                                            config=CFG, **counts)

    def run_ref(x, y, xm, ym):
        return anneal.tps_rpm_core(x, y, xm, ym, params, None, bidirectional=True,
                                   uniform_weights=uniform, **counts)

    res = jax.jit(run_fused)(x, y, xm, ym)
    ref = jax.jit(run_ref)(x, y, xm, ym)
    _compare_results(res, ref, f"uniform={uniform}", (xm, ym))


def test_public_fused_entry_matches_float64_reference(rng):
    """``tps_rpm_bij(..., fused=True)`` against the independent float64 NumPy loop."""
    x = rng.uniform(0.0, 0.3, size=(14, 3)) + 0.5
    y = x @ (np.eye(3) + 0.05 * rng.normal(size=(3, 3))) + 0.01
    kw = dict(n_iter=5, sinkhorn_iters=8)
    res = tj.tps_rpm_bij(x.astype(np.float32), y.astype(np.float32), fused=True,
                         fused_config=CFG, **kw)
    ref = reference.tps_rpm_reference(x, y, bidirectional=True, **kw)
    _close(res.corr, ref["corr"], 1e-3, 1e-5, "corr")
    _close(res.f.aff_Dd[1:], ref["f"][1], 1e-3, 1e-4, "f linear part")
    _close(res.g.aff_Dd[1:], ref["g"][1], 1e-3, 1e-4, "g linear part")
    _close(res.cost, ref["cost"], 1e-2, 1e-9, "cost")


def _bank_case(rng, uniform):
    demos = [_pair(rng, n, n, 0, 0)[0] for n in (12, 10, 9)]
    x_knd, mask_kn, _ = tj.clouds.pad_clouds(demos, size=12)
    x_knd = x_knd.astype(np.float32)
    tests = [_pair(rng, 11, 11, 0, 0)[0] * 1.01, _pair(rng, 9, 9, 0, 0)[0]]
    y_bmd, ym_bm, _ = tj.clouds.pad_clouds(tests, size=11)
    y_bmd = y_bmd.astype(np.float32)
    # a gentler schedule than the default (two iterations from bend 0.1 straight to 1e-4
    # would leave the fits at float32's conditioning limit, ~1e-4 of the extent apart in
    # either float32 path)
    sched = dict(n_iter=2, bend_init=0.1, bend_final=1e-2)
    kw = dict(sched, sinkhorn_iters=4, temp_final=1e-3)
    bank = tj.prepare_demos(x_knd, mask_kn, uniform_weights=uniform, **sched)
    return bank, x_knd, mask_kn, y_bmd, ym_bm, kw


@pytest.mark.parametrize("uniform", [False, True])
def test_register_to_demos_fused_equals_pure_jax(rng, uniform):
    bank, _, _, y_bmd, ym_bm, kw = _bank_case(rng, uniform)
    one = tj.register_to_demos(bank, y_bmd[0], y_mask=ym_bm[0], fused=True, fused_config=CFG,
                               **kw)
    one_ref = tj.register_to_demos(bank, y_bmd[0], y_mask=ym_bm[0], **kw)
    assert one.total_cost.shape == (3,)
    _close(one.total_cost, one_ref.total_cost, 1e-3, 1e-9, "to_demos cost")
    _close(one.corr, one_ref.corr, 2e-4, 1e-5, "to_demos corr")
    _close(one.g.aff_Dd, one_ref.g.aff_Dd, 2e-4, 2e-5, "to_demos g.aff")


@pytest.mark.parametrize("uniform", [False, True])
def test_register_many_fused_equals_pure_jax(rng, uniform):
    """A (2 tests, 3 demos) batch, padded demonstrations and tests, exact and uniform banks."""
    bank, x_knd, mask_kn, y_bmd, ym_bm, kw = _bank_case(rng, uniform)
    many = tj.register_many(bank, y_bmd, y_mask=ym_bm, fused=True, fused_config=CFG, **kw)
    many_ref = tj.register_many(bank, y_bmd, y_mask=ym_bm, **kw)
    assert many.total_cost.shape == (2, 3)
    _close(many.total_cost, many_ref.total_cost, 1e-3, 1e-9, "many cost")
    _close(many.corr, many_ref.corr, 2e-4, 1e-5, "many corr")

    def warped(res, side):
        pts = np.asarray(jax.vmap(jax.vmap(lambda s: s(s.ctrl_nd)))(getattr(res, side)), float)
        return pts[:, mask_kn] if side == "f" else np.moveaxis(pts, 1, 2)[ym_bm]

    ext = float(np.max(np.ptp(x_knd[mask_kn], axis=0)))
    for side in ("f", "g"):
        _close(warped(many, side), warped(many_ref, side), 0.0, 5e-5 * ext, f"many {side}(p)")


@pytest.mark.parametrize("uniform", [False, True])
def test_grad_goes_through_the_pure_jax_adjoint(rng, uniform):
    """custom_vjp: the fused forward's gradient equals the pure-JAX loop's gradient."""
    x, y, xm, ym = _pair(rng, 10, 9, 2, 0)
    params, counts = _params(x, y, xm, ym, n_iter=2, sinkhorn_iters=4)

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
        fused.tps_rpm_bij_fused(np.zeros((10, 4), np.float32), np.ones((10, 4), np.float32))
    with pytest.raises(ValueError, match="log_prior"):
        tj.tps_rpm_bij(x, x, fused=True, log_prior=np.zeros((10, 10)))
    with pytest.raises(ValueError, match="normalize"):
        tj.tps_rpm_bij(x, x, fused=True, normalize=True)
    with pytest.raises(TypeError, match="FusedConfig"):
        tj.tps_rpm_bij(x, x, fused=True, fused_config="fast")
    with pytest.raises(ValueError, match="power of two"):
        fused.FusedConfig(tile=12)
    with pytest.raises(TypeError, match="float32"):
        with jax.enable_x64(True):
            fused.tps_rpm_bij_fused_core(
                jnp.asarray(x, jnp.float64), jnp.asarray(x, jnp.float64), jnp.ones(10, bool),
                jnp.ones(10, bool), _params(x, x, None, None)[0], n_iter=2, em_iter=1,
                sinkhorn_iters=2)
    bank = batch.prepare_demos(x[None], uniform_weights=False)
    with pytest.raises(TypeError, match="DemoBank"):
        tj.register_to_demos(x, x, fused=True)
    with pytest.raises(ValueError, match="mesh"):
        tj.register_to_demos(bank, x, fused=True, mesh=object())
