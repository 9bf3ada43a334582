"""Property-based checks (hypothesis) on random clouds within documented ranges."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

import tpsn_jax as tj


def _rotation(angles):
    a, b, c = angles
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
    return rz @ ry @ rx


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000),
       angles=st.tuples(*[st.floats(-np.pi, np.pi)] * 3),
       shift=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
       bend=st.floats(1e-4, 1.0))
def test_fit_tps_is_rigid_motion_equivariant(seed, angles, shift, bend):
    # without the rotation regulariser the fit commutes with rigid motions of both clouds
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 0.4, size=(16, 3))
    y = x + 0.05 * rng.normal(size=x.shape)
    p = rng.uniform(0, 0.4, size=(5, 3))
    rot, t = _rotation(angles), np.asarray(shift)
    move = lambda a: a @ rot.T + t
    with jax.enable_x64(True):
        f = tj.fit_tps(x, y, bend_coef=bend)
        g = tj.fit_tps(move(x), move(y), bend_coef=bend)
        np.testing.assert_allclose(g(jnp.asarray(move(p))), move(np.asarray(f(jnp.asarray(p)))),
                                   atol=1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.sampled_from([4, 11, 30]), d=st.sampled_from([2, 3]))
def test_random_affine_maps_are_recovered(seed, n, d):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(n, d))
    lin = np.eye(d) + 0.5 * rng.normal(size=(d, d))
    y = x @ lin.T + rng.normal(size=d)
    with jax.enable_x64(True):
        f = tj.fit_tps(x, y, bend_coef=0.1)
        np.testing.assert_allclose(f(jnp.asarray(x)), y, atol=1e-8)


# Fixed shapes across examples: one compile per test, hypothesis varies values only.
N_REAL, N_PAD = 10, 14
RPM_KW = dict(n_iter=6, bend_final=1e-3)


def _random_scene(seed, warp_scale):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.5, size=(N_REAL, 3))
    y = x + warp_scale * np.sin(3.0 * x[:, [1, 2, 0]]) + 0.01 * rng.normal(size=x.shape)
    return x, y, rng


def _padded(a, rng):
    pad = rng.uniform(-50.0, 50.0, size=(N_PAD - len(a), a.shape[1]))  # garbage, masked out
    mask = np.arange(N_PAD) < len(a)
    return np.concatenate([a, pad]), mask


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), warp_scale=st.floats(0.0, 0.05),
       temp_final=st.floats(1e-5, 1e-3), outlier_prior=st.floats(1e-3, 1.0))
def test_tps_rpm_bij_padded_equals_unpadded_and_outputs_are_finite(seed, warp_scale, temp_final,
                                                                   outlier_prior):
    x, y, rng = _random_scene(seed, warp_scale)
    xp, x_mask = _padded(x, rng)
    yp, y_mask = _padded(y, rng)
    p = rng.uniform(0.0, 0.5, size=(6, 3))
    kw = dict(RPM_KW, temp_final=temp_final, outlier_prior=outlier_prior)
    with jax.enable_x64(True):
        plain = tj.tps_rpm_bij(x, y, **kw)
        padded = tj.tps_rpm_bij(tj.Cloud.create(xp, mask=x_mask),
                                tj.Cloud.create(yp, mask=y_mask), **kw)
        fp = np.asarray(plain.warp(jnp.asarray(p)))
        fq = np.asarray(padded.warp(jnp.asarray(p)))
        assert np.all(np.isfinite(fp)) and np.all(np.isfinite(np.asarray(plain.cost)))
        np.testing.assert_allclose(fq, fp, atol=1e-8)
        np.testing.assert_allclose(padded.inverse(jnp.asarray(p)), plain.inverse(jnp.asarray(p)),
                                   atol=1e-8)
        np.testing.assert_allclose(np.asarray(padded.correspondence)[:N_REAL, :N_REAL],
                                   np.asarray(plain.correspondence)[:N_REAL, :N_REAL], atol=1e-10)
        assert np.all(np.asarray(padded.correspondence)[N_REAL:N_PAD, :] == 0.0)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), warp_scale=st.floats(0.0, 0.05),
       bend_final=st.floats(1e-4, 1e-2))
def test_tps_rpm_is_invariant_to_the_order_of_points(seed, warp_scale, bend_final):
    x, y, rng = _random_scene(seed, warp_scale)
    px, py = rng.permutation(N_REAL), rng.permutation(N_REAL)
    p = rng.uniform(0.0, 0.5, size=(6, 3))
    kw = dict(RPM_KW, bend_final=bend_final)
    with jax.enable_x64(True):
        for fn in (tj.tps_rpm, tj.tps_rpm_bij):
            a = fn(x, y, **kw)
            b = fn(x[px], y[py], **kw)
            np.testing.assert_allclose(b.warp(jnp.asarray(p)), a.warp(jnp.asarray(p)), atol=1e-8)
            np.testing.assert_allclose(np.asarray(b.correspondence)[:N_REAL, :N_REAL],
                                       np.asarray(a.correspondence)[np.ix_(px, py)], atol=1e-10)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), row_prior=st.floats(1e-3, 1.0),
       outlier_frac=st.floats(1e-3, 0.5), temp=st.floats(1e-4, 1.0))
def test_outlier_sinkhorn_is_permutation_equivariant_and_finite(seed, row_prior, outlier_frac,
                                                                temp):
    rng = np.random.default_rng(seed)
    d2 = rng.uniform(0.0, 1.0, size=(7, 9))
    pr, pc = rng.permutation(7), rng.permutation(9)
    kw = dict(row_prior=row_prior, col_prior=row_prior, outlier_frac=outlier_frac)
    with jax.enable_x64(True):
        a = np.asarray(tj.outlier_sinkhorn(-d2 / temp, **kw))
        b = np.asarray(tj.outlier_sinkhorn((-d2 / temp)[np.ix_(pr, pc)], **kw))
        assert np.all(np.isfinite(a)) and np.all(a >= 0)
        np.testing.assert_allclose(b, a[np.ix_(pr, pc)], atol=1e-12)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), bend=st.floats(1e-4, 1.0),
       normal_coef=st.one_of(st.just(0.0), st.floats(1e-6, 10.0)))  # 0 or above the floor
def test_fit_tpsn_padded_equals_unpadded(seed, bend, normal_coef):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.5, size=(N_REAL, 3))
    y = x + 0.03 * np.sin(3.0 * x)
    u = rng.normal(size=(4, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = u + 0.1 * rng.normal(size=u.shape)
    s = x[:4]
    xp, mask = _padded(x, rng)
    yp, _ = _padded(y, rng)
    sp = np.concatenate([s, rng.uniform(size=(2, 3))])
    up = np.concatenate([u, rng.normal(size=(2, 3))])
    vp = np.concatenate([v, rng.normal(size=(2, 3))])
    nmask = np.arange(6) < 4
    p = rng.uniform(0.0, 0.5, size=(5, 3))
    with jax.enable_x64(True):
        a = tj.fit_tpsn(x, y, s, u, v, bend_coef=bend, normal_coef=normal_coef)
        b = tj.fit_tpsn(xp, yp, sp, up, vp, bend_coef=bend, normal_coef=normal_coef, mask=mask,
                        normal_mask=nmask)
        np.testing.assert_allclose(b(jnp.asarray(p)), a(jnp.asarray(p)), atol=1e-8)
        assert np.all(np.isfinite(np.asarray(a(jnp.asarray(p)))))
