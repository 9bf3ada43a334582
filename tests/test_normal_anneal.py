import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
import reference


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def sheared_table(seed=0, side=8, shear=(0.4, 0.3)):
    """Points on a flat table; the warp shears space along z, so the points do not move
    but their normals tilt: point positions cannot reveal the warp, normals can."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.linspace(0, 0.3, side), np.linspace(0, 0.3, side)), -1)
    g = g.reshape(-1, 2) + 0.5 + rng.uniform(-0.005, 0.005, (side * side, 2))
    x = np.c_[g, np.full(len(g), 0.7)]
    lin = np.array([[1.0, 0.0, shear[0]], [0.0, 1.0, shear[1]], [0.0, 0.0, 1.0]])
    warp = lambda p: (p - [0, 0, 0.7]) @ lin.T + [0, 0, 0.7]
    y = warp(x)[rng.permutation(len(x))]
    u = np.tile([[0.0, 0.0, 1.0]], (len(x), 1))
    v = _unit(u @ lin.T)
    return x, y, u, v, warp


def _normal_error_deg(f, sites, u, v):
    ju = np.asarray(f.transform_normals(sites, u, normalize=True)) if hasattr(
        f, "transform_normals") else _unit(np.einsum("kga,ka->kg", np.asarray(f.jacobian(sites)), u))
    return np.degrees(np.arccos(np.clip(np.sum(ju * v, axis=1), -1, 1))).mean()


def test_tpsn_rpm_recovers_a_shear_that_points_cannot_reveal():
    x, y, u, v, warp = sheared_table()
    args = [a.astype(np.float32) for a in (x, y, x, u, y, v)]
    rpm = tj.tps_rpm(args[0], args[1])
    tpsn = tj.tpsn_rpm(*args, beta_init=1e-3, beta_final=1e-1)
    err_rpm = _normal_error_deg(rpm.f, args[0], args[3], v)
    err_tpsn = _normal_error_deg(tpsn.f, args[0], args[3], v)
    assert err_rpm > 20.0  # TPS-RPM keeps the table's normals vertical
    assert err_tpsn < 1.0 and err_tpsn < err_rpm / 20
    np.testing.assert_allclose(np.asarray(tpsn.f(args[0])), warp(x), atol=2e-3)
    assert isinstance(tpsn.f, tj.TPSNSpline) and tpsn.normal_corr.shape == (64, 64)
    assert tpsn.trace.cost.shape == (20, 4)
    np.testing.assert_allclose(np.asarray(tpsn.trace.beta)[[0, -1]], [1e-3, 1e-1], rtol=1e-5)


def test_tpsn_rpm_float64_matches_an_independent_numpy_implementation():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 0.3, (30, 3)) + 0.5
    y = x + 0.02 * np.sin(6 * x[:, [1, 2, 0]]) + 0.01
    xs, xu = x[:12], _unit(rng.normal(size=(12, 3)))
    ys, yv = y[:12] + 0.003, _unit(xu + 0.1 * rng.normal(size=(12, 3)))
    kw = dict(n_iter=6, bend_init=0.05, bend_final=1e-3, temp_init=1e-2, temp_final=1e-3,
              normal_temp_init=0.5, normal_temp_final=0.1, beta_init=1e-4, beta_final=1e-2)
    ref = reference.tpsn_rpm_reference(x, y, xs, xu, ys, yv, **kw)
    p = rng.uniform(0, 0.3, (6, 3)) + 0.5
    with jax.enable_x64(True):
        res = tj.tpsn_rpm(x, y, xs, xu, ys, yv, rot_coef=0.0, **kw)
        np.testing.assert_allclose(res.f(jnp.asarray(p)), ref["evaluate"](p), atol=1e-8)
        np.testing.assert_allclose(res.f.jacobian(jnp.asarray(p)), ref["jacobian"](p), atol=1e-6)
        np.testing.assert_allclose(res.corr, ref["corr"], atol=1e-8)
        np.testing.assert_allclose(res.normal_corr, ref["normal_corr"], atol=1e-8)


def test_sign_invariant_option_ignores_the_sign_of_target_normals():
    x, y, u, v, _ = sheared_table(side=6)
    flip = np.where(np.arange(len(v)) % 3 == 0, -1.0, 1.0)[:, None]
    kw = dict(sign_invariant=True, n_iter=8)
    with jax.enable_x64(True):
        a = tj.tpsn_rpm(x, y, x, u, y, v, **kw)
        b = tj.tpsn_rpm(x, y, x, u, y, v * flip, **kw)
        np.testing.assert_allclose(b.f(jnp.asarray(x)), a.f(jnp.asarray(x)), atol=1e-10)
        np.testing.assert_allclose(b.normal_corr, a.normal_corr, atol=1e-12)
        c = tj.tpsn_rpm(x, y, x, u, y, v * flip, n_iter=8)  # oriented default sees the flips
        assert not np.allclose(c.normal_corr, a.normal_corr, atol=1e-3)


def test_tps_rpm_then_tpsn_reuses_the_point_correspondences():
    x, y, u, v, _ = sheared_table(side=6)
    with jax.enable_x64(True):
        res = tj.tps_rpm_then_tpsn(x, y, x, u, y, v, n_iter=10, beta=1e-2)
        rpm = tj.tps_rpm(x, y, n_iter=10)
        np.testing.assert_allclose(res.corr, rpm.corr, atol=1e-12)
        np.testing.assert_allclose(res.normal_corr, rpm.corr, atol=1e-12)  # sites == points
        assert isinstance(res.f, tj.TPSNSpline) and res.cost.shape == (4,)


def test_tps_rpma_registers_the_augmented_clouds():
    x, y, u, v, _ = sheared_table(side=6)
    with jax.enable_x64(True):
        res = tj.tps_rpma(x, y, x, u, y, v, eps=0.03, n_iter=10)
        aug_x = np.concatenate([x, x + 0.03 * u])
        aug_y = np.concatenate([y, y + 0.03 * v])
        plain = tj.tps_rpm(aug_x, aug_y, n_iter=10)
        np.testing.assert_allclose(res.f(jnp.asarray(x)), plain.f(jnp.asarray(x)), atol=1e-12)
        np.testing.assert_allclose(res.corr, np.asarray(plain.corr)[:36, :36], atol=1e-14)
        np.testing.assert_allclose(res.normal_corr, np.asarray(plain.corr)[36:, 36:], atol=1e-14)
        assert res.f.ctrl_nd.shape == (72, 3)


@pytest.mark.parametrize("fn, kwargs, match", [
    (tj.tpsn_rpm, dict(beta_init=1.0, beta_final=0.1), "beta_init must be <="),
    (tj.tpsn_rpm, dict(normal_temp_init=0.01, normal_temp_final=0.1), "normal_temp_init"),
    (tj.tpsn_rpm, dict(normal_outlier_frac=0.0), "normal_outlier_frac"),
    (tj.tps_rpma, dict(eps=0.0), "eps"),
    (tj.tps_rpm_then_tpsn, dict(beta=-1.0), "beta"),
    (tj.tpsn_rpm, dict(x_normal_mask=np.ones(3, bool)), "x_normal_mask"),
])
def test_bad_input(fn, kwargs, match):
    x, y, u, v, _ = sheared_table(side=4)
    if fn is tj.tps_rpma and "eps" not in kwargs:
        kwargs["eps"] = 0.01
    with pytest.raises(ValueError, match=match):
        fn(x, y, x, u, y, v, **kwargs)


def test_normals_must_match_sites():
    x, y, u, v, _ = sheared_table(side=4)
    with pytest.raises(ValueError, match="x_normals must have shape"):
        tj.tpsn_rpm(x, y, x, u[:5], y, v)
    with pytest.raises(ValueError, match="y_sites must be"):
        tj.tpsn_rpm(x, y, x, u, y[:, :2], v)
