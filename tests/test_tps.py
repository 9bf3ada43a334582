import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RBFInterpolator
from scipy.spatial.distance import cdist

import tpsn_jax as tj
import reference
from conftest import uniform_cloud


@pytest.mark.parametrize("d, kernel", [(2, "thin_plate_spline"), (3, "linear")])
def test_fit_matches_scipy_in_float64(d, kernel, rng):
    x, y, p = rng.normal(size=(12, d)), rng.normal(size=(12, d)), rng.normal(size=(5, d))
    wt, bend = rng.uniform(0.5, 1.0, size=12), 0.1
    ref = RBFInterpolator(x, y, kernel=kernel, smoothing=bend / wt, degree=1)(p)
    with jax.enable_x64(True):
        got = tj.fit_tps(x, y, bend_coef=bend, weights=wt)(jnp.asarray(p))
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("rot", ["scalar", "per_axis"])
def test_fit_with_rotation_matches_numpy_kkt(d, rot, rng):
    x = uniform_cloud(rng, 25, d)
    y = x + 0.05 * rng.normal(size=x.shape)
    wt = rng.uniform(0.2, 1.0, 25) / 25
    rot_coef = 0.02 if rot == "scalar" else np.array([1e-4, 1e-4, 1e-1])[:d]
    p = uniform_cloud(rng, 6, d)
    for solve in (reference.tps_fit_kkt, reference.tps_fit_nullspace):
        w, lin, tr = solve(x, y, 1e-3, rot_coef, wt)
        with jax.enable_x64(True):
            f = tj.fit_tps(x, y, bend_coef=1e-3, rot_coef=rot_coef, weights=wt)
            np.testing.assert_allclose(f(jnp.asarray(p)), reference.tps_eval(p, x, w, lin, tr),
                                       rtol=1e-8, atol=1e-9)
            np.testing.assert_allclose(f.aff_Dd[1:], lin, rtol=1e-7, atol=1e-8)
            np.testing.assert_allclose(f.w_nd, w, rtol=1e-6, atol=1e-8)
            np.testing.assert_allclose(f.bending_energy(), np.sum(w * (reference.tps_kernel(
                cdist(x, x), d) @ w)), rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_affine_map_is_recovered_exactly(d, rng):
    x = uniform_cloud(rng, 20, d)
    lin = np.eye(d) + 0.3 * rng.normal(size=(d, d))
    y = x @ lin.T + rng.normal(size=d)
    p = uniform_cloud(rng, 7, d, size=0.6)
    with jax.enable_x64(True):
        f = tj.fit_tps(x, y, bend_coef=0.5)
        np.testing.assert_allclose(f(jnp.asarray(p)), p @ lin.T + (y - x @ lin.T)[0], atol=1e-10)
        np.testing.assert_allclose(f.w_nd, 0.0, atol=1e-10)
        np.testing.assert_allclose(f.linear, lin, atol=1e-10)
    f32 = tj.fit_tps(x.astype(np.float32), y.astype(np.float32), bend_coef=0.5)
    np.testing.assert_allclose(f32(p.astype(np.float32)), p @ lin.T + (y - x @ lin.T)[0],
                               atol=2e-5)


@pytest.mark.parametrize("d", [2, 3])
def test_interpolates_as_bend_goes_to_zero(d, rng):
    x = uniform_cloud(rng, 30, d)
    y = x + 0.03 * rng.normal(size=x.shape)
    with jax.enable_x64(True):
        errs = [float(jnp.max(jnp.abs(tj.fit_tps(x, y, bend_coef=b)(jnp.asarray(x)) - y)))
                for b in (1e-2, 1e-4, 1e-6, 1e-9, 1e-12)]
    assert errs[-1] < 1e-8
    assert all(a > b for a, b in zip(errs, errs[1:]))


@pytest.mark.parametrize("d", [2, 3])
def test_jacobian_matches_jacfwd_and_finite_differences(d, rng):
    x = uniform_cloud(rng, 15, d)
    y = x + 0.05 * rng.normal(size=x.shape)
    p = uniform_cloud(rng, 4, d)
    with jax.enable_x64(True):
        f = tj.fit_tps(x, y, bend_coef=1e-3, rot_coef=0.01)
        jac = f.jacobian(jnp.asarray(p))
        assert jac.shape == (4, d, d)
        auto = jax.vmap(jax.jacfwd(lambda q: f(q[None])[0]))(jnp.asarray(p))
        np.testing.assert_allclose(jac, auto, rtol=1e-10, atol=1e-12)
        h = 1e-6
        for a in range(d):
            e = np.zeros(d)
            e[a] = h
            fd = (np.asarray(f(jnp.asarray(p + e))) - np.asarray(f(jnp.asarray(p - e)))) / (2 * h)
            np.testing.assert_allclose(jac[:, :, a], fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("rot_coef", [0.0, 0.05])
def test_zero_weight_and_mask_remove_a_point_exactly(rot_coef, rng):
    x = uniform_cloud(rng, 20, 3)
    y = x + 0.05 * rng.normal(size=x.shape)
    keep = np.ones(20, bool)
    keep[[3, 11]] = False
    wt = np.where(keep, 1.0, 0.0)
    p = uniform_cloud(rng, 5, 3)
    with jax.enable_x64(True):
        sub = tj.fit_tps(x[keep], y[keep], bend_coef=1e-2, rot_coef=rot_coef)(jnp.asarray(p))
        by_w = tj.fit_tps(x, y, bend_coef=1e-2, rot_coef=rot_coef, weights=wt)
        by_m = tj.fit_tps(x, y, bend_coef=1e-2, rot_coef=rot_coef, mask=keep)
        for f in (by_w, by_m):
            np.testing.assert_allclose(f(jnp.asarray(p)), sub, rtol=1e-10, atol=1e-11)
            assert np.all(np.asarray(f.w_nd)[~keep] == 0.0)


def test_far_from_origin_float32_stays_accurate(rng):
    # clouds 50 m from the origin: the centred affine block keeps float32 accurate
    x = uniform_cloud(rng, 40, 3) + 50.0
    y = x + 0.02 * np.sin(5 * x[:, [1, 2, 0]])
    w, lin, tr = reference.tps_fit_kkt(x - 50, y - 50, 1e-3, 0.0, np.ones(40))
    got = tj.fit_tps(x.astype(np.float32), y.astype(np.float32), bend_coef=1e-3)
    want = reference.tps_eval(x - 50, x - 50, w, lin, tr) + 50
    np.testing.assert_allclose(got(x.astype(np.float32)), want, atol=5e-4)


def test_degenerate_clouds_stay_finite(rng):
    flat = uniform_cloud(rng, 20, 3)
    flat[:, 2] = 0.7  # coplanar table points
    dup = np.concatenate([flat[:10], flat[:10]])
    dup[:10, 2] += 0.05 * rng.uniform(size=10)
    for x in (flat, dup):
        y = x + 0.01 * rng.normal(size=x.shape)
        f = tj.fit_tps(x, y, bend_coef=1e-3, rot_coef=(1e-4, 1e-4, 1e-1))
        out = np.asarray(f(x + 0.1))
        assert np.all(np.isfinite(out)) and np.all(np.isfinite(np.asarray(f.w_nd)))
    # a coplanar cloud maps the normal axis by the identity (plus the fitted offset)
    f = tj.fit_tps(flat, flat + [0.0, 0.0, 0.02], bend_coef=1e-3)
    np.testing.assert_allclose(f.linear, np.eye(3), atol=1e-4)


def test_inputs_are_not_modified(rng):
    x = uniform_cloud(rng, 10, 3)
    y = x + 0.01
    wt = np.ones(10)
    mask = np.ones(10, bool)
    copies = [a.copy() for a in (x, y, wt, mask)]
    tj.fit_tps(x, y, bend_coef=0.1, weights=wt, mask=mask)
    for a, b in zip((x, y, wt, mask), copies):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kwargs, match", [
    (dict(x=np.zeros((5, 4)), y=np.zeros((5, 4)), bend_coef=0.1), "x must be"),
    (dict(x=np.zeros((5, 3)), y=np.zeros((6, 3)), bend_coef=0.1), "y must have one row"),
    (dict(x=np.zeros((5, 3)), y=np.zeros((5, 2)), bend_coef=0.1), "same dimension"),
    (dict(x=np.zeros((5, 3)), y=np.zeros((5, 3)), bend_coef=-1.0), "bend_coef"),
    (dict(x=np.full((5, 3), np.nan), y=np.zeros((5, 3)), bend_coef=0.1), "x contains NaN"),
    (dict(x=np.zeros((5, 3)), y=np.zeros((5, 3)), bend_coef=0.1, mask=np.zeros(5, bool)), "mask"),
    (dict(x=np.zeros((5, 3)), y=np.zeros((5, 3)), bend_coef=0.1, weights=np.ones(4)), "weights"),
    (dict(x=np.zeros((5, 3)), y=np.zeros((5, 3)), bend_coef=0.1, rot_coef=[1.0, 2.0]), "rot_coef"),
])
def test_bad_input_is_rejected_with_the_argument_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tj.fit_tps(kwargs.pop("x"), kwargs.pop("y"), **kwargs)


@pytest.mark.parametrize("bend", [1e-2, 1e-4])
def test_uniform_fit_map_is_accurate_in_float32_on_targets_far_from_the_origin(bend, rng):
    """The uniform-weight fit map ``G y + h`` (the bank's and the fused kernels' M-step) in
    float32 against the float64 solve, targets 2.6 length units from the origin: at a small
    bend ``G`` has entries ~30, which must not multiply the targets' common offset (applied
    to the raw targets the error was 6e-5 at bend 1e-4, 50x the float32 solve's, and the
    anneal amplified it into a different result)."""
    from tpsn_jax._src import tps

    n, d = 120, 3
    x = rng.uniform(0, 0.3, (n, d))
    y = x + 0.02 * rng.normal(size=x.shape) + np.array([2.0, -1.5, 0.8])
    mask = np.ones(n, bool)
    mask[-7:] = False
    y[~mask] = 0.0
    wt, rot = mask / mask.sum(), np.full(d, 1e-4)
    with jax.enable_x64(True):
        s64 = tps.prepare_tps_system(jnp.asarray(x), jnp.asarray(mask), jnp.asarray(rot))
        w, a = tps.solve_tps_system(s64, jnp.asarray(y), jnp.asarray(wt), jnp.asarray(bend))
        ref = np.asarray(tps.ThinPlateSpline(jnp.asarray(x), w, a)(jnp.asarray(x)))
    x32 = jnp.asarray(x, jnp.float32)
    s32 = tps.prepare_tps_system(x32, jnp.asarray(mask), jnp.asarray(rot, jnp.float32))
    proj = tps.tps_projection(s32, jnp.asarray(wt, jnp.float32), jnp.asarray(bend, jnp.float32))
    w, a = tps.apply_projection(s32, proj, jnp.asarray(y, jnp.float32))
    got = np.asarray(tps.ThinPlateSpline(x32, w, a)(x32))
    assert np.max(np.abs(got - ref)[mask]) <= 1e-5
