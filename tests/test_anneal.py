import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import tpsn_jax as tj
import reference
from tpsn_jax._src import synthetic


def _scene(seed=0, n=150, outlier_frac=0.0, missing_frac=0.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.3, size=(n, 3)) + [0.5, -0.15, 0.7]
    y, index, truth = synthetic.perturbed_copy(x, outlier_frac=outlier_frac,
                                               missing_frac=missing_frac, seed=seed)
    return x, y, index, truth


@pytest.mark.parametrize("bidirectional", [False, True])
def test_float64_reproduces_the_reference_algorithm(bidirectional):
    x, y, _, _ = _scene(outlier_frac=0.1, missing_frac=0.1)
    ref = reference.tps_rpm_reference(x, y, bidirectional=bidirectional)
    fn = tj.tps_rpm_bij if bidirectional else tj.tps_rpm
    with jax.enable_x64(True):
        res = fn(x, y)
        warped = np.asarray(res.warp(jnp.asarray(x)))
        np.testing.assert_allclose(warped, reference.tps_eval(x, x, *ref["f"]), atol=1e-6)
        np.testing.assert_allclose(res.correspondence, ref["corr"], atol=1e-6)
        np.testing.assert_allclose(res.cost, ref["cost"], rtol=1e-5, atol=1e-10)
        if bidirectional:
            np.testing.assert_allclose(res.inverse(jnp.asarray(y)),
                                       reference.tps_eval(y, y, *ref["g"]), atol=1e-6)


def test_em_iterations_and_short_schedules_match_the_reference():
    x, y, _, _ = _scene(n=60)
    kw = dict(n_iter=4, em_iter=3, bend_init=0.05, bend_final=1e-3, temp_init=5e-3,
              temp_final=5e-4, outlier_prior=0.05, outlier_frac=0.05, sinkhorn_iters=7)
    ref = reference.tps_rpm_reference(x, y, bidirectional=True, rot=(1e-3, 1e-3, 1e-2), **kw)
    with jax.enable_x64(True):
        res = tj.tps_rpm_bij(x, y, rot_coef=(1e-3, 1e-3, 1e-2), **kw)
        np.testing.assert_allclose(res.warp(jnp.asarray(x)),
                                   reference.tps_eval(x, x, *ref["f"]), atol=1e-8)


def test_float32_agrees_with_float64_on_metre_scale_clouds():
    x, y, _, _ = _scene(outlier_frac=0.1, missing_frac=0.1)
    res32 = tj.tps_rpm_bij(x.astype(np.float32), y.astype(np.float32))
    with jax.enable_x64(True):
        res64 = tj.tps_rpm_bij(x, y)
        w64 = np.asarray(res64.warp(jnp.asarray(x)))
    w32 = np.asarray(res32.warp(x.astype(np.float32)))
    extent = np.max(x.max(0) - x.min(0))
    assert np.max(np.abs(w32 - w64)) / extent < 1e-4


@pytest.mark.parametrize("outlier_frac, missing_frac", [(0.0, 0.0), (0.1, 0.0), (0.0, 0.1)])
def test_recovers_a_known_smooth_warp(outlier_frac, missing_frac):
    x, y, _, truth = _scene(outlier_frac=outlier_frac, missing_frac=missing_frac)
    res = tj.tps_rpm_bij(x.astype(np.float32), y.astype(np.float32))
    rmse = np.sqrt(np.mean(np.sum((np.asarray(res.warp(x.astype(np.float32))) - truth) ** 2,
                                  1)))
    spacing = np.median(cKDTree(x).query(x, k=2)[0][:, 1])
    initial = np.sqrt(np.mean(np.sum((x - truth) ** 2, 1)))
    assert rmse < spacing / 3, (rmse, spacing)
    assert rmse < initial / 3


def test_result_is_invariant_to_permutations_of_either_cloud():
    x, y, _, _ = _scene(n=80, outlier_frac=0.1)
    px, py = np.random.default_rng(5).permutation(len(x)), np.random.default_rng(6).permutation(len(y))
    with jax.enable_x64(True):
        a = tj.tps_rpm_bij(x, y)
        b = tj.tps_rpm_bij(x[px], y[py])
        np.testing.assert_allclose(b.warp(jnp.asarray(x)), a.warp(jnp.asarray(x)), atol=1e-9)
        np.testing.assert_allclose(b.correspondence, np.asarray(a.correspondence)[px][:, py],
                                   atol=1e-10)
        np.testing.assert_allclose(b.cost, a.cost, rtol=1e-8, atol=1e-14)


def test_trace_records_the_schedules():
    x, y, _, _ = _scene(n=40)
    res = tj.tps_rpm(x, y, n_iter=6, bend_init=1.0, bend_final=1e-2, temp_init=1e-2,
                     temp_final=1e-4)
    np.testing.assert_allclose(res.trace.temp, np.geomspace(1e-2, 1e-4, 6), rtol=1e-5)
    np.testing.assert_allclose(res.trace.bend, np.geomspace(1.0, 1e-2, 6), rtol=1e-5)
    assert res.trace.cost.shape == (6, 3) and res.inverse is None
    np.testing.assert_allclose(res.trace.cost[-1], res.cost)
    assert np.all(np.isfinite(res.trace.sinkhorn_error))
    one = tj.tps_rpm(x, y, n_iter=1, bend_final=1e-2, temp_final=1e-3)
    np.testing.assert_allclose(one.trace.temp, [1e-3], rtol=1e-6)


def test_two_dimensional_clouds():
    rng = np.random.default_rng(3)
    x = rng.uniform(size=(50, 2))
    y = x @ np.array([[1.1, 0.1], [-0.1, 0.9]]) + 0.05 * np.sin(4 * x)
    res = tj.tps_rpm_bij(x, y, temp_init=0.05, temp_final=1e-4)
    assert res.cost.shape == (6,)
    assert np.sqrt(np.mean(np.sum((np.asarray(res.warp(x.astype(np.float32))) - y) ** 2,
                                  1))) < 0.02


@pytest.mark.parametrize("bidirectional", [False, True])
def test_unit_box_result_is_the_same_in_millimetres_and_metres(bidirectional):
    """normalize=True: the unit box of the union, hyper-parameters in unit-box units, so
    the registration of a cloud pair is the same whatever the length unit."""
    x, y, _, _ = _scene(n=60, outlier_frac=0.1)
    fn = tj.tps_rpm_bij if bidirectional else tj.tps_rpm
    kw = dict(normalize=True, n_iter=8, temp_init=0.1, temp_final=1e-3)
    with jax.enable_x64(True):
        metres = fn(x, y, **kw)
        mm = fn(1000.0 * x, 1000.0 * y, **kw)
        assert metres.normalized and mm.normalized
        np.testing.assert_allclose(np.asarray(mm.warp(jnp.asarray(1000.0 * x))) / 1000.0,
                                   metres.warp(jnp.asarray(x)), rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(mm.jacobian(1000.0 * x[:5]), metres.jacobian(x[:5]),
                                   rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(mm.correspondence, metres.correspondence, atol=1e-10)
        if bidirectional:
            np.testing.assert_allclose(np.asarray(mm.inverse(jnp.asarray(1000.0 * y))) / 1000.0,
                                       metres.inverse(jnp.asarray(y)), rtol=1e-9, atol=1e-11)
        # and the metre result registers in the box, not in metres: the lfd defaults in
        # metres (temp_final 1e-3 m^2 is 32 mm wide) give another correspondence
        plain = fn(x, y, n_iter=8, temp_init=0.1, temp_final=1e-3)
        assert not plain.normalized
        assert not np.allclose(plain.correspondence, metres.correspondence, atol=1e-3)


@pytest.mark.parametrize("kwargs, match", [
    (dict(n_iter=0), "n_iter"),
    (dict(em_iter=1.5), "em_iter"),
    (dict(temp_init=1e-5, temp_final=1e-3), "temp_init must be >= temp_final"),
    (dict(bend_final=-1.0), "bend_final"),
    (dict(outlier_prior=0.0), "outlier_prior"),
    (dict(mask=np.ones(3, bool)), "mask"),  # a source cloud mask of the wrong length
    (dict(rot_coef=(1.0, 1.0)), "rot_coef"),
    (dict(log_prior=np.zeros((2, 2))), "log_prior"),
    (dict(x_mask=np.ones(10, bool)), "x_mask"),  # the removed keyword: masks are in the Cloud
])
def test_bad_input(kwargs, match):
    x = np.random.default_rng(0).uniform(size=(10, 3))
    kwargs = dict(kwargs)
    # (a mask of the wrong length is refused by Cloud.create itself, naming the field)
    with pytest.raises((ValueError, TypeError), match=match):
        source = tj.Cloud.create(x, mask=kwargs.pop("mask")) if "mask" in kwargs else x
        tj.tps_rpm_bij(source, x, **kwargs)
