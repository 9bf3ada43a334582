import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
import reference


def test_values_match_numpy_and_vanish_at_zero(rng):
    r = np.concatenate([[0.0], rng.uniform(0.01, 2.0, 20)])
    np.testing.assert_allclose(tj.kernel_value(jnp.asarray(r**2), 2), reference.tps_kernel(r, 2),
                               rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(tj.kernel_value(jnp.asarray(r**2), 3), -r, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(tj.kernel_value(jnp.asarray(r**2), 3, "cubic"), r**3, rtol=2e-5,
                               atol=1e-7)


@pytest.mark.parametrize("d, kind", [(2, "tps"), (3, "tps"), (2, "cubic"), (3, "cubic")])
def test_autodiff_gradients_finite_at_coincident_points(d, kind):
    ctrl = jnp.asarray(np.random.default_rng(1).normal(size=(4, d)))

    def total(p):
        return jnp.sum(tj.kernel_matrix(p, ctrl, kind))

    grad = jax.grad(total)(ctrl)  # every evaluation point sits on a centre
    assert np.all(np.isfinite(grad))
    assert np.all(np.isfinite(tj.kernel_grad(jnp.zeros((3, d)), kind)))
    assert np.all(tj.kernel_grad(jnp.zeros((3, d)), kind) == 0)
    assert np.all(tj.kernel_hessian(jnp.zeros((3, d)), kind) == 0)


@pytest.mark.parametrize("d, kind", [(2, "tps"), (3, "tps"), (2, "cubic"), (3, "cubic")])
def test_gradient_and_hessian_match_autodiff(d, kind):
    with jax.enable_x64(True):
        u = jnp.asarray(np.random.default_rng(2).normal(size=(6, d)))
        phi = lambda v: tj.kernel_value(jnp.sum(v * v), d, kind)
        want_g = jax.vmap(jax.grad(phi))(u)
        want_h = jax.vmap(jax.hessian(phi))(u)
        np.testing.assert_allclose(tj.kernel_grad(u, kind), want_g, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(tj.kernel_hessian(u, kind), want_h, rtol=1e-10, atol=1e-12)


def test_cubic_hessian_is_exact_not_the_reference_doubling():
    # off-diagonal entry of the r^3 Hessian: 3 u_a u_b / r (not 6 u_a u_b / r)
    u = jnp.array([[0.3, 0.4, 0.0]])
    h = np.asarray(tj.kernel_hessian(u, "cubic"))[0]
    np.testing.assert_allclose(h[0, 1], 3 * 0.3 * 0.4 / 0.5, rtol=1e-6)


def test_reference_2d_kernel_scaling_is_a_bend_rescaling(rng):
    # lfd's 4 r^2 log r with bend b gives the same warp as r^2 log r with b / 4
    x = rng.normal(size=(15, 2))
    y = x + 0.2 * rng.normal(size=(15, 2))
    p = rng.normal(size=(5, 2))
    wt = np.ones(15)
    bend = 0.08
    w4, lin4, tr4 = reference.tps_fit_kkt(x, y, bend, 0.0, wt,
                                          kernel=lambda r: 4 * reference.tps_kernel(r, 2))
    from scipy.spatial.distance import cdist
    ref = 4 * reference.tps_kernel(cdist(p, x), 2) @ w4 + p @ lin4 + tr4
    with jax.enable_x64(True):
        got = tj.fit_tps(x, y, bend_coef=bend / 4)(jnp.asarray(p))
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-10)


def test_unknown_kernel_and_dimension_are_rejected():
    with pytest.raises(ValueError, match="kernel"):
        tj.kernel_value(jnp.ones(3), 3, "gaussian")
    with pytest.raises(ValueError, match="dimension"):
        tj.kernel_value(jnp.ones(3), 4)
