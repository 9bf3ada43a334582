"""STYLE invariances every stage joins: jit == eager, vmap == loop, padded ==
unpadded, dtype kept, reverse-mode gradients checked against finite
differences in x64 (finite, zero on padded rows), and no recompilation for new
values of the same shapes.  The whole file runs twice: float32 with default
promotion, and x64 with strict dtype promotion and rank promotion errors."""

import contextlib

import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import tpsn_jax as tj

_TRACES = [0]  # programs traced for compilation (a jit cache miss traces once)


def _count_trace(event, duration, **kwargs):
    if event == "/jax/core/compile/jaxpr_trace_duration":
        _TRACES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_trace)


@contextlib.contextmanager
def x64_strict():
    with contextlib.ExitStack() as stack:
        stack.enter_context(jax.enable_x64(True))
        stack.enter_context(jax.numpy_dtype_promotion("strict"))
        stack.enter_context(jax.numpy_rank_promotion("raise"))
        yield


@pytest.fixture(params=["float32", "x64-strict"])
def mode(request):
    if request.param == "float32":
        yield np.float32
        return
    with x64_strict():
        yield np.float64


def _clouds(dt, n=14, m=12, d=3, b=None, seed=0):
    rng = np.random.default_rng(seed)
    shape_x = (n, d) if b is None else (b, n, d)
    shape_y = (m, d) if b is None else (b, m, d)
    x = rng.uniform(0, 0.3, size=shape_x) + 0.5
    y = rng.uniform(0, 0.3, size=shape_y) + 0.5
    return x.astype(dt), y.astype(dt)


def _pad(a, rows, fill=0.37):
    out = np.full((rows,) + a.shape[1:], fill, a.dtype)
    out[: len(a)] = a
    return out


# ---- the stages, as functions of arrays -----------------------------------------------

def fit_stage(x, y, wt, mask=None, bend=0.01, rot=0.02):
    f = tj.fit_tps(x, y, bend_coef=bend, rot_coef=rot, weights=wt, mask=mask)
    return f(x[:5])


def sinkhorn_stage(log_p, row_mask=None, col_mask=None, prior=0.1, frac=0.05):
    return tj.outlier_sinkhorn(log_p, row_prior=prior, col_prior=prior, outlier_frac=frac,
                               n_iter=5, row_mask=row_mask, col_mask=col_mask)


def rpm_stage(bidirectional):
    fn = tj.tps_rpm_bij if bidirectional else tj.tps_rpm

    def stage(x, y, x_mask=None, y_mask=None, temp_init=0.02, bend_init=0.1, prior=0.1):
        res = fn(tj.Cloud.create(x, mask=x_mask), tj.Cloud.create(y, mask=y_mask), n_iter=5,
                 temp_init=temp_init, temp_final=1e-3, bend_init=bend_init, bend_final=1e-2,
                 outlier_prior=prior)
        return res.warp(x[:5]), res.cost
    return stage


RPM_STAGES = [pytest.param(False, id="tps_rpm"), pytest.param(True, id="tps_rpm_bij")]


def _close(a, b, dt, scale=1.0):
    tol = 2e-5 if dt == np.float32 else 1e-9
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=tol * scale,
                                   atol=tol * scale)


# ---- jit == eager, dtype kept ---------------------------------------------------------

def test_fit_jit_equals_eager_and_keeps_dtype(mode):
    x, y = _clouds(mode, m=14)
    wt = np.linspace(0.5, 1, 14).astype(mode)
    eager = fit_stage(x, y, wt)
    assert eager.dtype == mode
    _close(jax.jit(fit_stage)(x, y, wt), eager, mode)


def test_sinkhorn_jit_equals_eager_and_keeps_dtype(mode):
    x, y = _clouds(mode)
    log_p = -np.asarray(tj.pairwise_sqdist(x, y)) / mode(0.02)
    eager = sinkhorn_stage(log_p)
    assert eager.dtype == mode
    _close(jax.jit(sinkhorn_stage)(log_p), eager, mode)


@pytest.mark.parametrize("bidirectional", RPM_STAGES)
def test_rpm_jit_equals_eager_and_keeps_dtype(bidirectional, mode):
    stage = rpm_stage(bidirectional)
    x, y = _clouds(mode)
    eager = stage(x, y)
    assert eager[0].dtype == mode and eager[1].dtype == mode
    _close(jax.jit(stage)(x, y), eager, mode, scale=10)


# ---- vmap == loop ---------------------------------------------------------------------

def test_fit_vmap_equals_loop(mode):
    x, y = _clouds(mode, m=14, b=3)
    wt = np.ones((3, 14), mode)
    looped = jnp.stack([fit_stage(*a) for a in zip(x, y, wt)])
    _close(jax.vmap(fit_stage)(x, y, wt), looped, mode)


@pytest.mark.parametrize("bidirectional", RPM_STAGES)
def test_rpm_vmap_over_clouds_and_hyperparameters_equals_loop(bidirectional, mode):
    stage = rpm_stage(bidirectional)
    x, y = _clouds(mode, b=3)
    temps = np.array([0.01, 0.02, 0.04], mode)
    looped = [stage(x[i], y[i], temp_init=temps[i]) for i in range(3)]
    looped = jax.tree.map(lambda *a: jnp.stack(a), *looped)
    got = jax.vmap(lambda a, b, t: stage(a, b, temp_init=t))(x, y, temps)
    _close(got, looped, mode, scale=10)


# ---- padded == unpadded ---------------------------------------------------------------

def test_fit_padding_is_invisible(mode):
    x, y = _clouds(mode, m=14)
    wt = np.linspace(0.5, 1, 14).astype(mode)
    mask = np.arange(20) < 14
    f_pad = tj.fit_tps(_pad(x, 20), _pad(y, 20), bend_coef=0.01, rot_coef=0.02,
                       weights=_pad(wt, 20, 1.0), mask=mask)
    assert np.all(np.asarray(f_pad.w_nd)[14:] == 0)
    _close(f_pad(x[:5]), fit_stage(x, y, wt), mode)


def test_sinkhorn_padding_is_invisible(mode):
    x, y = _clouds(mode)
    log_p = -np.asarray(tj.pairwise_sqdist(x, y)) / mode(0.02)
    padded = np.zeros((17, 15), mode)
    padded[:14, :12] = log_p
    got = sinkhorn_stage(padded, np.arange(17) < 14, np.arange(15) < 12)
    assert np.all(np.asarray(got)[14:] == 0) and np.all(np.asarray(got)[:, 12:] == 0)
    _close(got[:14, :12], sinkhorn_stage(log_p), mode)


@pytest.mark.parametrize("bidirectional", RPM_STAGES)
def test_rpm_padding_is_invisible(bidirectional, mode):
    fn = tj.tps_rpm_bij if bidirectional else tj.tps_rpm
    x, y = _clouds(mode)
    kw = dict(n_iter=5, temp_init=0.02, temp_final=1e-3, bend_final=1e-2)
    plain = fn(x, y, **kw)
    pad = fn(tj.Cloud.create(_pad(x, 19), mask=np.arange(19) < 14),
             tj.Cloud.create(_pad(y, 16, 0.41), mask=np.arange(16) < 12), **kw)
    corr = np.asarray(pad.correspondence)
    assert np.all(corr[14:] == 0) and np.all(corr[:, 12:] == 0)
    assert np.all(np.asarray(pad.warp.w_nd)[14:] == 0)
    if bidirectional:
        assert np.all(np.asarray(pad.inverse.w_nd)[12:] == 0)
    _close(pad.warp(x), plain.warp(x), mode, scale=10)
    _close(pad.correspondence[:14, :12], plain.correspondence, mode, scale=10)
    _close(pad.cost, plain.cost, mode, scale=10)


def test_a_single_point_among_padding_stays_finite(mode):
    x, y = _clouds(mode)
    mask = np.zeros(14, bool)
    mask[3] = True
    res = tj.tps_rpm_bij(tj.Cloud.create(x, mask=mask), y, n_iter=3, temp_final=1e-3,
                         bend_final=1e-2)
    assert np.all(np.isfinite(np.asarray(res.warp(x))))
    assert np.all(np.isfinite(np.asarray(res.cost)))


# ---- gradients (finite differences need x64) ------------------------------------------

@pytest.fixture
def x64():
    with x64_strict():
        yield np.float64


def test_fit_gradients(x64):
    x, y = _clouds(x64, m=14)
    wt = np.linspace(0.5, 1, 14)
    fn = lambda x, y, wt, bend, rot: fit_stage(x, y, wt, bend=bend, rot=rot)
    check_grads(fn, (x, y, wt, 0.01, 0.02), order=1, modes=["rev"], atol=1e-5, rtol=1e-5, eps=1e-6)


def test_sinkhorn_gradients(x64):
    x, y = _clouds(x64)
    log_p = -np.asarray(tj.pairwise_sqdist(x, y)) / 0.02
    fn = lambda lp, prior, frac: sinkhorn_stage(lp, prior=prior, frac=frac)
    check_grads(fn, (log_p, 0.1, 0.05), order=1, modes=["rev"], atol=1e-5, rtol=1e-5, eps=1e-6)


@pytest.mark.parametrize("bidirectional", RPM_STAGES)
def test_rpm_gradients_wrt_points_and_hyperparameters(bidirectional, x64):
    stage = rpm_stage(bidirectional)
    x, y = _clouds(x64, n=10, m=9)
    fn = lambda x, y, t, b, p: stage(x, y, temp_init=t, bend_init=b, prior=p)
    check_grads(fn, (x, y, 0.02, 0.1, 0.1), order=1, modes=["rev"], atol=1e-5, rtol=1e-5, eps=1e-6)


@pytest.mark.parametrize("bidirectional", RPM_STAGES)
def test_rpm_gradients_are_zero_on_padded_rows(bidirectional, mode):
    stage = rpm_stage(bidirectional)
    x, y = _clouds(mode)
    xp, yp = _pad(x, 18), _pad(y, 15)
    xm, ym = np.arange(18) < 14, np.arange(15) < 12
    def loss(a, b):
        warped, cost = stage(a, b, xm, ym)
        return jnp.sum(warped ** 2) + jnp.sum(cost)
    gx, gy = jax.grad(loss, argnums=(0, 1))(xp, yp)
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gy)))
    assert np.all(np.asarray(gx)[14:] == 0) and np.all(np.asarray(gy)[12:] == 0)


# ---- no recompilation for new values --------------------------------------------------

def test_new_values_of_the_same_shapes_do_not_recompile(mode):
    x, y = _clouds(mode)
    kw = dict(n_iter=4, temp_final=1e-3, bend_final=1e-2)

    def calls(x, y, scale):
        tj.tps_rpm_bij(x, y, **kw)  # the defaults of the other hyper-parameters
        tj.tps_rpm_bij(x + 0.01 * scale, y * (1 + 0.1 * scale), temp_init=0.05 * scale,
                       bend_init=0.3 * scale, rot_coef=0.2 * scale, outlier_prior=0.2 * scale,
                       outlier_frac=0.02 * scale, **kw)
        tj.fit_tps(x, x, bend_coef=0.1 * scale)
        tj.fit_tps(x + 0.2 * scale, x, bend_coef=0.3 * scale, rot_coef=0.5 * scale)
        tj.outlier_sinkhorn(np.full((3, 4), scale, mode), row_prior=0.2 * scale,
                            col_prior=0.3 * scale, outlier_frac=0.2 * scale)

    calls(x, y, 1.0)
    before = _TRACES[0]
    calls(x * 1.01, y + 0.02, 0.7)  # new values of every argument, the same shapes
    assert _TRACES[0] == before


# ---- the normal-aware stages ----------------------------------------------------------

def _normals(dt, k=6, kk=5, d=3, seed=1):
    rng = np.random.default_rng(seed)
    xs = (rng.uniform(0, 0.3, size=(k, d)) + 0.5).astype(dt)
    ys = (rng.uniform(0, 0.3, size=(kk, d)) + 0.5).astype(dt)
    xu = rng.normal(size=(k, d))
    yv = rng.normal(size=(kk, d))
    xu = (xu / np.linalg.norm(xu, axis=1, keepdims=True)).astype(dt)
    yv = (yv / np.linalg.norm(yv, axis=1, keepdims=True)).astype(dt)
    return xs, xu, ys, yv


def normal_stage(name):
    def stage(x, y, xs, xu, ys, yv, masks=(None, None, None, None), temp_init=0.02, beta=1e-3):
        xm, ym, xnm, ynm = masks
        source = tj.Cloud.create(x, xu, sites=xs, mask=xm, normal_mask=xnm)
        target = tj.Cloud.create(y, yv, sites=ys, mask=ym, normal_mask=ynm)
        common = dict(n_iter=4, temp_init=temp_init, temp_final=1e-3, bend_final=1e-2)
        if name == "tpsn_rpm":
            res = tj.tpsn_rpm(source, target, beta_init=beta / 10, beta_final=beta, **common)
        elif name == "tps_rpm_then_tpsn":
            res = tj.tps_rpm_then_tpsn(source, target, beta=beta, **common)
        else:
            res = tj.tps_rpma(source, target, eps=beta * 20, **common)
        return res.warp(x[:5]), res.cost, res.normal_correspondence
    return stage


NORMAL_STAGES = ["tpsn_rpm", "tps_rpm_then_tpsn", "tps_rpma"]


@pytest.mark.parametrize("name", NORMAL_STAGES)
def test_normal_stages_jit_vmap_and_dtype(name, mode):
    stage = normal_stage(name)
    x, y = _clouds(mode)
    nrm = _normals(mode)
    eager = stage(x, y, *nrm)
    assert all(a.dtype == mode for a in eager)
    _close(jax.jit(stage)(x, y, *nrm), eager, mode, scale=10)
    xb, yb = _clouds(mode, b=2)
    temps = np.array([0.01, 0.03], mode)
    looped = jax.tree.map(lambda *a: jnp.stack(a),
                          *[stage(xb[i], yb[i], *nrm, temp_init=temps[i]) for i in range(2)])
    got = jax.vmap(lambda a, b, t: stage(a, b, *nrm, temp_init=t))(xb, yb, temps)
    _close(got, looped, mode, scale=10)


@pytest.mark.parametrize("name", NORMAL_STAGES)
def test_normal_stages_padding_is_invisible(name, mode):
    stage = normal_stage(name)
    x, y = _clouds(mode)
    xs, xu, ys, yv = _normals(mode)
    plain = stage(x, y, xs, xu, ys, yv)
    masks = (np.arange(17) < 14, np.arange(15) < 12, np.arange(8) < 6, np.arange(9) < 5)
    unit = np.zeros((1, 3), mode) + np.array([0, 0, 1], mode)
    padded = stage(_pad(x, 17), _pad(y, 15), _pad(xs, 8), np.concatenate([xu, unit, unit]),
                   _pad(ys, 9), np.concatenate([yv] + [unit] * 4), masks)
    assert np.all(np.asarray(padded[2])[6:] == 0) and np.all(np.asarray(padded[2])[:, 5:] == 0)
    _close(padded[0], plain[0], mode, scale=10)
    _close(padded[1], plain[1], mode, scale=10)
    _close(padded[2][:6, :5], plain[2], mode, scale=10)


@pytest.mark.parametrize("name", NORMAL_STAGES)
def test_normal_stage_gradients(name, x64):
    stage = normal_stage(name)
    x, y = _clouds(x64, n=9, m=8)
    xs, xu, ys, yv = _normals(x64, k=4, kk=4)
    fn = lambda x, xs, xu, yv, t, b: stage(x, y, xs, xu, ys, yv, temp_init=t, beta=b)[:2]
    check_grads(fn, (x, xs, xu, yv, 0.02, 1e-3), order=1, modes=["rev"], atol=1e-5, rtol=1e-5,
                eps=1e-6)


def test_fit_tpsn_gradients_and_padding(x64):
    x, y = _clouds(x64, m=14)
    xs, xu, _, _ = _normals(x64)
    rng = np.random.default_rng(3)
    v = xu + 0.2 * rng.normal(size=xu.shape)
    fn = lambda x, y, xs, xu, v, bend: tj.fit_tpsn(x, y, xs, xu, v, bend_coef=bend)(x[:4])
    check_grads(fn, (x, y, xs, xu, v, 0.01), order=1, modes=["rev"], atol=1e-5, rtol=1e-5,
                eps=1e-6)
    f = tj.fit_tpsn(_pad(x, 18), _pad(y, 18), _pad(xs, 9), np.concatenate([xu, np.eye(3)]),
                    _pad(v, 9), bend_coef=0.01, mask=np.arange(18) < 14,
                    normal_mask=np.arange(9) < 6)
    assert np.all(np.asarray(f.w_nd)[14:] == 0) and np.all(np.asarray(f.v_kd)[6:] == 0)
    _close(f(x[:4]), fn(x, y, xs, xu, v, 0.01), np.float64)


def test_normal_stages_do_not_recompile_for_new_values(mode):
    x, y = _clouds(mode)
    nrm = _normals(mode)
    for name in NORMAL_STAGES:
        normal_stage(name)(x, y, *nrm)
    tj.fit_tpsn(x, x, nrm[0], nrm[1], nrm[1], bend_coef=0.1, normal_coef=0.5)
    before = _TRACES[0]
    for name in NORMAL_STAGES:
        normal_stage(name)(x * 1.01, y, *nrm, temp_init=0.05, beta=3e-3)
    tj.fit_tpsn(x, x * 1.1, nrm[0], nrm[1], nrm[3][:1].repeat(6, 0), bend_coef=0.3,
                normal_coef=0.2)
    assert _TRACES[0] == before
