import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
from conftest import uniform_cloud


def _random_rotations(rng, shape):
    q = rng.normal(size=shape + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _poses(rng, shape):
    out = np.tile(np.eye(4), shape + (1, 1))
    out[..., :3, :3] = _random_rotations(rng, shape)
    out[..., :3, 3] = rng.uniform(0.3, 0.7, size=shape + (3,))
    return out


def _assert_rotations(r, atol=1e-5):
    r = np.asarray(r)
    eye = np.broadcast_to(np.eye(r.shape[-1]), r.shape)
    np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=atol)


def _random_tps(rng, amp=0.05):
    x = uniform_cloud(rng, 30, 3)
    return tj.fit_tps(x.astype(np.float32), (x + amp * rng.normal(size=x.shape)).astype(np.float32),
                      bend_coef=1e-3)


def test_affine_warp_of_poses_is_exact(rng):
    rot = _random_rotations(rng, ())
    warp = tj.AffineMap(jnp.asarray(rot), jnp.array([0.1, -0.2, 0.3]))
    poses = _poses(rng, (7,))
    for method in ("cross", "svd", None):
        got = np.asarray(tj.warp_poses(warp, poses, orthogonalize=method))
        np.testing.assert_allclose(got[:, :3, :3], rot @ poses[:, :3, :3], atol=1e-6)
        np.testing.assert_allclose(got[:, :3, 3], poses[:, :3, 3] @ rot.T + [0.1, -0.2, 0.3],
                                   atol=1e-6)
        np.testing.assert_allclose(got[:, 3], np.tile([0, 0, 0, 1.0], (7, 1)))
    lin = rot @ np.diag([1.3, 0.7, 1.1])  # a general affine map: raw J R is exactly L R
    got = tj.warp_poses(tj.AffineMap(jnp.asarray(lin), jnp.zeros(3)), poses, orthogonalize=None)
    np.testing.assert_allclose(np.asarray(got)[:, :3, :3], lin @ poses[:, :3, :3], atol=1e-6)


@pytest.mark.parametrize("method", ["cross", "svd"])
def test_warped_orientations_are_rotations_even_for_degenerate_jacobians(method, rng):
    poses = _poses(rng, (4, 9))
    warps = [_random_tps(rng, 0.1),
             tj.AffineMap(jnp.diag(jnp.array([1.0, 1.0, 1e-9])), jnp.zeros(3)),
             tj.AffineMap(jnp.array([[1.0, 2.0, 3.0]] * 3), jnp.zeros(3)),  # rank one
             tj.AffineMap(jnp.zeros((3, 3)), jnp.zeros(3)),
             tj.AffineMap(jnp.diag(jnp.array([1.0, 1.0, -1.0])), jnp.zeros(3))]  # a reflection
    for warp in warps:
        out = np.asarray(tj.warp_poses(warp, poses, orthogonalize=method))
        assert out.shape == (4, 9, 4, 4) and np.all(np.isfinite(out))
        _assert_rotations(out[..., :3, :3])


def test_cross_keeps_the_approach_axis_exactly(rng):
    warp = _random_tps(rng, 0.1)
    poses = _poses(rng, (20,))
    out = np.asarray(tj.warp_poses(warp, poses))
    jac = np.asarray(warp.jacobian(poses[:, :3, 3].astype(np.float32)))
    raw_z = np.einsum("tga,ta->tg", jac, poses[:, :3, 2])
    raw_z /= np.linalg.norm(raw_z, axis=1, keepdims=True)
    np.testing.assert_allclose(out[:, :3, 2], raw_z, atol=1e-6)


def test_svd_is_the_nearest_rotation(rng):
    m = rng.normal(size=(10, 3, 3))
    r = np.asarray(tj.nearest_rotation(jnp.asarray(m)))
    _assert_rotations(r)
    for k in range(10):  # no random rotation is closer
        others = _random_rotations(rng, (200,))
        best = np.min(np.linalg.norm(others - m[k], axis=(1, 2)))
        assert np.linalg.norm(r[k] - m[k]) <= best + 1e-9


def test_forces_rotate_under_a_rotation_and_use_the_original_positions(rng):
    rot = _random_rotations(rng, ())
    warp = tj.AffineMap(jnp.asarray(rot), jnp.array([1.0, 2.0, 3.0]))
    p = rng.uniform(size=(5, 3))
    u = rng.normal(size=(5, 3))
    np.testing.assert_allclose(tj.warp_vectors(warp, p, u), u @ rot.T, atol=1e-6)
    tps = _random_tps(rng)
    got = np.asarray(tj.warp_vectors(tps, p.astype(np.float32), u.astype(np.float32)))
    want = np.einsum("tga,ta->tg", np.asarray(tps.jacobian(p.astype(np.float32))), u)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_composition_jacobian_is_the_chain_rule(rng):
    with jax.enable_x64(True):
        f = _random_tps(rng)
        f = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), f)
        g = tj.AffineMap(jnp.asarray(rng.normal(size=(3, 3))), jnp.asarray(rng.normal(size=3)))
        h = lambda p: jnp.sin(p) + p  # a plain function: Jacobian by jacfwd
        comp = tj.compose(f, g, h)
        p = jnp.asarray(rng.uniform(size=(6, 3)))
        want = jax.vmap(jax.jacfwd(lambda q: h(g(f(q[None])))[0]))(p)
        np.testing.assert_allclose(comp.jacobian(p), want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(tj.warp_jacobian(h, p), jax.vmap(jax.jacfwd(h))(p), atol=1e-14)
        poses = jnp.asarray(_poses(rng, (3,)))
        assert tj.warp_poses(comp, poses).shape == (3, 4, 4)


def test_two_dimensional_poses(rng):
    ang = 0.3
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    pose = np.eye(3)
    pose[:2, :2] = rot
    pose[:2, 2] = [0.5, 0.2]
    lin = np.array([[1.2, 0.3], [0.0, 0.8]])
    out = np.asarray(tj.warp_poses(tj.AffineMap(jnp.asarray(lin), jnp.zeros(2)), pose))
    _assert_rotations(out[:2, :2])
    y = lin @ rot[:, 1]
    np.testing.assert_allclose(out[:2, 1], y / np.linalg.norm(y), atol=1e-6)


def test_batched_jit_and_vmap_agree(rng):
    warp = _random_tps(rng)
    poses = _poses(rng, (3, 11)).astype(np.float32)
    looped = np.stack([np.asarray(tj.warp_poses(warp, p)) for p in poses])
    np.testing.assert_allclose(tj.warp_poses(warp, poses), looped, atol=1e-6)
    np.testing.assert_allclose(jax.jit(tj.warp_poses)(warp, poses), looped, atol=1e-6)
    xs = np.stack([uniform_cloud(rng, 30, 3) for _ in range(2)]).astype(np.float32)
    fits = jax.vmap(lambda x: tj.fit_tps(x, x * 1.1, bend_coef=1e-2))(xs)
    batched = jax.vmap(tj.warp_poses)(fits, poses[:2])
    for b in range(2):
        fb = jax.tree.map(lambda a: a[b], fits)
        np.testing.assert_allclose(batched[b], tj.warp_poses(fb, poses[b]), atol=1e-6)


def test_bad_input():
    with pytest.raises(ValueError, match="orthogonalize"):
        tj.warp_poses(tj.AffineMap(jnp.eye(3), jnp.zeros(3)), jnp.eye(4), orthogonalize="qr")
    with pytest.raises(ValueError, match="poses must be"):
        tj.warp_poses(tj.AffineMap(jnp.eye(3), jnp.zeros(3)), jnp.eye(5))
    with pytest.raises(ValueError, match="same shape"):
        tj.warp_vectors(tj.AffineMap(jnp.eye(3), jnp.zeros(3)), jnp.zeros((2, 3)), jnp.zeros((3, 3)))
