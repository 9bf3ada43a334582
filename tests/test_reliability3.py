"""Reliability, third pass (the one-verb API as people use it): NumPy integer counts, batched
cloud checks, the normals' sign report, per-point weights, unknown-argument suggestions,
``max_points`` for every point method, and the remaining bad-input classes."""

import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax import clouds
from tpsn_jax._src import validate
from tpsn_jax._src.clouds import auto_normal_radius

RNG = np.random.default_rng(35)
X = (RNG.uniform(0.0, 0.3, (12, 3)) + 0.5).astype(np.float32)
Y = (X + 0.01).astype(np.float32)
U = np.tile(np.float32([[0.0, 0.0, 1.0]]), (12, 1))


# ---- 1. counts: every integral scalar, never floats or bools -----------------------------------

INTEGRAL = [np.int64(3), np.int32(3), np.uint8(3), np.array(3), 3]
NOT_INTEGRAL = [3.0, np.float32(3.0), True, np.bool_(True), "3", None, np.array([3])]


@pytest.mark.parametrize("value", INTEGRAL, ids=lambda v: type(v).__name__)
def test_count_accepts_every_integral_scalar(value):
    out = validate.count(value, "n_iter")
    assert out == 3 and type(out) is int


@pytest.mark.parametrize("value", NOT_INTEGRAL, ids=repr)
def test_count_rejects_floats_and_bools_with_one_message(value):
    with pytest.raises(TypeError, match=r"n_iter must be an integer \(int or NumPy integer\), got"):
        validate.count(value, "n_iter")


CONFIG_COUNTS = {"n_iter": 3, "em_iter": 2, "sinkhorn_iters": 4, "implicit_iters": 5,
                 "rigid_iter": 0, "max_points": 8, "refine": 0}


@pytest.mark.parametrize("name", sorted(CONFIG_COUNTS))
def test_config_counts_accept_numpy_integers_and_hash_like_ints(name):
    value = CONFIG_COUNTS[name]
    method = "tps-rpm-bij" if name == "max_points" else "auto"
    a = tj.Config(method=method, **{name: np.int64(value)})
    b = tj.Config(method=method, **{name: value})
    assert a == b and hash(a) == hash(b) and type(getattr(a, name)) is int


@pytest.mark.parametrize("name", sorted(CONFIG_COUNTS))
@pytest.mark.parametrize("bad", [3.0, True], ids=repr)
def test_config_counts_reject_floats_and_bools(name, bad):
    method = "tps-rpm-bij" if name == "max_points" else "auto"
    with pytest.raises(TypeError, match=f"{name} must be an integer"):
        tj.Config(method=method, **{name: bad})


def _sinkhorn(n_iter):
    return tj.outlier_sinkhorn(-np.ones((4, 5), np.float32), row_prior=0.1, col_prior=0.1,
                               outlier_frac=0.01, n_iter=n_iter)


COUNT_ARGS = {
    "register n_iter": lambda v: tj.register(X, Y, n_iter=v),
    "tps_rpm_bij sinkhorn_iters": lambda v: tj.tps_rpm_bij(X, Y, n_iter=2, sinkhorn_iters=v),
    "outlier_sinkhorn n_iter": lambda v: _sinkhorn(v),
    "farthest_point_indices": lambda v: tj.farthest_point_indices(X, v),
    "bucket_size": lambda v: clouds.bucket_size(v),
    "pad_clouds size": lambda v: clouds.pad_clouds([X], size=16 * v // v),
    "TransferConfig n_iter": lambda v: tj.TransferConfig(n_iter=v),
}


@pytest.mark.parametrize("name", sorted(COUNT_ARGS))
def test_count_arguments_accept_numpy_integers(name):
    COUNT_ARGS[name](np.int64(3))


BAD_COUNT_ARGS = {
    "register n_iter": lambda v: tj.register(X, Y, n_iter=v),
    "outlier_sinkhorn n_iter": lambda v: _sinkhorn(v),
    "farthest_point_indices": lambda v: tj.farthest_point_indices(X, v),
    "bucket_size": lambda v: clouds.bucket_size(v),
    "sample_surface": lambda v: clouds.sample_surface(clouds.load_mesh(
        __import__("tpsn_jax.cli").cli.sample_path("sample_source.ply")), v),
    "TransferConfig n_iter": lambda v: tj.TransferConfig(n_iter=v),
}


def test_transfer_config_counts_are_checked_when_built():
    with pytest.raises(ValueError, match="config.n_iter must be a positive integer"):
        tj.TransferConfig(n_iter=0)
    assert tj.TransferConfig(sinkhorn_iters=np.int32(4)) == tj.TransferConfig(sinkhorn_iters=4)


@pytest.mark.parametrize("bad", [3.0, True], ids=repr)
@pytest.mark.parametrize("name", sorted(BAD_COUNT_ARGS))
def test_count_arguments_reject_floats_and_bools(name, bad):
    with pytest.raises(TypeError, match="must be an integer"):
        BAD_COUNT_ARGS[name](bad)


# ---- 2. batched clouds: every field has the points' batch shape ---------------------------------

XB = np.stack([X, X + 0.02])                 # (2, 12, 3)
UB = np.stack([U, U])
CREATE_BAD = {
    "mask batch": (dict(points=XB, mask=np.ones((3, 12), bool)), "mask", "(3, 12)", "(2, 12, 3)"),
    "mask unbatched": (dict(points=XB, mask=np.ones(12, bool)), "mask", "(12,)", "(2, 12, 3)"),
    "mask length": (dict(points=X, mask=np.ones(11, bool)), "mask", "(11,)", "(12, 3)"),
    "normals batch": (dict(points=XB, normals=UB[:1]), "normals", "(1, 12, 3)", "(2, 12, 3)"),
    "sites batch": (dict(points=XB, normals=UB[:1, :4], sites=XB[:1, :4]), "sites", "(1, 4, 3)",
                    "(2, 12, 3)"),
    "sites dimension": (dict(points=X, normals=U[:4, :2], sites=X[:4, :2]), "sites", "(4, 2)",
                        "(12, 3)"),
    "normals vs sites": (dict(points=XB, normals=UB[:, :5], sites=XB[:, :4]), "normals",
                         "(2, 5, 3)", "(2, 4, 3)"),
    "normal_mask batch": (dict(points=XB, normals=UB, normal_mask=np.ones((1, 12), bool)),
                          "normal_mask", "(1, 12)", "(2, 12, 3)"),
    "normal_mask length": (dict(points=X, normals=U, normal_mask=np.ones(5, bool)),
                           "normal_mask", "(5,)", "(12, 3)"),
}


@pytest.mark.parametrize("name", sorted(CREATE_BAD))
def test_cloud_create_checks_every_field_against_the_points(name):
    kw, field, got, ref = CREATE_BAD[name]
    with pytest.raises(ValueError) as info:
        tj.Cloud.create(**kw)
    text = str(info.value)
    assert text.startswith(field) and got in text and ref in text, text


def _hand_built(points, mask=None, sites=None, normals=None, normal_mask=None):
    """A Cloud built by its constructor, skipping Cloud.create's checks."""
    return tj.Cloud(points, np.ones(points.shape[:-1], bool) if mask is None else mask, sites,
                    normals, normal_mask)


BOUNDARY_BAD = {
    "sources mask": (dict(source=_hand_built(XB, mask=np.ones((3, 12), bool)), target=Y,
                          batch="sources"), "source.mask", "(3, 12)", "(2, 12, 3)"),
    "sources normals": (dict(source=_hand_built(XB, sites=XB, normals=UB[:1],
                                                normal_mask=np.ones((2, 12), bool)),
                             target=tj.Cloud.create(Y, U), batch="sources", method="tpsn-rpm"),
                        "source.normals", "(1, 12, 3)", "(2, 12, 3)"),
    "product target mask": (dict(source=XB, target=_hand_built(XB, mask=np.ones((2, 11), bool)),
                                 batch="product"), "target.mask", "(2, 11)", "(2, 12, 3)"),
    "product target mask unbatched": (dict(source=XB, target=_hand_built(XB, mask=np.ones(
        12, bool)), batch="product"), "target.mask", "(12,)", "(2, 12, 3)"),
    "targets normal_mask": (dict(source=tj.Cloud.create(X, U), target=_hand_built(
        XB, sites=XB, normals=UB, normal_mask=np.ones((2, 3), bool)), batch="targets",
        method="tpsn-rpm"), "target.normal_mask", "(2, 3)", "(2, 12)"),
}


@pytest.mark.parametrize("name", sorted(BOUNDARY_BAD))
def test_register_checks_hand_built_batched_clouds(name):
    kw, field, got, ref = BOUNDARY_BAD[name]
    with pytest.raises(ValueError) as info:
        tj.register(n_iter=2, **kw)
    text = str(info.value)
    assert field in text and got in text and ref in text, text


def test_batched_cloud_from_create_registers_like_a_list():
    cloud = tj.Cloud.create(XB, mask=np.stack([np.arange(12) < 10, np.ones(12, bool)]))
    reg = tj.register(cloud, Y, batch="sources", n_iter=2)
    one = tj.register(tj.Cloud.create(X, mask=np.arange(12) < 10), Y, n_iter=2)
    np.testing.assert_allclose(reg[0].transform(X), one.transform(X), atol=1e-5)


# ---- 3. which normals' signs are ambiguous: a public report ---------------------------------

def _table_and_box():
    """A flat table and a sphere, both centred in the plane z = 0: the table's normals are
    perpendicular to the direction from the centroid (the rule cannot decide them), most of
    the sphere's are not."""
    rng = np.random.default_rng(3)
    table = np.c_[rng.uniform(-1, 1, (80, 2)), np.zeros(80)]
    ball = rng.normal(size=(60, 3))
    ball = 0.3 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [3.0, 0.0, 0.0]
    return np.concatenate([table, ball])


def test_with_normals_reports_the_ambiguous_signs():
    pts = _table_and_box()
    cloud = clouds.with_normals(pts)                       # unchanged: one Cloud
    assert isinstance(cloud, tj.Cloud)
    again, ambiguous = clouds.with_normals(pts, return_ambiguous=True)
    np.testing.assert_array_equal(again.normals, cloud.normals)
    ref = clouds.estimate_normals(pts, auto_normal_radius(pts)).ambiguous
    assert ambiguous.shape == (len(pts),) and ambiguous.dtype == bool
    np.testing.assert_array_equal(ambiguous, ref)
    assert ambiguous[:80].mean() > 0.9 and ambiguous[80:].mean() < 0.5


@pytest.mark.parametrize("report", [True, False])
def test_cli_passes_sign_invariant_from_the_public_report(report, tmp_path, monkeypatch, capsys):
    from tpsn_jax import cli

    seen = {}
    real_register, real_with_normals = tj.register, clouds.with_normals

    def spy_register(*args, **kw):
        seen.update(kw)
        return real_register(*args, **kw)

    def reported(points, radius=None, *, viewpoint=None, return_ambiguous=False):
        cloud, amb = real_with_normals(points, radius, viewpoint=viewpoint, return_ambiguous=True)
        return (cloud, np.full_like(amb, report)) if return_ambiguous else cloud

    monkeypatch.setattr(tj, "register", spy_register)
    monkeypatch.setattr(clouds, "with_normals", reported)
    src = cli.sample_path("sample_source.ply")
    tgt = cli.sample_path("sample_target.obj")
    code = cli.main(["register", src, tgt, "--method", "tpsn-rpm", "--n-iter", "2",
                     "--out", str(tmp_path / "w.npz")])
    assert code == 0, capsys.readouterr().err
    assert seen.get("sign_invariant", False) is report


# ---- 4. per-point weights through the one verb ----------------------------------------------

def _numpy_weighted_tps_2d(x, y, wt, bend, p):
    """Independent float64 reference: the weighted TPS normal equations in 2-D with the
    kernel r^2 log r, solved by numpy (side conditions P^T w = 0)."""
    def kern(a, b):
        r2 = np.sum((a[:, None] - b[None]) ** 2, -1)
        return np.where(r2 > 0, 0.5 * r2 * np.log(np.where(r2 > 0, r2, 1.0)), 0.0)
    n = len(x)
    k = kern(x, x)
    pm = np.c_[np.ones(n), x]
    lhs = np.block([[wt[:, None] * k + bend * np.eye(n), wt[:, None] * pm],
                    [pm.T, np.zeros((3, 3))]])
    rhs = np.r_[wt[:, None] * y, np.zeros((3, 2))]
    sol = np.linalg.solve(lhs, rhs)
    return kern(p, x) @ sol[:n] + np.c_[np.ones(len(p)), p] @ sol[n:]


def test_tps_weights_match_a_numpy_weighted_fit():
    rng = np.random.default_rng(4)
    x, y, p = rng.normal(size=(9, 2)), rng.normal(size=(9, 2)), rng.normal(size=(5, 2))
    wt = rng.uniform(0.2, 2.0, 9)
    import jax
    with jax.enable_x64(True):
        reg = tj.register(tj.Cloud.create(x, weights=wt), y, method="tps", normalize=False,
                          bend_final=0.1, rot_coef=0.0)
        got = np.asarray(reg.transform(p))
    np.testing.assert_allclose(got, _numpy_weighted_tps_2d(x, y, wt, 0.1, p), rtol=1e-8,
                               atol=1e-8)


@pytest.mark.parametrize("method", ["tps", "tpsn"])
def test_weight_zero_equals_removing_the_point(method):
    rng = np.random.default_rng(5)
    x = rng.uniform(size=(10, 3)).astype(np.float32)
    y = (x + 0.05 * rng.normal(size=x.shape)).astype(np.float32)
    y[3] += 0.5                                          # an outlier pair, weighted out
    u = np.tile(np.float32([0, 0, 1]), (10, 1))
    wt = np.ones(10, np.float32)
    wt[3] = 0.0
    keep = np.arange(10) != 3
    kw = dict(method=method, bend_final=1e-2)
    if method == "tps":
        full = tj.register(tj.Cloud.create(x, weights=wt), y, **kw)
        ref = tj.register(x[keep], y[keep], **kw)
    else:
        full = tj.register(tj.Cloud.create(x, u, weights=wt), tj.Cloud.create(y, u), **kw)
        # the point goes, its normal site stays: point weights weigh the point term only
        ref = tj.register(tj.Cloud.create(x[keep], u, sites=x), tj.Cloud.create(y[keep], u,
                                                                            sites=y), **kw)
    probe = rng.uniform(size=(7, 3)).astype(np.float32)
    np.testing.assert_allclose(full.transform(probe), ref.transform(probe), atol=2e-5)
    heavy = tj.register(tj.Cloud.create(x, u, weights=np.ones(10)) if method == "tpsn"
                        else x, tj.Cloud.create(y, u) if method == "tpsn" else y, **kw)
    assert not np.allclose(heavy.transform(probe), ref.transform(probe), atol=1e-3)


def test_weights_are_checked_and_refused_where_the_objective_has_none():
    with pytest.raises(ValueError, match="weights must have shape"):
        tj.Cloud.create(X, weights=np.ones(11))
    with pytest.raises(ValueError, match=r"source.weights must be >= 0"):
        tj.register(tj.Cloud.create(X, weights=-np.ones(12)), Y, method="tps")
    with pytest.raises(ValueError, match="source.weights contains NaN"):
        tj.register(tj.Cloud.create(X, weights=np.full(12, np.nan)), Y, method="tps")
    with pytest.raises(TypeError, match="source.weights must be real"):
        tj.register(tj.Cloud.create(X, weights=np.ones(12) * 1j), Y, method="tps")
    with pytest.raises(ValueError, match="correspondence mass"):
        tj.register(tj.Cloud.create(X, weights=np.ones(12)), Y, method="tps-rpm-bij")


# ---- 5. unknown arguments: the function called, and the closest name ---------------------------

UNKNOWN = [
    (lambda: tj.tps_rpm_bij(X, Y, bogus=1), "tps_rpm_bij() got an unknown argument 'bogus'", None),
    (lambda: tj.register(X, Y, n_iters=3), "register() got an unknown argument 'n_iters'",
     "n_iter"),
    (lambda: tj.tps_rpm(X, Y, temp_fnal=1e-3), "tps_rpm() got an unknown argument 'temp_fnal'",
     "temp_final"),
    (lambda: tj.tpsn_rpm(tj.Cloud.create(X, U), tj.Cloud.create(Y, U), normal_tmp_init=0.5),
     "tpsn_rpm() got an unknown argument 'normal_tmp_init'", "normal_temp_init"),
    (lambda: tj.register(X, Y, batches="sources"), "register() got an unknown argument",
     "batch"),
    (lambda: tj.Config(method="auto").replace(sinkhorn_iter=3), "Config has no field",
     "sinkhorn_iters"),
    (lambda: tj.Params.default().replace(bend_fnal=1.0), "Params has no field", "bend_final"),
]


@pytest.mark.parametrize("call,text,closest", UNKNOWN, ids=[u[1][:30] for u in UNKNOWN])
def test_unknown_arguments_name_the_function_and_the_closest_field(call, text, closest):
    with pytest.raises(TypeError) as info:
        call()
    msg = str(info.value)
    assert text in msg, msg
    if closest is not None:
        assert f"did you mean '{closest}'" in msg, msg
    assert "rigid_temp_init" not in msg and len(msg) < 300, msg   # no wall of field names


# ---- 6. max_points for every point method ----------------------------------------------------

@pytest.mark.parametrize("method", ["auto", "tps-rpm", "tps-rpm-bij"])
def test_max_points_works_for_every_point_method(method):
    rng = np.random.default_rng(6)
    x = rng.uniform(size=(40, 3)).astype(np.float32)
    y = (x + [0.05, 0.0, 0.0]).astype(np.float32)
    kw = dict(method=method, n_iter=6, **(dict(rigid_iter=0) if method == "auto" else {}))
    whole = tj.register(x, y, max_points=40, **kw)      # subsets are the clouds: no refit
    np.testing.assert_allclose(whole.transform(x), tj.register(x, y, **kw).transform(x),
                               atol=1e-4)
    sub = tj.register(x, y, max_points=16, **kw)
    assert len(sub.source_index) == 16 and len(sub.target_index) == 16
    assert sub.correspondence.shape == (16, 16)
    err = np.abs(np.asarray(sub.transform(x)) - y).mean()
    assert np.isfinite(err) and err < 0.5 * np.abs(x - y).mean(), err


@pytest.mark.parametrize("method", ["tps", "tpsn-rpm"])
def test_max_points_is_refused_for_methods_without_dense_point_assignment(method):
    with pytest.raises(ValueError, match="max_points"):
        tj.Config(method=method, max_points=20)


# ---- 7. the version and the migration table ---------------------------------------------------

def test_version_is_0_2_0_everywhere_and_the_changelog_has_its_migration_table():
    import pathlib
    import re
    root = pathlib.Path(__file__).resolve().parents[1]
    pyproject = (root / "pyproject.toml").read_text()
    assert re.search(r'^version = "0\.2\.0"$', pyproject, re.M)
    assert tj.__version__ == "0.2.0"
    log = (root / "CHANGELOG.md").read_text()
    section = log.split("## 0.2.0", 1)[1].split("\n## ", 1)[0]
    assert "| 0.1 | 0.2 |" in section
    for old in ("tps_rpm_bij_subsampled", "register_batch", "normalize=True", "transform_normals",
                "fit_tpsn", "weights=w"):
        assert old in section, old


# ---- complex values are refused in every array argument ---------------------------------------

def _complex_cases(tmp):
    C = lambda a: np.asarray(a).astype(complex)  # noqa: E731
    rng = np.random.default_rng(0)
    sp = tj.fit_tps(X, Y, bend_coef=0.1)
    reg = tj.register(X, Y, method="tps")
    P4 = np.tile(np.eye(4, dtype=np.float32), (5, 1, 1))
    LP = -np.ones((12, 12), np.float32)
    COST = rng.uniform(size=(5, 6))
    cases = {
     "sinkhorn log_p": lambda: tj.outlier_sinkhorn(C(LP), row_prior=0.1, col_prior=0.1, outlier_frac=0.01),
     "sinkhorn row_prior vec": lambda: tj.outlier_sinkhorn(LP, row_prior=C(np.full(12, 0.1)), col_prior=0.1, outlier_frac=0.01),
     "sinkhorn col_prior vec": lambda: tj.outlier_sinkhorn(LP, row_prior=0.1, col_prior=C(np.full(12, 0.1)), outlier_frac=0.01),
     "sinkhorn row_prior": lambda: tj.outlier_sinkhorn(LP, row_prior=0.1+0j, col_prior=0.1, outlier_frac=0.01),
     "sinkhorn frac": lambda: tj.outlier_sinkhorn(LP, row_prior=0.1, col_prior=0.1, outlier_frac=0.01+0j),
     "sinkhorn row_mask": lambda: tj.outlier_sinkhorn(LP, row_prior=0.1, col_prior=0.1, outlier_frac=0.01, row_mask=C(np.ones(12))),
     "fit_tps weights": lambda: tj.fit_tps(X, Y, bend_coef=0.1, weights=C(np.ones(12))),
     "fit_tps mask": lambda: tj.fit_tps(X, Y, bend_coef=0.1, mask=C(np.ones(12))),
     "fit_tpsn normals": lambda: tj.fit_tpsn(X, Y, X, C(U), U, bend_coef=0.1),
     "fit_tpsn target_normals": lambda: tj.fit_tpsn(X, Y, X, U, C(U), bend_coef=0.1),
     "fit_tpsn sites": lambda: tj.fit_tpsn(X, Y, C(X), U, U, bend_coef=0.1),
     "fit_tpsn normal_weights": lambda: tj.fit_tpsn(X, Y, X, U, U, bend_coef=0.1, normal_weights=C(np.ones(12))),
     "fit_tpsn normal_coef": lambda: tj.fit_tpsn(X, Y, X, U, U, bend_coef=0.1, normal_coef=1+0j),
     "register source": lambda: tj.register(C(X), Y),
     "register mask": lambda: tj.register(tj.Cloud(X, C(np.ones(12))), Y),
     "register normals": lambda: tj.register(tj.Cloud.create(X, C(U)), tj.Cloud.create(Y, U), method="tpsn-rpm", n_iter=2),
     "register normal_mask": lambda: tj.register(tj.Cloud(X, np.ones(12, bool), X, U, C(np.ones(12))), tj.Cloud.create(Y, U), method="tpsn-rpm", n_iter=2),
     "register weights": lambda: tj.register(tj.Cloud.create(X, weights=C(np.ones(12))), Y, method="tps"),
     "register temp_init": lambda: tj.register(X, Y, temp_init=1+0j),
     "register log_prior": lambda: tj.tps_rpm(X, Y, log_prior=C(LP), n_iter=2),
     "Params.replace": lambda: tj.Params.default().replace(bend_init=1j),
     "transform points": lambda: reg.transform(C(X)),
     "transform_vectors": lambda: reg.transform_vectors(X, C(U)),
     "transform_normals": lambda: reg.transform_normals(X, C(U)),
     "transform_poses": lambda: reg.transform_poses(C(P4)),
     "jacobian": lambda: reg.jacobian(C(X)),
     "warp_points": lambda: tj.warp_points(sp, C(X)),
     "warp_vectors pts": lambda: tj.warp_vectors(sp, C(X), U),
     "warp_vectors vec": lambda: tj.warp_vectors(sp, X, C(U)),
     "warp_poses": lambda: tj.warp_poses(sp, C(P4)),
     "warp_jacobian": lambda: tj.warp_jacobian(sp, C(X)),
     "dtw": lambda: tj.dtw(C(COST)),
     "soft_dtw": lambda: tj.soft_dtw(C(COST), 0.1),
     "soft_dtw gamma": lambda: tj.soft_dtw(COST, 0.1+0j),
     "dtw len_a": lambda: tj.dtw(COST, len_a=np.complex64(3)),
     "trajectory_cost_matrix": lambda: tj.trajectory_cost_matrix({"position": C(X[:5])}, {"position": X[:6]}),
     "trajectory_cost_matrix w": lambda: tj.trajectory_cost_matrix({"position": X[:5]}, {"position": X[:6]}, {"position": 1+0j}),
     "nearest_rotation": lambda: tj.nearest_rotation(C(np.eye(3))),
     "farthest": lambda: tj.farthest_point_indices(C(X), 3),
     "voxel": lambda: clouds.voxel_downsample(C(X), 0.1),
     "voxel size": lambda: clouds.voxel_downsample(X, 0.1+0j),
     "estimate_normals": lambda: clouds.estimate_normals(C(X), 0.5),
     "estimate_normals viewpoint": lambda: clouds.estimate_normals(X, 0.5, orient="viewpoint", viewpoint=C(np.zeros(3))),
     "with_normals": lambda: clouds.with_normals(C(X)),
     "with_normals radius": lambda: clouds.with_normals(X, 0.5+0j),
     "select_normal_sites": lambda: clouds.select_normal_sites(C(X), Y),
     "select_normal_sites near": lambda: clouds.select_normal_sites(X, C(Y)),
     "pad_clouds": lambda: clouds.pad_clouds([C(X)]),
     "save_cloud": lambda: clouds.save_cloud(str(tmp), C(X)),
     "save_cloud normals": lambda: clouds.save_cloud(str(tmp), X, C(U)),
     "Cloud.create+register sites": lambda: tj.register(tj.Cloud.create(X, U, sites=C(X)), tj.Cloud.create(Y, U), method="tpsn-rpm", n_iter=2),
     "kernel_matrix": lambda: tj.kernel_matrix(C(X), X, "tps"),
     "pairwise_sqdist": lambda: tj.pairwise_sqdist(C(X), X),
     "kernel_value": lambda: tj.kernel_value(C(np.ones(3)), 3),
     "affine_spline": lambda: tj.affine_spline(C(X), np.eye(3), np.zeros(3)),
     "AffineMap": lambda: tj.warp_points(tj.AffineMap(C(np.eye(3)), np.zeros(3)), X),
     "impedance q": lambda: tj.learn_impedance(C(rng.normal(size=(2, 6, 3))), rng.normal(size=(2, 6, 3)), dt=0.1, kp0=np.eye(3), kv0=np.eye(3)),
     "impedance_torque": lambda: tj.impedance_torque(C(np.eye(7)), np.eye(7), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros((6, 7)), np.zeros(6)),
     "joint_space_gains": lambda: tj.joint_space_gains(C(np.zeros((4, 6, 7))), np.zeros((4, 6, 6)), np.eye(7)),
     "compose": lambda: tj.warp_points(tj.compose(sp, tj.AffineMap(np.eye(3) * (1+0j), np.zeros(3))), X),
    }
    return cases


COMPLEX_NAMES = sorted(_complex_cases("unused.npy"))


@pytest.mark.parametrize("name", COMPLEX_NAMES)
def test_complex_input_is_refused(name, tmp_path):
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the extent / match warnings of the valid argument
        with pytest.raises(TypeError, match="real|complex"):
            _complex_cases(tmp_path / "c.npy")[name]()


# ---- errors name the argument the user got wrong ----------------------------------------------

def _spline():
    return tj.fit_tps(X, Y, bend_coef=0.1)


def _multidemo(**kw):
    trajs = np.stack([X[:6], X[:6] + 0.01])
    return tj.trajectory_aware_registration(np.stack([X, X]), trajs, Y, n_steps=2, **kw)


NAMING = [
    (lambda: tj.tps_rpm(X, Y, temp_final=-1.0), "temp_final"),
    (lambda: tj.tps_rpm(X, Y, temp_init=np.nan), "temp_init"),
    (lambda: tj.tps_rpm(X, Y, bend_final=0.0), "bend_final"),
    (lambda: tj.tpsn_rpm(tj.Cloud.create(X, U), tj.Cloud.create(Y, U), normal_temp_final=-1.0),
     "normal_temp_final"),
    (lambda: tj.tpsn_rpm(tj.Cloud.create(X, U), tj.Cloud.create(Y, U), beta_init=-1.0),
     "beta_init"),
    (lambda: _multidemo(init_bend=(0.1, -1.0)), "init_bend[1]"),
    (lambda: _multidemo(init_temp=(np.nan, 1e-4)), "init_temp[0]"),
    (lambda: _multidemo(init_temp=(1e-4, 1e-2)), "init_temp"),
    (lambda: tj.warp_poses(_spline(), np.tile(np.eye(3), (4, 1, 1))), "poses"),
    (lambda: tj.register(X, Y, method="tps").transform_poses(np.tile(np.eye(3), (4, 1, 1))),
     "poses"),
    (lambda: tj.warp_poses(_spline(), np.tile(np.eye(5), (4, 1, 1))), "poses"),
    (lambda: tj.register(X, Y, method="tps").transform_normals(X, U[:5]), "normals"),
    (lambda: tj.warp_vectors(_spline(), X, U[:5]), "vectors"),
]


@pytest.mark.parametrize("call,name", NAMING, ids=[f"{n}-{i}" for i, (_, n) in enumerate(NAMING)])
def test_the_message_names_the_argument_that_is_wrong(call, name):
    with pytest.raises(ValueError) as info:
        call()
    first = str(info.value).split()[0]
    assert first == name or first.startswith(name + "[") or first.startswith(name), str(info.value)


# ---- memory: the documented MemoryError before allocating, under the process's own cap -------

@pytest.mark.parametrize("call", ["dtw", "soft_dtw", "register", "cost_matrix"])
def test_a_process_memory_cap_gives_the_documented_memory_error(call, monkeypatch):
    import resource
    real = resource.getrlimit
    cap = 150 * 2 ** 20                                   # ulimit -v of 150 MiB

    def capped(which):
        return (cap, resource.RLIM_INFINITY) if which == resource.RLIMIT_AS else real(which)

    monkeypatch.delenv("TPSN_JAX_MEMORY_LIMIT", raising=False)
    monkeypatch.setattr(resource, "getrlimit", capped)
    assert validate.memory_limit() <= cap
    cost = np.ones((3000, 3000), np.float32)              # DTW needs about 0.4 GiB
    big = np.random.default_rng(0).uniform(size=(3000, 3)).astype(np.float32)
    calls = {"dtw": lambda: tj.dtw(cost), "soft_dtw": lambda: tj.soft_dtw(cost, 0.1),
             "register": lambda: tj.register(big, big),
             "cost_matrix": lambda: tj.trajectory_cost_matrix({"position": np.zeros((3000, 3))},
                                                              {"position": np.zeros((3000, 3))})}
    with pytest.raises(MemoryError, match="GiB"):
        calls[call]()


# ---- the range rule: refuse what overflows or cannot be represented, accept the rest ---------

MAX32, TINY32 = float(np.finfo(np.float32).max), float(np.finfo(np.float32).tiny)
LOGITS = np.random.default_rng(8).normal(size=(6, 7)).astype(np.float32)


def _rows_are_distributions(corr_nm):
    corr = np.asarray(corr_nm, np.float64)
    return bool(np.all(np.isfinite(corr)) and np.all(corr >= 0)
                and np.all(corr.sum(axis=1) <= 1 + 1e-5))


def _soft_dtw_numpy(cost, gamma):
    """Independent float64 soft-DTW (Cuturi and Blondel's recursion)."""
    t1, t2 = cost.shape
    r = np.full((t1 + 1, t2 + 1), np.inf)
    r[0, 0] = 0.0
    for i in range(1, t1 + 1):
        for j in range(1, t2 + 1):
            prev = np.array([r[i - 1, j - 1], r[i - 1, j], r[i, j - 1]])
            lo = prev.min()
            soft = lo - gamma * np.log(np.sum(np.exp(-(prev - lo) / gamma)))
            r[i, j] = cost[i - 1, j - 1] + soft
    return r[t1, t2]


EDGES_OK = {  # finite and meaningful results the old blanket magnitude refused
    "sinkhorn logits 1e36": lambda: _rows_are_distributions(tj.outlier_sinkhorn(
        LOGITS * 1e36, row_prior=0.1, col_prior=0.1, outlier_frac=0.01)),
    "sinkhorn logits max/32": lambda: _rows_are_distributions(tj.outlier_sinkhorn(
        LOGITS / np.abs(LOGITS).max() * (MAX32 / 32), row_prior=0.1, col_prior=0.1,
        outlier_frac=0.01)),
    "sinkhorn priors 2 tiny": lambda: _rows_are_distributions(tj.outlier_sinkhorn(
        LOGITS, row_prior=np.full(6, 2 * TINY32), col_prior=2 * TINY32, outlier_frac=2 * TINY32)),
    "tps_rpm outlier_prior 1e-30": lambda: np.isfinite(np.asarray(tj.tps_rpm(
        X, Y, outlier_prior=1e-30, outlier_frac=1e-30, n_iter=3).transform(X))).all(),
    "tps_rpm_bij log_prior 1e20": lambda: np.isfinite(np.asarray(tj.tps_rpm_bij(
        X, Y, log_prior=np.eye(12) * 1e20, n_iter=3).transform(X))).all(),
    "tpsn_rpm normal_outlier_prior 1e-30": lambda: np.isfinite(np.asarray(tj.tpsn_rpm(
        tj.Cloud.create(X, U), tj.Cloud.create(Y, U), normal_outlier_prior=1e-30,
        n_iter=3).transform(X))).all(),
    "then_tpsn normal_gate 1e30": lambda: np.isfinite(np.asarray(tj.tps_rpm_then_tpsn(
        tj.Cloud.create(X, U), tj.Cloud.create(Y, U), normal_gate=1e30,
        n_iter=3).transform(X))).all(),
    "elongated 1e9 auto": lambda: np.isfinite(np.asarray(tj.register(
        ELONG, ELONG + [1e5, 0, 0], n_iter=4).transform(ELONG))).all(),
    "elongated 1e9 fit_tps": lambda: np.isfinite(np.asarray(tj.fit_tps(
        ELONG, ELONG * 1.01, bend_coef=1e-3)(ELONG))).all(),
}
ELONG = np.c_[1e7 * RNG.uniform(size=30), 1e-2 * RNG.uniform(size=(30, 2))].astype(np.float32)


@pytest.mark.parametrize("name", sorted(EDGES_OK))
def test_values_the_computation_can_represent_are_accepted(name):
    assert EDGES_OK[name]()


@pytest.mark.parametrize("gamma", [1e-3, 1.0, 1e10, 1e30])
def test_soft_dtw_matches_numpy_up_to_large_gamma(gamma):
    cost = np.random.default_rng(9).uniform(size=(7, 9))
    got = float(tj.soft_dtw(cost.astype(np.float32), gamma))
    np.testing.assert_allclose(got, _soft_dtw_numpy(cost, gamma), rtol=2e-5)


EDGES_REFUSED = {  # (call, argument named, words of the message)
    "sinkhorn logits max/8": (lambda: tj.outlier_sinkhorn(
        LOGITS / np.abs(LOGITS).max() * (MAX32 / 8), row_prior=0.1, col_prior=0.1,
        outlier_frac=0.01), "log_p", "overflow"),
    "sinkhorn prior subnormal": (lambda: tj.outlier_sinkhorn(
        LOGITS, row_prior=1e-40, col_prior=0.1, outlier_frac=0.01), "row_prior", "floor"),
    "sinkhorn prior vector subnormal": (lambda: tj.outlier_sinkhorn(
        LOGITS, row_prior=np.full(6, 1e-40), col_prior=0.1, outlier_frac=0.01), "row_prior",
        "floor"),
    "outlier_frac subnormal": (lambda: tj.tps_rpm(X, Y, outlier_frac=1e-40, n_iter=2),
                               "outlier_frac", "floor"),
    "outlier_prior near max": (lambda: tj.tps_rpm(X, Y, outlier_prior=1e36, n_iter=2),
                               "outlier_prior", "range"),
    "soft_dtw gamma beyond the sum": (lambda: tj.soft_dtw(np.ones((7, 9), np.float32), 1e37),
                                      "gamma", "represent"),
    "soft_dtw gamma below floor": (lambda: tj.soft_dtw(np.ones((7, 9), np.float32), 1e-30),
                                   "gamma", "floor"),
}


@pytest.mark.parametrize("name", sorted(EDGES_REFUSED))
def test_values_that_would_overflow_or_flush_are_refused(name):
    call, arg, word = EDGES_REFUSED[name]
    with pytest.raises(ValueError) as info:
        call()
    assert arg in str(info.value) and word in str(info.value), str(info.value)
