import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
import reference
from conftest import uniform_cloud


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _problem(rng, d, n=14, k=6, on_points=False):
    x = uniform_cloud(rng, n, d)
    y = x + 0.03 * rng.normal(size=x.shape)
    s = x[:k].copy() if on_points else uniform_cloud(rng, k, d)
    u = _unit(rng.normal(size=(k, d)))
    v = _unit(u + 0.3 * rng.normal(size=(k, d)))
    return x, y, s, u, v


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("on_points", [True, False])
def test_fit_matches_independent_numpy_solve(d, on_points, rng):
    x, y, s, u, v = _problem(rng, d, on_points=on_points)
    wt, nwt = rng.uniform(0.5, 1.0, 14), rng.uniform(0.5, 1.0, 6)
    evaluate, jacobian, c, aff = reference.tpsn_fit_kkt(x, y, s, u, v, 1e-3, 0.7, wt, nwt)
    p = uniform_cloud(rng, 5, d)
    with jax.enable_x64(True):
        f = tj.fit_tpsn(x, y, s, u, v, bend_coef=1e-3, normal_coef=0.7, weights=wt,
                        normal_weights=nwt)
        np.testing.assert_allclose(f(jnp.asarray(p)), evaluate(p), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(f.jacobian(jnp.asarray(p)), jacobian(p), rtol=1e-7, atol=1e-8)
        S = reference.tpsn_gram(x, s, u)
        np.testing.assert_allclose(f.bending_energy(), c.T @ S @ c if c.ndim == 1 else
                                   np.sum(c * (S @ c)), rtol=1e-6)


@pytest.mark.parametrize("d", [2, 3])
def test_jacobian_matches_jacfwd_finite_differences_and_transform_normals(d, rng):
    x, y, s, u, v = _problem(rng, d)
    p = uniform_cloud(rng, 4, d)
    with jax.enable_x64(True):
        f = tj.fit_tpsn(x, y, s, u, v, bend_coef=1e-3)
        jac = f.jacobian(jnp.asarray(p))
        auto = jax.vmap(jax.jacfwd(lambda q: f(q[None])[0]))(jnp.asarray(p))
        np.testing.assert_allclose(jac, auto, rtol=1e-10, atol=1e-12)
        h = 1e-6
        for a in range(d):
            e = np.zeros(d)
            e[a] = h
            fd = (np.asarray(f(jnp.asarray(p + e))) - np.asarray(f(jnp.asarray(p - e)))) / (2 * h)
            np.testing.assert_allclose(jac[:, :, a], fd, rtol=1e-6, atol=1e-7)
        dirs = _unit(rng.normal(size=(4, d)))
        np.testing.assert_allclose(f.transform_normals(jnp.asarray(p), jnp.asarray(dirs),
                                                       unit_length=False),
                                   np.einsum("mga,ma->mg", jac, dirs), rtol=1e-12, atol=1e-14)
        unit = f.transform_normals(jnp.asarray(p), jnp.asarray(dirs))  # unit_length=True
        np.testing.assert_allclose(np.linalg.norm(unit, axis=1), 1.0, rtol=1e-12)
        ju = np.einsum("mga,ma->mg", jac, dirs)
        np.testing.assert_allclose(unit, ju / np.linalg.norm(ju, axis=1, keepdims=True),
                                   rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("d", [2, 3])
def test_affine_maps_of_points_and_normals_are_exact(d, rng):
    x, _, s, u, _ = _problem(rng, d)
    lin = np.eye(d) + 0.3 * rng.normal(size=(d, d))
    t = rng.normal(size=d)
    p = uniform_cloud(rng, 5, d, size=0.6)
    with jax.enable_x64(True):
        f = tj.fit_tpsn(x, x @ lin.T + t, s, u, u @ lin.T, bend_coef=0.3)
        np.testing.assert_allclose(f(jnp.asarray(p)), p @ lin.T + t, atol=1e-10)
        np.testing.assert_allclose(f.transform_normals(jnp.asarray(p), jnp.asarray(u[:5]),
                                                       unit_length=False),
                                   u[:5] @ lin.T, atol=1e-10)
        np.testing.assert_allclose(f.v_kd, 0.0, atol=1e-9)


@pytest.mark.parametrize("d", [2, 3])
def test_interpolates_points_and_normals_as_bend_goes_to_zero(d, rng):
    x, y, s, u, v = _problem(rng, d)
    with jax.enable_x64(True):
        f = tj.fit_tpsn(x, y, s, u, v, bend_coef=1e-12)
        np.testing.assert_allclose(f(jnp.asarray(x)), y, atol=1e-8)
        np.testing.assert_allclose(f.transform_normals(jnp.asarray(s), jnp.asarray(u),
                                                       unit_length=False), v,
                                   atol=1e-7)


def test_without_normals_it_is_the_plain_cubic_spline(rng):
    x, y, _, _, _ = _problem(rng, 3)
    none = np.zeros((0, 3))
    evaluate, _, _, _ = reference.tpsn_fit_kkt(x, y, none, none, none, 1e-3, 1.0, np.ones(14),
                                               np.ones(0))
    p = uniform_cloud(rng, 5, 3)
    with jax.enable_x64(True):
        f = tj.fit_tpsn(x, y, none, none, none, bend_coef=1e-3)
        np.testing.assert_allclose(f(jnp.asarray(p)), evaluate(p), rtol=1e-8, atol=1e-10)
        # zero normal coefficient: the normals have no effect
        g = tj.fit_tpsn(x, y, x[:3], np.eye(3), np.eye(3)[::-1], bend_coef=1e-3, normal_coef=0.0)
        np.testing.assert_allclose(g(jnp.asarray(p)), evaluate(p), rtol=1e-8, atol=1e-10)


def test_masked_normals_are_removed_exactly(rng):
    x, y, s, u, v = _problem(rng, 3)
    keep = np.array([True, False, True, True, False, True])
    p = uniform_cloud(rng, 5, 3)
    with jax.enable_x64(True):
        sub = tj.fit_tpsn(x, y, s[keep], u[keep], v[keep], bend_coef=1e-3)(jnp.asarray(p))
        f = tj.fit_tpsn(x, y, s, u, v, bend_coef=1e-3, normal_mask=keep)
        np.testing.assert_allclose(f(jnp.asarray(p)), sub, rtol=1e-10, atol=1e-12)
        assert np.all(np.asarray(f.v_kd)[~keep] == 0)


def test_bad_normals_are_rejected(rng):
    x, y, s, u, v = _problem(rng, 3)
    bad = u.copy()
    bad[2] = 0.0
    with pytest.raises(ValueError, match="normals has zero-length"):
        tj.fit_tpsn(x, y, s, bad, v, bend_coef=1e-3)
    with pytest.raises(ValueError, match="target_normals must have shape"):
        tj.fit_tpsn(x, y, s, u, v[:3], bend_coef=1e-3)
    with pytest.raises(ValueError, match="sites must be"):
        tj.fit_tpsn(x, y, s[:, :2], u, v, bend_coef=1e-3)
    with pytest.raises(ValueError, match="normal_coef"):
        tj.fit_tpsn(x, y, s, u, v, bend_coef=1e-3, normal_coef=-1.0)
