"""Fast paths equal the plain paths: the exp-domain Sinkhorn against the all-log-domain
one, the LU solve against NumPy, the select-loop permutation against LAPACK's, batched
registrations (``batch="sources"``, ``"product"``) against one ``tps_rpm_bij`` per pair,
and every matrix product of the registration at HIGHEST precision."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import tpsn_jax as tj
from tpsn_jax._src import anneal, assign, batch, linalg
from tpsn_jax._src.synthetic import perturbed_copy

SMALL = dict(n_iter=6, temp_init=0.01, temp_final=5e-4, bend_init=0.1, bend_final=1e-3)


def _demo_set(seed=0, sizes=(18, 23, 20), d=3):
    rng = np.random.default_rng(seed)
    return [rng.uniform(0, 0.3, size=(n, d)) + 0.5 for n in sizes]


def _test_cloud(demo, seed=1):
    y, _, _ = perturbed_copy(demo, outlier_frac=0.1, missing_frac=0.1, seed=seed)
    return y


def _rpm_params(d, dtype, **kw):
    """The internal cores' hyper-parameters: tps-rpm-bij's defaults with ``kw`` changed."""
    p = tj.Params.default("tps-rpm-bij", d, dtype).replace(**kw)
    return anneal.RPMParams(p.bend_init, p.bend_final, p.temp_init, p.temp_final, p.rot_coef,
                            p.outlier_prior, p.outlier_frac)


SMALL_PARAMS = {k: v for k, v in SMALL.items() if k != "n_iter"}
SMALL_COUNTS = dict(n_iter=SMALL["n_iter"], em_iter=1, sinkhorn_iters=10)


# ---- Sinkhorn: exp domain after one log sweep == every sweep in the log domain ------------

@pytest.mark.parametrize("n_iter", [1, 2, 10])
@pytest.mark.parametrize("temp", [0.05, 1e-6])
def test_exp_domain_sinkhorn_equals_log_domain(n_iter, temp):
    rng = np.random.default_rng(3)
    x, y = rng.uniform(size=(11, 2)), rng.uniform(size=(9, 2))
    y[:7] = x[:7] + rng.normal(scale=2e-3, size=(7, 2))
    log_p = -((x[:, None] - y[None]) ** 2).sum(-1) / (2 * temp)
    rp, cp = rng.uniform(0.05, 0.2, 11), rng.uniform(0.05, 0.2, 9)
    rm = np.arange(11) < 10
    cm = np.arange(9) != 4
    args = (rp, cp, 0.05, n_iter, rm, cm)
    with jax.enable_x64(True):
        fast = assign.outlier_sinkhorn_full(jnp.asarray(log_p), *map(jnp.asarray, args[:3]),
                                            n_iter, jnp.asarray(rm), jnp.asarray(cm))
        plain = assign.outlier_sinkhorn_log(jnp.asarray(log_p), *map(jnp.asarray, args[:3]),
                                            n_iter, jnp.asarray(rm), jnp.asarray(cm))
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)
    f32 = [jnp.asarray(a, jnp.float32) for a in (log_p, rp, cp)]
    fast32 = assign.outlier_sinkhorn_full(*f32, jnp.float32(0.05), n_iter, rm, cm)
    assert all(np.all(np.isfinite(np.asarray(a))) for a in fast32)
    np.testing.assert_allclose(fast32.corr_nm, plain.corr_nm, atol=2e-5)


def test_exp_domain_sinkhorn_gradients():
    rng = np.random.default_rng(4)
    with jax.enable_x64(True):
        log_p = jnp.asarray(rng.normal(size=(5, 4)))
        rm, cm = jnp.ones(5, bool), jnp.asarray([True, True, False, True])

        def corr(lp, frac):
            return assign.outlier_sinkhorn_full(lp, jnp.full(5, 0.1), jnp.full(4, 0.1), frac, 3,
                                                rm, cm).corr_nm
        check_grads(corr, (log_p, jnp.asarray(0.05)), order=1, modes=["rev"])
        g = jax.grad(lambda lp: jnp.sum(corr(lp, 0.05) ** 2))(log_p)
        g_log = jax.grad(lambda lp: jnp.sum(assign.outlier_sinkhorn_log(
            lp, jnp.full(5, 0.1), jnp.full(4, 0.1), 0.05, 3, rm, cm).corr_nm ** 2))(log_p)
        np.testing.assert_allclose(g, g_log, rtol=1e-9, atol=1e-12)
        assert np.all(np.asarray(g)[:, 2] == 0)


# ---- LU solve and the pivot permutation ------------------------------------------------------

@pytest.mark.parametrize("n", [1, 2, 5, 37])
def test_pivot_permutation_matches_lapack(n):
    rng = np.random.default_rng(n)
    a = jnp.asarray(rng.normal(size=(n, n)), jnp.float32)
    _, piv, perm = jax.lax.linalg.lu(a)
    np.testing.assert_array_equal(linalg.pivots_to_permutation(piv), perm)


def test_lu_solve_matches_numpy_and_differentiates():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(9, 9)) + 3 * np.eye(9)
    b = rng.normal(size=(9, 2))
    want = np.linalg.solve(a, b)
    with jax.enable_x64(True):
        got = jax.jit(linalg.lu_solve_square)(jnp.asarray(a), jnp.asarray(b))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        check_grads(linalg.lu_solve_square, (jnp.asarray(a), jnp.asarray(b)), order=1,
                    modes=["rev", "fwd"])
        batched = jax.vmap(linalg.lu_solve_square)(jnp.stack([a, a.T]), jnp.stack([b, b]))
        np.testing.assert_allclose(batched[1], np.linalg.solve(a.T, b), rtol=1e-12, atol=1e-12)


# ---- many sources onto one target == one tps_rpm_bij per pair -----------------------------

@pytest.mark.parametrize("d", [pytest.param(2, marks=pytest.mark.slow), 3])
def test_batch_of_sources_equals_one_registration_per_source_x64(d):
    demos = _demo_set(d=d)
    y = _test_cloud(demos[1])
    with jax.enable_x64(True):
        x, m, _ = tj.clouds.pad_clouds(demos, dtype=np.float64)
        res = tj.tps_rpm_bij(tj.Cloud.create(x, mask=m), y, batch="sources", **SMALL)
        assert res.batch_shape == (len(demos),)
        for k, demo in enumerate(demos):
            # the plain path on the padded cloud (one compile), and once unpadded
            want = tj.tps_rpm_bij(tj.Cloud.create(x[k], mask=m[k]), y, **SMALL)
            if k == 0:
                unpadded = tj.tps_rpm_bij(demo, y, **SMALL)
                np.testing.assert_allclose(unpadded.cost, want.cost, rtol=1e-9, atol=1e-12)
            got_f = jax.tree.map(lambda a: a[k], res.warp)
            np.testing.assert_allclose(got_f(jnp.asarray(demo)), want.warp(jnp.asarray(demo)),
                                       rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(res.cost[k], want.cost, rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(res.correspondence[k], want.correspondence, atol=1e-10)
            assert np.all(np.asarray(res.correspondence[k, len(demo):]) == 0)
            assert np.all(np.asarray(res.warp.w_nd[k, len(demo):]) == 0)
        # the internal demonstration bank (systems precomputed once) runs the same loop
        rpm = _rpm_params(d, np.float64, **SMALL_PARAMS)
        bank = batch.prepare_demos_core(jnp.asarray(x), jnp.asarray(m), rpm.rot_d)
        banked = jax.jit(lambda b, yy: batch.register_to_demos_core(
            b, yy, jnp.ones(len(yy), bool), rpm, **SMALL_COUNTS))(bank, jnp.asarray(y))
        np.testing.assert_allclose(banked.cost, res.cost, rtol=1e-8, atol=1e-12)
        for k, demo in enumerate(demos):
            got_f = jax.tree.map(lambda a: a[k], banked.f)
            want_f = jax.tree.map(lambda a: a[k], res.warp)
            np.testing.assert_allclose(got_f(jnp.asarray(demo)), want_f(jnp.asarray(demo)),
                                       rtol=1e-9, atol=1e-10)
    assert int(np.argmin(res.total_cost)) == 1


def test_product_batch_equals_batches_of_sources_float32():
    demos = _demo_set(seed=2, sizes=(15, 19))
    tests = [_test_cloud(demos[0], seed=3), _test_cloud(demos[1], seed=4)[:-2]]
    x, m, _ = tj.clouds.pad_clouds(demos)
    y, ym, _ = tj.clouds.pad_clouds(tests)
    x, y = x.astype(np.float32), y.astype(np.float32)
    sources = tj.Cloud.create(x, mask=m)
    many = tj.tps_rpm_bij(sources, tj.Cloud.create(y, mask=ym), batch="product", **SMALL)
    # axes (sources, targets)
    assert many.batch_shape == (2, 2)
    assert many.cost.shape == (2, 2, 6) and many.cost.dtype == jnp.float32
    for b in range(len(tests)):
        one = tj.tps_rpm_bij(sources, tj.Cloud.create(y[b], mask=ym[b]), batch="sources",
                             **SMALL)
        np.testing.assert_allclose(many.cost[:, b], one.cost, rtol=2e-4, atol=1e-7)
    plain = tj.tps_rpm_bij(tj.Cloud.create(x[1], mask=m[1]), tj.Cloud.create(y[1], mask=ym[1]),
                           **SMALL)
    got = jax.tree.map(lambda a: a[1, 1], many.warp)(x[1])
    np.testing.assert_allclose(got, plain.warp(x[1]), atol=2e-5)


def test_batched_registration_rejects_bad_input():
    x, m, _ = tj.clouds.pad_clouds(_demo_set())
    y = _test_cloud(_demo_set()[0])
    with pytest.raises(ValueError, match=r"\(b, n, d\)"):
        tj.tps_rpm_bij(tj.Cloud.create(x[0]), y, batch="sources")
    with pytest.raises(ValueError, match="mask must have shape"):
        tj.tps_rpm_bij(tj.Cloud.create(x, mask=m[:, :-1]), y, batch="sources")
    bad = m.copy()
    bad[1] = False
    with pytest.raises(ValueError, match="all False"):
        tj.tps_rpm_bij(tj.Cloud.create(x, mask=bad), y, batch="sources")
    with pytest.raises(ValueError, match="3-D"):
        tj.tps_rpm_bij(tj.Cloud.create(x, mask=m), y[:, :2], batch="sources")
    with pytest.raises(ValueError, match="target must be"):
        tj.tps_rpm_bij(tj.Cloud.create(x, mask=m), x[0], batch="product")
    with pytest.raises(ValueError, match="batch must be"):
        tj.tps_rpm_bij(tj.Cloud.create(x, mask=m), y, batch="demos")
    with pytest.raises(ValueError, match="size"):
        tj.clouds.pad_clouds(_demo_set(), size=4)
    assert tj.clouds.bucket_size(150) == 192 and tj.clouds.bucket_size(1) == 8


# ---- HIGHEST precision on every product of the registration --------------------------------

def _dot_precisions(jaxpr):
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn.params["precision"])
        for v in eqn.params.values():
            for j in (v if isinstance(v, (tuple, list)) else [v]):
                if hasattr(j, "jaxpr") and hasattr(j.jaxpr, "eqns"):
                    out.extend(_dot_precisions(j.jaxpr))
                elif hasattr(j, "eqns"):
                    out.extend(_dot_precisions(j))
    return out


def test_every_registration_matmul_requests_highest_precision():
    demos = _demo_set(sizes=(12, 10))
    x, m, _ = tj.clouds.pad_clouds(demos)
    y = jnp.asarray(_test_cloud(demos[0]), jnp.float32)
    # traced inputs: the public call goes straight to the traceable core
    jaxpr = jax.make_jaxpr(lambda xx, mm, yy: tj.tps_rpm_bij(
        tj.Cloud.create(xx, mask=mm), yy, batch="sources", n_iter=3, sinkhorn_iters=4))(
        jnp.asarray(x, jnp.float32), jnp.asarray(m), y)
    # and the internal demonstration bank's loop
    rpm = _rpm_params(3, np.float32)
    bank = batch.prepare_demos_core(jnp.asarray(x, jnp.float32), jnp.asarray(m), rpm.rot_d)
    bank_jaxpr = jax.make_jaxpr(lambda b, yy: batch.register_to_demos_core(
        b, yy, jnp.ones(len(yy), bool), rpm, n_iter=3, em_iter=1, sinkhorn_iters=4))(bank, y)
    for jp in (jaxpr, bank_jaxpr):
        precisions = _dot_precisions(jp.jaxpr)
        assert len(precisions) > 5
        highest = jax.lax.Precision.HIGHEST
        for p in precisions:
            assert p is not None and all(q == highest for q in p), p


def test_uniform_weight_batch_equals_the_plain_uniform_loop_x64():
    demos = _demo_set(seed=5, sizes=(16, 21))
    y = _test_cloud(demos[0], seed=6)
    with jax.enable_x64(True):
        x, m, _ = tj.clouds.pad_clouds(demos, dtype=np.float64)
        res = tj.tps_rpm_bij(tj.Cloud.create(x, mask=m), y, batch="sources",
                             uniform_weights=True, **SMALL)
        config = tj.Config(method="tps-rpm-bij", n_iter=SMALL["n_iter"], normalize=False,
                           uniform_weights=True)
        params = tj.Params.default("tps-rpm-bij", 3, np.float64).replace(**SMALL_PARAMS)
        plain_loop = jax.jit(lambda a, am: tj.solve(tj.Cloud.create(a, mask=am),
                                                    tj.Cloud.create(y), config, params))
        # the internal uniform-weight bank: per-iteration fit projections precomputed
        rpm = _rpm_params(3, np.float64, **SMALL_PARAMS)
        bends_t = linalg.loglinspace(rpm.bend_init, rpm.bend_final, SMALL["n_iter"])
        bank = batch.prepare_demos_core(jnp.asarray(x), jnp.asarray(m), rpm.rot_d, bends_t)
        banked = jax.jit(lambda b, yy: batch.register_to_demos_core(
            b, yy, jnp.ones(len(yy), bool), rpm, **SMALL_COUNTS))(bank, jnp.asarray(y))
        for k in range(len(demos)):
            plain = plain_loop(jnp.asarray(x[k]), jnp.asarray(m[k]))
            for got_warp, cost in ((res.warp, res.cost), (banked.f, banked.cost)):
                got = jax.tree.map(lambda a: a[k], got_warp)
                np.testing.assert_allclose(got(jnp.asarray(x[k])),
                                           plain.warp(jnp.asarray(x[k])), rtol=1e-9, atol=1e-10)
                np.testing.assert_allclose(cost[k], plain.cost, rtol=1e-8, atol=1e-12)
                assert np.all(np.asarray(got_warp.w_nd[k, len(demos[k]):]) == 0)


def test_a_demonstration_onto_itself_through_the_uniform_fit_maps_in_float32():
    """Each demonstration registered onto itself through the uniform-weight bank (its fit maps
    ``G_t y + h_t``, float32, clouds 1-2 m from the origin) lands where the per-iteration solve
    does, to 1e-4 of the extent (9e-6 to 5.5e-5 here; before the maps were applied to centred
    targets, 8e-5 to 5.4e-4), and both stay as close to the identity as the exact-weight lfd
    path (0.6-0.9 % of the extent: the soft assignment's shrinkage at lfd's final
    temperature, not a fault of the maps)."""
    demos = [d + np.array([1.5, -1.0, 0.7]) for d in _demo_set(seed=3, sizes=(60, 45, 52))]
    x, m, _ = tj.clouds.pad_clouds(demos, dtype=np.float32)
    rpm = _rpm_params(3, np.float32)
    bends_t = linalg.loglinspace(rpm.bend_init, rpm.bend_final, 20)
    bank = batch.prepare_demos_core(jnp.asarray(x), jnp.asarray(m), rpm.rot_d, bends_t)
    run = jax.jit(lambda b, y, ym: batch.register_to_demos_core(
        b, y, ym, rpm, n_iter=20, em_iter=1, sinkhorn_iters=10))
    for k in range(len(demos)):
        pts = x[k][m[k]]
        ext = float(np.max(np.ptp(pts, axis=0)))
        banked = jax.tree.map(lambda a: a[k], run(bank, jnp.asarray(x[k]), jnp.asarray(m[k])).f)
        got = np.asarray(banked(jnp.asarray(pts)))
        solved = np.asarray(tj.tps_rpm_bij(pts, pts, uniform_weights=True).transform(pts))
        exact = np.asarray(tj.tps_rpm_bij(pts, pts).transform(pts))
        assert np.max(np.abs(got - solved)) <= 1e-4 * ext
        assert np.max(np.abs(got - pts)) <= 1.2 * np.max(np.abs(exact - pts)) + 1e-4 * ext
        assert np.max(np.abs(exact - pts)) <= 1.2e-2 * ext
