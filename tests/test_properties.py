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
