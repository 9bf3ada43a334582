"""register(): equals the functional API, warps new points, batches, saves and loads, validates.

Shapes and options are shared across tests (24 source / 20 target points, n_iter=4) so each
method compiles once for the whole file.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax import clouds
from tpsn_jax.cli import sample_path

RNG = np.random.default_rng(0)
X = (RNG.uniform(0.0, 0.3, (24, 3)) + [0.5, 0.0, 0.0]).astype(np.float32)
Y = (X[:20] * [1.05, 0.97, 1.0] + [0.02, -0.01, 0.005]).astype(np.float32)
YT = (X * [1.05, 0.97, 1.0] + [0.02, -0.01, 0.005]).astype(np.float32)  # tps: one per source row
U = np.tile(np.float32([[0.0, 0.0, 1.0]]), (24, 1))
V = U[:20]
P = (RNG.uniform(0.0, 0.4, (7, 3)) + [0.45, -0.05, -0.05]).astype(np.float32)  # new points
IT = dict(n_iter=4)
SRC_N, TGT_N = tj.Cloud.create(X, U), tj.Cloud.create(Y, V)  # normals at the points

CASES = {
    "tps": (dict(), lambda: tj.fit_tps(X, YT, bend_coef=1e-4)),
    "tps-rpm": (IT, lambda: tj.tps_rpm(X, Y, **IT)),
    "tps-rpm-bij": (IT, lambda: tj.tps_rpm_bij(X, Y, **IT)),
    "tpsn": (dict(), lambda: tj.fit_tpsn(X, YT, X, U, U, bend_coef=1e-4)),
    "tpsn-rpm": (IT, lambda: tj.tpsn_rpm(SRC_N, TGT_N, **IT)),
    "tps-rpm-then-tpsn": (IT, lambda: tj.tps_rpm_then_tpsn(SRC_N, TGT_N, **IT)),
    "tps-rpma": (IT, lambda: tj.tps_rpma(SRC_N, TGT_N, eps=0.01, **IT)),
}


def _reg(method, **kw):
    opts, _ = CASES[method]
    source, target = X, (YT if method in ("tps", "tpsn") else Y)
    if method in ("tpsn-rpm", "tps-rpm-then-tpsn", "tps-rpma"):
        source, target = SRC_N, TGT_N
    elif method == "tpsn":
        source, target = SRC_N, tj.Cloud.create(YT, U)
    kw.setdefault("normalize", False)  # the functional API's (lfd's) units
    kw.setdefault("pad", False)  # exact shapes: equal to the functional API to rounding
    return tj.register(source, target, method=method, **dict(opts, **kw))


@pytest.mark.parametrize("method", list(CASES))
def test_register_equals_the_functional_api(method):
    reg = _reg(method)
    ref = CASES[method][1]()
    ref_f = ref if isinstance(ref, (tj.ThinPlateSpline, tj.TPSNSpline)) else ref.warp
    np.testing.assert_allclose(reg.transform(P), ref_f(P), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(reg.jacobian(P), ref_f.jacobian(P), rtol=1e-5, atol=1e-5)
    if not isinstance(ref, (tj.ThinPlateSpline, tj.TPSNSpline)):
        np.testing.assert_allclose(reg.correspondence, ref.correspondence, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(reg.cost, ref.cost, rtol=1e-6, atol=1e-9)
        assert reg.method == method and (reg.inverse is None) == (ref.inverse is None)
    else:
        np.testing.assert_array_equal(reg.correspondence, np.eye(24))
        assert reg.trace is None
    assert method in repr(reg) and "24 source" in repr(reg)


def test_known_correspondence_cost_terms_match_numpy():
    reg = _reg("tps")
    f = reg.warp
    res = np.asarray(f(X), float) - YT
    k = -np.sqrt(np.sum((X[:, None, :].astype(float) - X[None, :, :]) ** 2, axis=-1))  # 3-D kernel
    w = np.asarray(f.w_nd, float)
    np.testing.assert_allclose(reg.cost[0], np.sum(res * res), rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(reg.cost[1], 1e-4 * np.sum(w * (k @ w)), rtol=1e-3, atol=1e-12)
    assert float(reg.cost[2]) == 0.0


def test_warp_applies_to_new_points_poses_vectors_and_normals():
    reg = _reg("tps-rpm-bij")
    f = reg.warp
    poses = np.tile(np.eye(4, dtype=np.float32), (5, 1, 1))
    poses[:, :3, 3] = P[:5]
    np.testing.assert_allclose(reg.transform_poses(poses), tj.warp_poses(f, poses), atol=1e-6)
    vec = RNG.normal(size=(7, 3)).astype(np.float32)
    jv = np.einsum("mga,ma->mg", np.asarray(f.jacobian(P)), vec)
    np.testing.assert_allclose(reg.transform_vectors(P, vec), jv, rtol=1e-5, atol=1e-6)
    nrm = np.asarray(reg.transform_normals(P, vec))
    np.testing.assert_allclose(nrm, jv / np.linalg.norm(jv, axis=1, keepdims=True), atol=1e-5)
    # leading axes and the callable form
    assert reg.transform(P.reshape(7, 1, 3)).shape == (7, 1, 3)
    np.testing.assert_allclose(reg(P), reg.transform(P))
    # finite-difference Jacobian of transform in float64
    with jax.enable_x64(True):
        r64 = tj.register(X.astype(np.float64), YT.astype(np.float64), method="tps",
                          normalize=True, bend_final=1e-3)
        p = P[:2].astype(np.float64)
        eps = 1e-6
        fd = np.stack([(np.asarray(r64.transform(p + eps * e)) - np.asarray(r64.transform(p - eps * e)))
                       / (2 * eps) for e in np.eye(3)], axis=-1)
        np.testing.assert_allclose(r64.jacobian(p), fd, rtol=1e-6, atol=1e-7)


def _unit_box(*clouds_):
    both = np.concatenate(clouds_).astype(float)
    lo, hi = both.min(axis=0), both.max(axis=0)
    return 0.5 * (lo + hi), np.max(hi - lo)


@pytest.mark.parametrize("method", ["tps-rpm-bij", "tpsn-rpm", "tps-rpm-2d"])
def test_unit_box_normalisation_is_the_conjugated_functional_result(method):
    scale = 1000.0  # millimetre clouds
    if method == "tps-rpm-2d":  # the r^2 log r kernel: the log s term goes into the translation
        rng = np.random.default_rng(3)
        x = rng.uniform(0.0, 0.3, (15, 2)).astype(np.float32)
        y, p, kw = (x * 1.1).astype(np.float32), x[:4] + np.float32(0.01), dict(method="tps-rpm")
    else:
        x, y, p = X, Y, P
        kw = dict(method=method)
    if method == "tpsn-rpm":
        reg = tj.register(tj.Cloud.create(x * scale, U), tj.Cloud.create(y * scale, V),
                          normalize=True, **kw, **IT)
    else:
        reg = tj.register(x * scale, y * scale, normalize=True, **kw, **IT)
    c, s = _unit_box(x * scale, y * scale)
    unit = lambda a: ((a * scale - c) / s).astype(np.float32)
    if method == "tpsn-rpm":
        ref = tj.tpsn_rpm(tj.Cloud.create(unit(x), U), tj.Cloud.create(unit(y), V), **IT)
    else:
        ref = (tj.tps_rpm if method == "tps-rpm-2d" else tj.tps_rpm_bij)(unit(x), unit(y), **IT)
    want = s * np.asarray(ref.warp(unit(p)), float) + c
    assert type(reg.warp) is type(ref.warp)  # rewritten exactly on the original coordinates
    # float32: 2e-5 of the ~300 mm extent (points outside the cloud amplify rounding for r^3)
    np.testing.assert_allclose(reg.transform(p * scale), want, rtol=1e-5, atol=6e-3)
    np.testing.assert_allclose(reg.correspondence, ref.correspondence, atol=1e-4)  # float32
    np.testing.assert_allclose(reg.jacobian(p * scale), ref.warp.jacobian(unit(p)), rtol=1e-4,
                               atol=1e-4)
    assert "unit-box" in repr(reg)
    if reg.inverse is not None:  # the inverse maps the target back near the source
        back = np.asarray(reg.inverse(reg.transform(x * scale)))
        assert np.sqrt(np.mean((back - x * scale) ** 2)) < 0.05 * s


def test_save_and_load_round_trip_a_composition(tmp_path):
    reg = _reg("tps")
    shift = tj.AffineMap(np.float32(np.diag([1.0, 2.0, 1.0])), np.float32([0.1, 0.0, 0.0]))
    composed = dataclasses.replace(reg, warp=tj.compose(shift, reg.warp))
    composed.save(tmp_path / "c.npz")
    back = tj.Registration.load(tmp_path / "c.npz")
    assert isinstance(back.warp, tj.Composition)
    np.testing.assert_array_equal(back.transform(P), composed.transform(P))
    np.testing.assert_allclose(back.jacobian(P), composed.jacobian(P))


@pytest.mark.parametrize("method, normalize", [
    ("tps", False), ("tps-rpm-bij", True), ("tpsn", False), ("tps-rpma", False)])
def test_save_and_load_round_trip_every_spline_type(tmp_path, method, normalize):
    reg = _reg(method, normalize=normalize)
    reg.save(tmp_path / "warp.npz")
    back = tj.Registration.load(tmp_path / "warp.npz")
    assert type(back.warp) is type(reg.warp) and back.method == reg.method
    leaves, tree = jax.tree.flatten(reg)
    leaves2, tree2 = jax.tree.flatten(back)
    assert tree == tree2
    for a, b in zip(leaves, leaves2):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.transform(P), reg.transform(P))
    assert repr(back) == repr(reg)


def test_load_rejects_other_files(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a saved tpsn_jax Registration"):
        tj.Registration.load(tmp_path / "other.npz")


def test_batched_equals_looped_with_padding(tmp_path):
    sources = [X[:17], X]  # 17 and 24 points: one bucket of 32
    batch = tj.register(sources, Y, batch="sources", buckets=[32], **IT)
    assert len(batch) == 2 and batch.correspondence.shape == (2, 32, 20)
    got = np.asarray(batch.transform(P))
    for i, src in enumerate(sources):
        one = tj.register(src, Y, **IT)
        np.testing.assert_allclose(got[i], one.transform(P), rtol=1e-4, atol=2e-5)
        item = batch[i]
        n = len(src)
        np.testing.assert_allclose(item.correspondence[:n], one.correspondence, atol=2e-5)
        np.testing.assert_array_equal(item.correspondence[n:], 0.0)
        np.testing.assert_allclose(item.cost, one.cost, rtol=1e-3, atol=1e-8)
        assert int(item.source_mask.sum()) == n
    batch.save(tmp_path / "b.npz")
    back = tj.Registration.load(tmp_path / "b.npz")
    assert back.batch_shape == (2,)
    np.testing.assert_array_equal(back.transform(P), got)


def test_batched_known_correspondences_equal_looped():
    sources = np.stack([X, X * 1.01, X + 0.02])
    batch = tj.register(sources, YT, batch="sources", method="tps")
    for i in range(3):
        np.testing.assert_allclose(batch.transform(P)[i],
                                   tj.register(sources[i], YT, method="tps").transform(P),
                                   rtol=1e-4, atol=1e-5)


def test_register_inside_the_users_jit():
    # gradients through register inside the user's jit/vmap: notebooks/05_differentiable
    probe = jnp.asarray(P)

    def loss(y):
        return jnp.sum(tj.register(X, y, method="tps-rpm", **IT).transform(probe) ** 2)

    np.testing.assert_allclose(jax.jit(loss)(jnp.asarray(Y)), loss(jnp.asarray(Y)), rtol=1e-5)


def test_mesh_to_points_and_normals_to_register_to_transform():
    src = clouds.load_cloud(sample_path("sample_source.ply"))
    tgt = clouds.load_cloud(sample_path("sample_target.obj"))  # vertex i of the source, warped
    assert isinstance(src, tj.Cloud) and isinstance(tgt, tj.Cloud)
    x, y = np.asarray(src.points, np.float32), np.asarray(tgt.points, np.float32)
    extent = float(np.max(np.ptp(y, axis=0)))
    before = np.sqrt(np.mean(np.sum((x - y) ** 2, axis=1)))
    reg = tj.register(x, y, n_iter=10)
    after = np.sqrt(np.mean(np.sum((np.asarray(reg.transform(x)) - y) ** 2, axis=1)))
    assert after < 0.05 * extent and after < 0.3 * before
    # known correspondences with the file normals: the warp interpolates
    tpsn = tj.register(tj.Cloud.create(x, np.asarray(src.normals, np.float32)),
                       tj.Cloud.create(y, np.asarray(tgt.normals, np.float32)), method="tpsn",
                       bend_final=1e-6)
    np.testing.assert_allclose(tpsn.transform(x), y, atol=2e-3 * extent)


def test_auto_normals_are_the_pca_normals():
    # clouds.with_normals(points, radius=None): PCA normals at the points, the default radius
    auto = tj.register(clouds.with_normals(X), clouds.with_normals(Y), method="tpsn-rpm",
                       sign_invariant=False, **IT)
    radius = lambda p: 4.0 * np.median(np.sort(np.sqrt(np.sum(
        (p[:, None, :].astype(float) - p[None, :, :]) ** 2, axis=-1)), axis=1)[:, 1])
    nx = clouds.estimate_normals(X, radius(X)).normals.astype(np.float32)
    ny = clouds.estimate_normals(Y, radius(Y)).normals.astype(np.float32)
    explicit = tj.register(tj.Cloud.create(X, nx), tj.Cloud.create(Y, ny), method="tpsn-rpm",
                           **IT)
    np.testing.assert_allclose(auto.transform(P), explicit.transform(P), rtol=1e-4, atol=1e-5)


BAD = [
    (dict(method="cpd"), ValueError, "method must be one of"),
    (dict(n_iters=3), TypeError, "n_iters"),
    (dict(method="tpsn-rpm"), ValueError, "needs normals"),
    (dict(method="tpsn-rpm", source=tj.Cloud(X, np.ones(len(X), bool), X[:4], U[:5],
                                                    np.ones(4, bool)), target=TGT_N),
     ValueError, "normals"),
    (dict(method="tps"), ValueError, "one target point per source point"),
    (dict(source=X[:, :2]), ValueError, "but the source is 2-D"),
    (dict(source=np.full((4, 3), np.nan)), ValueError, "source contains NaN"),
    (dict(temp_init=-1.0), ValueError, "temp_init"),
]


@pytest.mark.parametrize("override, exc, text", BAD, ids=[b[2] for b in BAD])
def test_bad_input_is_rejected_eagerly(override, exc, text):
    kw = dict(override)
    source, target = kw.pop("source", X), kw.pop("target", Y)
    with pytest.raises(exc) as info:
        tj.register(source, target, **kw)
    assert text in str(info.value)


def test_a_point_method_ignores_the_normals_of_a_cloud():
    # a loaded cloud with normals can go to any method: the point methods use its points only
    with_normals = tj.register(SRC_N, TGT_N, method="tps-rpm", **IT)
    points_only = tj.register(X, Y, method="tps-rpm", **IT)
    np.testing.assert_array_equal(with_normals.transform(P), points_only.transform(P))
    np.testing.assert_array_equal(with_normals.correspondence, points_only.correspondence)
    assert with_normals.normal_correspondence is None


def test_transform_checks_dimension_and_batch_indexing():
    reg = _reg("tps-rpm")
    with pytest.raises(ValueError, match=r"points must be \(\.\.\., 3\)"):
        reg.transform(np.zeros((4, 2)))
    with pytest.raises(TypeError, match="only a batched"):
        reg[0]
    with pytest.raises(TypeError, match="x_mask"):  # masks travel in the Cloud
        tj.register([X], Y, batch="sources", x_mask=np.ones(24, bool))


def test_inputs_are_not_mutated():
    x, y = X.copy(), Y.copy()
    reg = tj.register(x, y, normalize=True, **IT)
    reg.transform(P)
    np.testing.assert_array_equal(x, X)
    np.testing.assert_array_equal(y, Y)
    assert dataclasses.is_dataclass(reg)


def test_batched_normal_method_equals_looped_with_padded_sites():
    # 24 points padded to the bucket of 32 (sources of mixed sizes: the test above); the
    # permuted copy keeps the loop on the shapes compiled already
    perm = np.random.default_rng(8).permutation(24)
    sources = [tj.Cloud.create(X, U), tj.Cloud.create(X[perm], U[perm])]
    batch = tj.register(sources, TGT_N, batch="sources", method="tpsn-rpm", buckets=[32], **IT)
    assert batch.normal_correspondence.shape == (2, 32, 20)
    assert batch.correspondence.shape == (2, 32, 20)
    for i, src in enumerate(sources):
        one = tj.register(src, TGT_N, method="tpsn-rpm", **IT)
        np.testing.assert_allclose(batch.transform(P)[i], one.transform(P), rtol=1e-4, atol=2e-5)
        np.testing.assert_allclose(batch[i].normal_correspondence[:len(src.points)],
                                   one.normal_correspondence, atol=2e-5)
