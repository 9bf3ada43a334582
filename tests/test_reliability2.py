"""Reliability, second pass: one table per failure class of docs/RELIABILITY.md section 6
(range rule, hyper-parameter floor, impedance, transfer/multi-demo arguments, DTW features,
warps, DTW bands and memory, contracts, files, saved registrations, the command line)."""

import os

import jax
import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax import cli, clouds
from tpsn_jax._src import dtw as dtw_mod
from tpsn_jax._src import validate

RNG = np.random.default_rng(21)
X = (RNG.uniform(0.0, 0.3, (12, 3)) + 0.5).astype(np.float32)
Y = (X + 0.01).astype(np.float32)
U = np.tile(np.float32([[0.0, 0.0, 1.0]]), (12, 1))
X2 = X[:, :2].copy()
POSES = np.tile(np.eye(4, dtype=np.float32), (6, 1, 1))
POSES[:, :3, 3] = X[:6]
COST = RNG.uniform(size=(5, 6)).astype(np.float32)
LIMIT32, FLOOR32 = validate.safe_range(np.float32)
FAST = dict(n_iter=2)


def _finite(*trees):
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for t in trees
               for a in jax.tree_util.tree_leaves(t))


def _big(a, value, index=(0, 0)):
    a = np.array(a, np.float64)
    a[index] = value
    return a


@pytest.fixture(scope="module")
def spline():
    return tj.fit_tps(X, Y, bend_coef=0.1)


@pytest.fixture(scope="module")
def reg():
    return tj.register(X, Y, method="tps-rpm-bij", n_iter=2)


# ---- class 1: finite values beyond the safe range are refused, never NaN ---------------------

def test_safe_range_constants():
    assert validate.safe_range(np.float32) == (1e8, 1e-18)
    assert validate.safe_range(np.float64) == (1e75, 1e-153)


def _transfer(**over):
    k = 2
    base = dict(demo_clouds=np.stack([X, X]), demo_poses=np.stack([POSES, POSES]),
                demo_forces=np.zeros((k, 6, 3), np.float32), test_cloud=Y, dt=0.1,
                kp0=np.eye(3) * 100, kv0=np.eye(3) * 10)
    base.update(over)
    return tj.transfer_demos(base.pop("demo_clouds"), base.pop("demo_poses"),
                             base.pop("demo_forces"), base.pop("test_cloud"), **base)


def _multidemo(**over):
    base = dict(demo_clouds=np.stack([X, X]), demo_trajectories=np.stack([X[:6], X[:6]]),
                test_cloud=Y, n_steps=1, init_n_iter=2)
    base.update(over)
    return tj.trajectory_aware_registration(base.pop("demo_clouds"),
                                            base.pop("demo_trajectories"),
                                            base.pop("test_cloud"), **base)


OVERFLOW = {  # name -> call with one value of magnitude v (log-domain values -- priors,
    # log_prior, log_p -- and soft-DTW's gamma have their own edges: tests/test_reliability3.py)
    "fit_tps x": lambda v, s: tj.fit_tps(_big(X, v), Y, bend_coef=0.1),
    "fit_tps y": lambda v, s: tj.fit_tps(X, _big(Y, v), bend_coef=0.1),
    "fit_tps bend_coef": lambda v, s: tj.fit_tps(X, Y, bend_coef=v),
    "fit_tps rot_coef": lambda v, s: tj.fit_tps(X, Y, bend_coef=0.1, rot_coef=v),
    "fit_tps weights": lambda v, s: tj.fit_tps(X, Y, bend_coef=0.1, weights=_big(np.ones(12), v, 0)),
    "fit_tpsn normals": lambda v, s: tj.fit_tpsn(X, Y, X, _big(U, v), U, bend_coef=0.1),
    "tps_rpm x": lambda v, s: tj.tps_rpm(_big(X, v), Y, **FAST),
    "tps_rpm_bij x": lambda v, s: tj.tps_rpm_bij(_big(X, v), Y, **FAST),
    "tps_rpm_bij normalize": lambda v, s: tj.tps_rpm_bij(_big(X, v), Y, normalize=True, **FAST),
    "tps_rpm_bij temp_init": lambda v, s: tj.tps_rpm_bij(X, Y, temp_init=v, **FAST),
    "tps_rpm_bij rot_coef": lambda v, s: tj.tps_rpm_bij(X, Y, rot_coef=v, **FAST),
    "tpsn_rpm normals": lambda v, s: tj.tpsn_rpm(tj.Cloud.create(X, _big(U, v)),
                                                 tj.Cloud.create(Y, U), **FAST),
    "tps_rpma eps": lambda v, s: tj.tps_rpma(tj.Cloud.create(X, U), tj.Cloud.create(Y, U), eps=v,
                                             **FAST),
    "tps_rpm remat x": lambda v, s: tj.tps_rpm(_big(X, v), Y, grad_mode="remat", **FAST),
    "subsampled x": lambda v, s: tj.tps_rpm_bij(_big(X, v), Y, max_points=8, **FAST),
    "register x": lambda v, s: tj.register(_big(X, v), Y, n_iter=2),
    "register tps-rpm temp": lambda v, s: tj.register(X, Y, method="tps-rpm", temp_init=v, n_iter=2),
    "register sources batch": lambda v, s: tj.register([X, _big(X, v)], Y, batch="sources",
                                                       n_iter=2),
    "Registration.transform": lambda v, s: s["reg"].transform(_big(X, v)),
    "Registration.transform_poses": lambda v, s: s["reg"].transform_poses(_big(POSES, v, (0, 0, 3))),
    "warp_points": lambda v, s: tj.warp_points(s["f"], _big(X, v)),
    "warp_poses": lambda v, s: tj.warp_poses(s["f"], _big(POSES, v, (0, 0, 3))),
    "warp_vectors": lambda v, s: tj.warp_vectors(s["f"], X, _big(U, v)),
    "warp_jacobian": lambda v, s: tj.warp_jacobian(s["f"], _big(X, v)),
    "dtw cost": lambda v, s: tj.dtw(_big(COST, v)),
    "trajectory_cost_matrix": lambda v, s: tj.trajectory_cost_matrix(
        {"position": _big(X, v)}, {"position": X}),
    "learn_impedance q": lambda v, s: tj.learn_impedance(
        _big(RNG.normal(size=(3, 8, 3)), v, (0, 0, 0)), RNG.normal(size=(3, 8, 3)), dt=0.1,
        kp0=np.eye(3), kv0=np.eye(3)),
    "learn_impedance kp0": lambda v, s: tj.learn_impedance(
        RNG.normal(size=(3, 8, 3)), RNG.normal(size=(3, 8, 3)), dt=0.1, kp0=np.eye(3) * v,
        kv0=np.eye(3)),
    "transfer_demos poses": lambda v, s: _transfer(demo_poses=np.stack([_big(POSES, v, (0, 0, 3)), POSES])),
    "transfer_demos forces": lambda v, s: _transfer(demo_forces=_big(np.zeros((2, 6, 3)), v, (0, 0, 0))),
    "trajectory_aware clouds": lambda v, s: _multidemo(demo_clouds=np.stack([_big(X, v), X])),
    "trajectory_aware trajectories": lambda v, s: _multidemo(
        demo_trajectories=np.stack([_big(X[:6], v), X[:6]])),
}


@pytest.mark.parametrize("value", [1e20, 1e30])
@pytest.mark.parametrize("name", sorted(OVERFLOW))
def test_values_beyond_the_safe_range_are_refused(name, value, spline, reg):
    with pytest.raises(ValueError, match="safe range"):
        OVERFLOW[name](value, dict(f=spline, reg=reg))


EDGE = {  # values at the safe range's edge give finite results
    "fit_tps one coordinate": lambda: tj.fit_tps(_big(X, 0.9 * LIMIT32), Y, bend_coef=0.1)(X),
    "fit_tps scaled cloud": lambda: tj.fit_tps(X * 1e7, Y * 1e7, bend_coef=0.1)(X * 1e7),
    "tps_rpm_bij one coordinate": lambda: tj.tps_rpm_bij(_big(X, 0.9 * LIMIT32), Y, **FAST).cost,
    "tps_rpm_bij normalize": lambda: tj.tps_rpm_bij(_big(X, 0.9 * LIMIT32), Y, normalize=True,
                                                    temp_init=1.0, temp_final=1e-2, rot_coef=1e3,
                                                    **FAST).cost,
    "tps_rpm_bij rot_coef": lambda: tj.tps_rpm_bij(X, Y, rot_coef=0.9 * LIMIT32, **FAST).cost,
    "tps_rpm_bij temp": lambda: tj.tps_rpm_bij(X, Y, temp_init=0.9 * LIMIT32, **FAST).cost,
    "tps_rpm_bij floor temp": lambda: tj.tps_rpm_bij(X, Y, temp_init=2 * FLOOR32,
                                                     temp_final=FLOOR32, **FAST).cost,
    "tps_rpm_bij floor bend": lambda: tj.tps_rpm_bij(X, Y, bend_init=2 * FLOOR32,
                                                     bend_final=FLOOR32, **FAST).cost,
    "soft_dtw floor gamma": lambda: tj.soft_dtw(COST, FLOOR32),
    "warp_points edge": lambda: tj.warp_points(tj.fit_tps(X, Y, bend_coef=0.1),
                                               np.full((2, 3), 0.9 * LIMIT32, np.float32)),
}


@pytest.mark.parametrize("name", sorted(EDGE))
def test_values_at_the_edge_of_the_safe_range_stay_finite(name):
    assert _finite(EDGE[name]())


def test_float64_has_its_own_wider_range():
    with jax.enable_x64(True):
        f = tj.fit_tps(_big(X, 1e20), np.asarray(Y, np.float64), bend_coef=0.1)
        assert _finite(f(np.asarray(X, np.float64)))


# ---- class 2: tiny hyper-parameters below the floor ---------------------------------------

FLOOR_CASES = {
    "temp_final": lambda v: tj.tps_rpm_bij(X, Y, temp_final=v, **FAST),
    "bend_final": lambda v: tj.tps_rpm(X, Y, bend_final=v, **FAST),
    "normal_temp_final": lambda v: tj.tpsn_rpm(tj.Cloud.create(X, U), tj.Cloud.create(Y, U),
                                               normal_temp_final=v, **FAST),
    "beta_init": lambda v: tj.tpsn_rpm(tj.Cloud.create(X, U), tj.Cloud.create(Y, U), beta_init=v,
                                       **FAST),
    "bend_coef": lambda v: tj.fit_tps(X, Y, bend_coef=v),
    "rot_coef": lambda v: tj.fit_tps(X, Y, bend_coef=0.1, rot_coef=v),
    "gamma": lambda v: tj.soft_dtw(COST, v),
    "sigma": lambda v: tj.learn_impedance(RNG.normal(size=(2, 5, 3)), RNG.normal(size=(2, 5, 3)),
                                          dt=0.1, sigma=v, kp0=np.eye(3), kv0=np.eye(3)),
    "dt": lambda v: tj.learn_impedance(RNG.normal(size=(2, 5, 3)), RNG.normal(size=(2, 5, 3)),
                                       dt=v, kp0=np.eye(3), kv0=np.eye(3)),
    "weight_sigma": lambda v: _multidemo(weight_sigma=v),
    "bend_coef (multidemo)": lambda v: _multidemo(bend_coef=v),
    "dt (transfer)": lambda v: _transfer(dt=v),
}


@pytest.mark.parametrize("value", [1e-40, 1e-39, 1e-30, 1e-20])
@pytest.mark.parametrize("name", sorted(FLOOR_CASES))
def test_hyper_parameters_below_the_floor_are_refused(name, value):
    with pytest.raises(ValueError, match="below the floor") as info:
        FLOOR_CASES[name](value)
    assert name.split(" ")[0] in str(info.value)


def test_the_floor_is_relative_to_float64_under_x64():
    with jax.enable_x64(True):
        f = tj.fit_tps(np.asarray(X, np.float64), np.asarray(Y, np.float64), bend_coef=1e-40)
        assert _finite(f.w_nd)


# normalize=True takes the hyper-parameters in unit-box units: at any cloud scale they are the
# values the range rule checks, and the clouds follow the range rule themselves.
NORMALIZE_BAD = [  # (cloud scale, keywords, the one out of range)
    (1e-6, dict(temp_init=1e20), "temp_init"), (1e-6, dict(rot_coef=1e20), "rot_coef"),
    (1e-12, dict(bend_init=1e20), "bend_init"),
    (1e-18, dict(temp_init=1e-4, temp_final=1e-20), "temp_final"),
]


@pytest.mark.parametrize("scale,kw,name", NORMALIZE_BAD)
def test_normalize_refuses_unit_box_parameters_out_of_range(scale, kw, name):
    with pytest.raises(ValueError, match="safe range|below the floor") as info:
        tj.tps_rpm_bij(X * scale, Y * scale, normalize=True, **FAST, **kw)
    assert name in str(info.value)


@pytest.mark.parametrize("scale", [1e-12, 1e-15, 1e-18, 1e7])
def test_normalize_registers_float32_clouds_at_any_scale(scale):
    """The unit box makes the scale irrelevant: the same warp (in the caller's units) as at 1."""
    one = np.asarray(tj.tps_rpm_bij(X, Y, normalize=True, **FAST).warp(X))
    got = tj.tps_rpm_bij(X * np.float32(scale), Y * np.float32(scale), normalize=True, **FAST)
    assert _finite(got)
    np.testing.assert_allclose(np.asarray(got.warp(X * np.float32(scale))) / scale, one,
                               atol=1e-4 * 0.3)


# ---- class 3: learn_impedance -----------------------------------------------------------

def _imp(q=None, u=None, **kw):
    q = RNG.normal(size=(3, 8, 3)) if q is None else q
    u = RNG.normal(size=(3, 8, 3)) if u is None else u
    base = dict(dt=0.1, kp0=np.eye(3) * 100.0, kv0=np.eye(3) * 10.0)
    base.update(kw)
    return tj.learn_impedance(q, u, **base)


IMPEDANCE_BAD = [
    (dict(kp0=np.full((3, 3), np.nan)), ValueError, "kp0"),
    (dict(kp0="stiff"), TypeError, "kp0"),
    (dict(kp0=np.eye(2)), ValueError, "kp0"),
    (dict(kv0=np.full((3, 3), np.inf)), ValueError, "kv0"),
    (dict(kv0=None), TypeError, "kv0"),
    (dict(q=np.zeros((0, 8, 3)), u=np.zeros((0, 8, 3))), ValueError, "non-empty"),
    (dict(q=np.zeros((3, 8, 0)), u=np.zeros((3, 8, 3)), clip="none"), ValueError, "non-empty"),
    (dict(u=np.zeros((3, 8, 0)), clip="none"), ValueError, "non-empty"),
    (dict(q=np.zeros((3, 0, 3)), u=np.zeros((3, 0, 3))), ValueError, "non-empty"),
    (dict(dt=1e-18, q=RNG.normal(size=(3, 8, 3)) * 1e3), ValueError, "velocities"),
    (dict(w_p=-1.0), ValueError, "w_p"),
    (dict(sigma=np.nan), ValueError, "sigma"),
    (dict(dt=1j), TypeError, "dt"),
]


@pytest.mark.parametrize("kw,exc,text", IMPEDANCE_BAD)
def test_learn_impedance_bad_input(kw, exc, text):
    with pytest.raises(exc, match=text):
        _imp(**kw)


SINGULAR = {  # degenerate demonstrations: finite gains, the prior gain where nothing moves
    "at rest": dict(q=np.zeros((3, 8, 3)), u=np.zeros((3, 8, 3))),
    "at rest, one demo": dict(q=np.ones((1, 8, 3)), u=np.zeros((1, 8, 3))),
    "one demo, per step": dict(q=RNG.normal(size=(1, 8, 3)), u=RNG.normal(size=(1, 8, 3)), sigma=0.0),
    "one demo, zero prior weights": dict(q=RNG.normal(size=(1, 8, 3)), u=RNG.normal(size=(1, 8, 3)),
                                         w_p=0.0, w_v=0.0, w_u=0.0),
    "no prior, at rest": dict(q=np.zeros((2, 8, 3)), u=np.zeros((2, 8, 3)), w_p=0.0, w_v=0.0),
    "moves along x only": dict(q=np.concatenate([RNG.normal(size=(3, 8, 1)), np.zeros((3, 8, 2))], -1)),
    "identical demos": dict(q=np.repeat(RNG.normal(size=(1, 8, 3)), 3, 0), u=np.zeros((3, 8, 3))),
}


@pytest.mark.parametrize("name", sorted(SINGULAR))
def test_learn_impedance_singular_covariances_give_finite_gains(name):
    res = _imp(**SINGULAR[name])
    assert _finite(res)
    if name.startswith("at rest"):
        np.testing.assert_allclose(np.asarray(res.kp), np.broadcast_to(np.eye(3) * 100, res.kp.shape),
                                   rtol=1e-4)


def test_learn_impedance_valid_input_unchanged_by_the_ridges():
    """Full-rank data: the ridges act at rounding level (float64 reference, no ridge)."""
    q = RNG.normal(size=(6, 10, 2))
    u = RNG.normal(size=(6, 10, 2))
    with jax.enable_x64(True):
        res = tj.learn_impedance(q, u, dt=0.1, sigma=0.0, kp0=np.eye(2), kv0=np.eye(2),
                                 w_p=0.0, w_v=0.0, clip="none")
        # reference: per-step ML covariance; the (nu + D + P + 1) factor cancels in K
    for t in (0, 5):
        dq = q[:, t] - q[:, t].mean(0)
        du = u[:, t] - u[:, t].mean(0)
        k_ref = -(du.T @ dq) @ np.linalg.inv(dq.T @ dq)
        np.testing.assert_allclose(np.asarray(res.kp[t]), k_ref, rtol=1e-9, atol=1e-12)


# ---- class 4: transfer_demos and trajectory_aware_registration arguments -------------------

TRANSFER_BAD = [
    (dict(demo_poses=np.stack([POSES, POSES * np.nan])), ValueError, "demo_poses"),
    (dict(demo_forces=np.full((2, 6, 3), np.nan)), ValueError, "demo_forces"),
    (dict(demo_torques=np.full((2, 6, 3), np.inf)), ValueError, "demo_torques"),
    (dict(demo_lengths=np.array([0, 6])), ValueError, "demo_lengths"),
    (dict(demo_lengths=np.array([6, 7])), ValueError, "demo_lengths"),
    (dict(demo_lengths=np.array([6.0, 6.0])), TypeError, "demo_lengths"),
    (dict(demo_lengths=np.array([6])), ValueError, "demo_lengths"),
    (dict(demo_cloud_masks=np.ones((2, 12))), TypeError, "demo_cloud_masks"),
    (dict(demo_cloud_masks=np.zeros((2, 12), bool)), ValueError, "demo_cloud_masks"),
    (dict(demo_cloud_masks=np.ones((2, 11), bool)), ValueError, "demo_cloud_masks"),
    (dict(config=dict(n_iter=2)), TypeError, "config"),
    (dict(config=tj.TransferConfig(band=2.0)), ValueError, "band"),
    # TransferConfig(n_iter=0) raises when it is built: tests/test_reliability3.py
    (dict(config=tj.TransferConfig(dtw_weights=(("position", -1.0),))), ValueError, "dtw_weights"),
    (dict(config=tj.TransferConfig(dtw_weights={"position": 1.0})), TypeError, "dtw_weights"),
    (dict(demo_poses=np.stack([POSES[:1], POSES[:1]])), ValueError, "T >= 2"),
    (dict(demo_poses=np.zeros((2, 0, 4, 4))), ValueError, "T >= 2"),
    (dict(demo_poses=np.stack([POSES[:, :3, :3]] * 2)), ValueError, "demo_poses"),
    (dict(kp0=np.full((3, 3), np.nan)), ValueError, "kp0"),
    (dict(kv0=np.eye(2)), ValueError, "kv0"),
    (dict(kp0="stiff"), TypeError, "kp0"),
    (dict(dt=0.0), ValueError, "dt"),
    (dict(demo_clouds=np.zeros((0, 12, 3))), ValueError, "demo_clouds"),
    (dict(demo_clouds=np.stack([X, X * np.nan])), ValueError, "demo_clouds"),
    (dict(bend_init=(0.1, 1e-4)), ValueError, "bend_init"),
]


@pytest.mark.parametrize("kw,exc,text", TRANSFER_BAD)
def test_transfer_demos_bad_arguments(kw, exc, text):
    with pytest.raises(exc, match=text):
        _transfer(**kw)


MULTIDEMO_BAD = [
    (dict(demo_trajectories=np.stack([X[:6] * np.nan, X[:6]])), ValueError, "demo_trajectories"),
    (dict(demo_trajectories=np.zeros((2, 0, 3))), ValueError, "demo_trajectories"),
    (dict(demo_trajectories=np.stack([X2[:6], X2[:6]])), ValueError, "demo_trajectories"),
    (dict(demo_lengths=np.array([0, 6])), ValueError, "demo_lengths"),
    (dict(demo_lengths=np.array([6, 9])), ValueError, "demo_lengths"),
    (dict(demo_lengths=np.array([6.0, 6.0])), TypeError, "demo_lengths"),
    (dict(demo_cloud_masks=np.ones((2, 12), np.float32)), TypeError, "demo_cloud_masks"),
    (dict(demo_cloud_masks=np.zeros((2, 12), bool)), ValueError, "demo_cloud_masks"),
    (dict(registration="icp"), ValueError, "registration"),
    (dict(registration=None), ValueError, "registration"),
    (dict(optimizer="adam"), TypeError, "optimizer"),
    (dict(mode="best"), ValueError, "mode"),
    (dict(init_bend=0.1), TypeError, "init_bend"),
    (dict(init_temp=(0.01,)), TypeError, "init_temp"),
    (dict(init_temp="hot"), TypeError, "init_temp"),
    (dict(n_steps=0), ValueError, "n_steps"),
    (dict(reg_coef=np.nan), ValueError, "reg_coef"),
    (dict(var_coef=-1.0), ValueError, "var_coef"),
    (dict(bandwidth_init=1e-3, bandwidth_final=1e-2), ValueError, "bandwidth"),
    (dict(demo_clouds=np.zeros((2, 0, 3))), ValueError, "demo_clouds"),
    (dict(test_cloud=Y[:, :2]), ValueError, "y"),
]


@pytest.mark.parametrize("kw,exc,text", MULTIDEMO_BAD)
def test_trajectory_aware_registration_bad_arguments(kw, exc, text):
    with pytest.raises(exc, match=text):
        _multidemo(**kw)


# ---- class 5: trajectory_cost_matrix ------------------------------------------------------

FEATS = {"position": X[:5], "force": U[:5]}
COST_BAD = [
    ({"position": _big(X[:5], np.nan)}, FEATS, None, ValueError, "position"),
    (FEATS, {"force": _big(U[:4], np.inf), "position": X[:4]}, None, ValueError, "force"),
    ({"position": X[:5]}, {"position": X[:5, :1]}, None, ValueError, "feature shape"),
    ({"rotation": POSES[:5, :3, :3]}, {"rotation": POSES[:5, :3, 3]}, None, ValueError, "feature shape"),
    (FEATS, FEATS, {"position": -1.0}, ValueError, "weights"),
    (FEATS, FEATS, {"force": np.nan}, ValueError, "weights"),
    (FEATS, FEATS, [1.0], TypeError, "weights"),
    ([X[:5]], FEATS, None, TypeError, "dicts"),
    ({"position": X[:5], "force": U[:4]}, FEATS, None, ValueError, "time length"),
    ({"position": np.zeros((0, 3))}, {"position": X[:5]}, None, ValueError, "non-empty"),
    ({"position": X[:5].astype(complex)}, FEATS, None, TypeError, "position"),
    ({"velocity": X[:5]}, {"force": U[:5]}, None, ValueError, "share no feature"),
]


@pytest.mark.parametrize("a,b,w,exc,text", COST_BAD)
def test_trajectory_cost_matrix_bad_input(a, b, w, exc, text):
    with pytest.raises(exc, match=text):
        tj.trajectory_cost_matrix(a, b, w)


def test_trajectory_cost_matrix_matches_numpy():
    got = np.asarray(tj.trajectory_cost_matrix(FEATS, FEATS, {"force": 2.0}))
    ref = (np.linalg.norm(X[:5, None] - X[None, :5], axis=-1)
           + 2.0 * np.linalg.norm(U[:5, None] - U[None, :5], axis=-1))
    np.testing.assert_allclose(got, ref, atol=1e-6)


# ---- class 6: warp / point dimension mismatches ----------------------------------------------

def _warps(spline):
    f2 = tj.fit_tps(X2, X2 + 0.01, bend_coef=0.1)
    return {"tps3": spline, "tps2": f2, "affine3": tj.AffineMap(np.eye(3), np.zeros(3)),
            "composition3": tj.compose(spline, tj.AffineMap(np.eye(3), np.zeros(3))),
            "callable3": lambda p: p * 2.0}


WARP_BAD = [  # (warp name, call, points) -> ValueError about dimensions
    ("tps3", "points", X2), ("tps3", "poses", np.tile(np.eye(3), (4, 1, 1))),
    ("tps3", "jacobian", X2), ("tps3", "vectors", X2),
    ("tps2", "points", X), ("tps2", "poses", POSES), ("tps2", "jacobian", X),
    ("affine3", "points", X2), ("affine3", "poses", np.tile(np.eye(3), (4, 1, 1))),
    ("composition3", "points", X2), ("composition3", "jacobian", X2),
    ("callable3", "points", X2[:, :1].repeat(2, 1)[:, :2] * 0 + X2),
]


def _apply(warp, call, pts):
    if call == "points":
        return tj.warp_points(warp, pts)
    if call == "poses":
        return tj.warp_poses(warp, pts)
    if call == "jacobian":
        return tj.warp_jacobian(warp, pts)
    return tj.warp_vectors(warp, pts, pts)


@pytest.mark.parametrize("name,call,pts", WARP_BAD[:-1])
def test_warp_dimension_mismatch_names_the_warp(name, call, pts, spline):
    with pytest.raises(ValueError, match="warp"):
        _apply(_warps(spline)[name], call, pts)


@pytest.mark.parametrize("call", ["points", "poses", "jacobian", "vectors"])
@pytest.mark.parametrize("bad", [None, "tps", 3.0])
def test_warp_that_is_not_a_warp(bad, call):
    pts = POSES if call == "poses" else X
    with pytest.raises(TypeError, match="warp"):
        _apply(bad, call, pts)


def test_callable_of_the_wrong_dimension():
    with pytest.raises(ValueError, match="differ in dimension"):
        tj.warp_points(lambda p: p[:, :2], X)


@pytest.mark.parametrize("pts", [X2, np.zeros((3, 3, 3)), np.ones(3)])
def test_registration_transform_dimension(pts, reg):
    with pytest.raises(ValueError):
        if pts.ndim == 3:
            reg.transform_poses(pts)
        else:
            reg.transform(pts[..., :2] if pts.ndim == 1 else pts)


# ---- class 7: DTW bands and dense-memory estimates ------------------------------------------

BANDS = [(t1, t2, b) for t1, t2 in ((10, 10), (30, 12), (12, 30), (50, 20), (7, 3), (40, 41))
         for b in (1e-4, 0.01, 0.03, 0.06, 0.2)]


def _reachable(ok):
    """Independent reference: can a monotone path (right, down, diagonal) reach the end?"""
    t1, t2 = ok.shape
    reach = np.zeros_like(ok)
    for i in range(t1):
        for j in range(t2):
            if not ok[i, j]:
                continue
            reach[i, j] = (i == 0 and j == 0) or (i > 0 and reach[i - 1, j]) or (
                j > 0 and reach[i, j - 1]) or (i > 0 and j > 0 and reach[i - 1, j - 1])
    return bool(reach[-1, -1])


@pytest.mark.parametrize("t1,t2,band", BANDS)
def test_band_check_agrees_with_a_reachability_reference(t1, t2, band):
    """The check raises exactly when no path exists (so DTW would return an infinite cost)."""
    ok = np.asarray(dtw_mod._band_mask(t1, t2, t1, t2, band))
    if _reachable(ok):
        dtw_mod._check_band_feasible(t1, t2, t1, t2, band)
    else:
        cost = np.ones((t1, t2), np.float32)
        with pytest.raises(ValueError, match="no warping path"):
            tj.dtw(cost, band=band)
        with pytest.raises(ValueError, match="no warping path"):
            tj.soft_dtw(cost, 0.1, band=band)


@pytest.mark.parametrize("t1,t2,band", [(30, 12, 0.1), (10, 10, 0.01)])
def test_feasible_bands_give_finite_costs(t1, t2, band):
    cost = RNG.uniform(size=(t1, t2)).astype(np.float32)
    assert np.isfinite(float(tj.dtw(cost, band=band).cost))
    assert np.isfinite(float(tj.soft_dtw(cost, 0.1, band=band)))


MEMORY = {
    "dtw": lambda: tj.dtw(np.zeros((300, 300), np.float32)),
    "soft_dtw": lambda: tj.soft_dtw(np.zeros((300, 300), np.float32), 0.1),
    "trajectory_cost_matrix": lambda: tj.trajectory_cost_matrix(
        {"position": np.zeros((300, 3))}, {"position": np.zeros((300, 3))}),
    "tps_rpm_bij": lambda: tj.tps_rpm_bij(RNG.normal(size=(300, 3)), RNG.normal(size=(300, 3))),
    "tps_rpm": lambda: tj.tps_rpm(RNG.normal(size=(300, 3)), RNG.normal(size=(300, 3))),
    "tpsn_rpm": lambda: tj.tpsn_rpm(tj.Cloud.create(RNG.normal(size=(300, 3)), U, sites=X),
                                    tj.Cloud.create(RNG.normal(size=(300, 3)), U, sites=Y)),
    "subsampled refine": lambda: tj.tps_rpm_bij(
        RNG.normal(size=(300, 3)), RNG.normal(size=(300, 3)), max_points=8, refine=3),
    "load_cloud n_points": lambda: clouds.load_cloud(cli.sample_path("sample_source.ply"),
                                                     n_points=10 ** 6),
}


@pytest.mark.parametrize("name", sorted(MEMORY))
def test_dense_requests_beyond_memory_raise_before_allocating(name, monkeypatch):
    monkeypatch.setenv("TPSN_JAX_MEMORY_LIMIT", "1e6")  # 1 MB: every case above is larger
    with pytest.raises(MemoryError, match="GiB"):
        MEMORY[name]()


def test_absurd_sizes_raise_memory_error_at_the_real_limit():
    big = RNG.uniform(size=(200_000, 3)).astype(np.float32)
    with pytest.raises(MemoryError, match="max_points"):
        tj.tps_rpm_bij(big, big)
    with pytest.raises(MemoryError, match="steps"):
        tj.trajectory_cost_matrix({"position": np.zeros((400_000, 3))},
                                  {"position": np.zeros((400_000, 3))})


# ---- class 8: contract breaks ------------------------------------------------------------

CONTRACT_BAD = [
    ("rot_coef complex", lambda: tj.fit_tps(X, Y, bend_coef=0.1, rot_coef=1e-3 + 1j), TypeError),
    ("rot_coef complex vector", lambda: tj.tps_rpm(X, Y, rot_coef=np.ones(3) * 1j, **FAST), TypeError),
    ("log_prior complex", lambda: tj.tps_rpm(X, Y, log_prior=np.zeros((12, 12), complex), **FAST),
     TypeError),
    ("bend complex", lambda: tj.fit_tps(X, Y, bend_coef=0.1j), TypeError),
    ("x object", lambda: tj.fit_tps(np.array([[object()] * 3] * 12), Y, bend_coef=0.1), TypeError),
    ("x strings", lambda: tj.fit_tps(np.full((12, 3), "a"), Y, bend_coef=0.1), TypeError),
    ("x None", lambda: tj.fit_tps(None, Y, bend_coef=0.1), TypeError),
    ("ragged", lambda: tj.tps_rpm([[0, 0, 0], [1, 1]], Y, **FAST), TypeError),
    ("farthest NaN", lambda: tj.farthest_point_indices(_big(X, np.nan), 3), ValueError),
    ("farthest complex", lambda: tj.farthest_point_indices(X.astype(complex), 3), TypeError),
    ("nearest_rotation NaN", lambda: tj.nearest_rotation(np.full((3, 3), np.nan)), ValueError),
    ("nearest_rotation shape", lambda: tj.nearest_rotation(np.ones((3, 2))), ValueError),
    ("voxel tiny", lambda: clouds.voxel_downsample(X, 1e-300), ValueError),
    ("voxel zero", lambda: clouds.voxel_downsample(X, 0.0), ValueError),
    ("mesh string", lambda: tj.sharded_vmap(lambda a: a, "cpu"), TypeError),
    ("mesh int", lambda: tj.sharded_vmap(lambda a: a, 3), TypeError),
    ("buckets too small", lambda: clouds.bucket_size(12, [4]), ValueError),
    ("buckets strings", lambda: clouds.bucket_size(12, ["a"]), ValueError),
    ("buckets int", lambda: clouds.bucket_size(12, 5), TypeError),
    ("buckets zero", lambda: clouds.bucket_size(12, [0, 16]), ValueError),
]


@pytest.mark.parametrize("name,call,exc", CONTRACT_BAD, ids=[c[0] for c in CONTRACT_BAD])
def test_contract_bad_input(name, call, exc):
    with pytest.raises(exc) as info:
        call()
    word = name.split(" ")[0]
    if word in ("rot_coef", "log_prior", "mesh", "buckets", "voxel"):
        assert word in str(info.value)


@pytest.mark.parametrize("order", [">f8", ">f4", "<f8"])
def test_big_endian_arrays_work_like_native(order, spline):
    x = X.astype(order)
    np.testing.assert_allclose(np.asarray(tj.warp_points(spline, x)),
                               np.asarray(tj.warp_points(spline, X)), atol=1e-6)
    f = tj.fit_tps(x, Y.astype(order), bend_coef=0.1)
    np.testing.assert_allclose(np.asarray(f(X)), np.asarray(spline(X)), atol=1e-5)


@pytest.fixture(scope="module")
def batch():
    return tj.register([X, X + 0.001], Y, batch="sources", n_iter=2)


@pytest.mark.parametrize("index", [2, 3, -3, 100])
def test_batch_index_out_of_range(index, batch):
    with pytest.raises(IndexError, match="out of range"):
        batch[index]
    assert batch[-1].batch_shape == ()


def test_farthest_point_indices_distinct_on_duplicates():
    pts = np.concatenate([np.zeros((5, 3)), np.ones((3, 3))])
    idx = tj.farthest_point_indices(pts, 8)
    assert sorted(idx.tolist()) == list(range(8))
    np.testing.assert_array_equal(tj.farthest_point_indices(X, 5),
                                  tj.farthest_point_indices(X.astype(np.float64), 5))


def test_subsampled_on_identical_points_is_finite():
    x = np.ones((20, 3), np.float32)
    res = tj.tps_rpm_bij(x, x * 1.1, max_points=12, refine=1, **FAST)
    assert _finite(res.warp(x))


def test_voxel_downsample_keeps_distinct_points_at_small_voxels():
    out = clouds.voxel_downsample(X.astype(np.float64), 1e-9)
    assert len(out) == len(X)


# ---- class 9: load_cloud --------------------------------------------------------------------

def _npy_header_claiming(path, rows):
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (%d, 3), }" % rows
    header += " " * (118 - len(header)) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode()
                     + b"\0" * 96)


def _write(tmp_path, name, content):
    path = tmp_path / name
    if callable(content):
        content(path)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


PLY_BAD_FACE = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
FILES_BAD = {
    "empty.npy": b"",
    "truncated.npy": lambda p: (np.save(p, RNG.normal(size=(10, 3))),
                                p.write_bytes(p.read_bytes()[:100])),
    "short_data.npy": lambda p: (np.save(p, RNG.normal(size=(10, 3))),
                                 p.write_bytes(p.read_bytes()[:-40])),
    "huge_header.npy": lambda p: _npy_header_claiming(p, 10 ** 11),
    "complex.npy": lambda p: np.save(p, RNG.normal(size=(5, 3)) + 1j),
    "object.npy": lambda p: np.save(p, np.array([[1, "a", 2]], object), allow_pickle=True),
    "strings.npy": lambda p: np.save(p, np.full((4, 3), "a")),
    "three_d.npy": lambda p: np.save(p, np.zeros((2, 3, 3))),
    "five_cols.npy": lambda p: np.save(p, np.zeros((4, 5))),
    "one_col.npy": lambda p: np.save(p, np.zeros((4, 1))),
    "nan.npy": lambda p: np.save(p, _big(np.zeros((4, 3)), np.nan)),
    "zero_rows.npy": lambda p: np.save(p, np.zeros((0, 3))),
    "empty.npz": b"",
    "truncated.npz": lambda p: (np.savez(p, points=RNG.normal(size=(10, 3))),
                                p.write_bytes(p.read_bytes()[:150])),
    "not_zip.npz": b"PK\x03\x04 not really a zip file",
    "no_arrays.npz": lambda p: np.savez(p),
    "complex.npz": lambda p: np.savez(p, points=RNG.normal(size=(5, 3)) + 1j),
    "bad_normals.npz": lambda p: np.savez(p, points=np.zeros((5, 3)), normals=np.zeros((4, 3))),
    "intensity.xyz": "0 0 0 5\n1 0 0 7\n0 1 0 2\n",
    "empty_field.csv": "1,,3\n4,5,6\n",
    "ragged.txt": "1 2 3\n4 5\n",
    "words.xyz": "x y z\n1 2 3\n",
    "comments_only.xyz": "# nothing\n\n",
    "rgb.xyz": "0 0 0 0 0 0\n1 0 0 0 0 0\n",
    "binary.txt": b"\xff\xfe\x00\x01garbage",
    "bad_face.ply": PLY_BAD_FACE,
    "nan_vertex.obj": "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n",
    "garbage.ply": b"ply\nthis is not a ply header\n",
    "empty.obj": "",
    "unknown.foo": "1 2 3",
}


@pytest.mark.parametrize("name", sorted(FILES_BAD))
def test_load_cloud_bad_files_raise_value_error_naming_the_file(name, tmp_path):
    path = _write(tmp_path, name, FILES_BAD[name])
    with pytest.raises(ValueError) as info:
        clouds.load_cloud(path)
    assert name in str(info.value)


COLUMNS_OK = {  # file -> (points shape, normals shape or None)
    "xy.xyz": ("0 0\n1 0\n0 1\n", (3, 2), None),
    "xyz.csv": ("0,0,0\n1,0,0\n0,1,0\n", (3, 3), None),
    "xy_normals.xyz": ("0 0 1 0\n1 0 0 1\n0 1 0.6 0.8\n", (3, 2), (3, 2)),
    "xyz_normals.txt": ("0 0 0 0 0 2\n1 0 0 0 0 1\n", (2, 3), (2, 3)),
    "commented.pts": ("# header\n0 0 0\n\n1 1 1\n", (2, 3), None),
}


@pytest.mark.parametrize("name", sorted(COLUMNS_OK))
def test_load_cloud_column_rules(name, tmp_path):
    text, pshape, nshape = COLUMNS_OK[name]
    cloud = clouds.load_cloud(_write(tmp_path, name, text))
    assert cloud.points.shape == pshape
    assert (cloud.normals is None) == (nshape is None)
    if nshape is not None:
        assert cloud.normals.shape == nshape
        np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)


def test_load_cloud_folder_and_missing(tmp_path):
    with pytest.raises(IsADirectoryError):
        clouds.load_cloud(tmp_path)
    with pytest.raises(FileNotFoundError):
        clouds.load_cloud(tmp_path / "missing.npy")


def test_big_endian_npy_loads(tmp_path):
    np.save(tmp_path / "be.npy", X.astype(">f8"))
    np.testing.assert_allclose(clouds.load_cloud(tmp_path / "be.npy").points, X)


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".xyz", ".ply"])
def test_save_cloud_is_atomic(suffix, tmp_path, monkeypatch):
    path = tmp_path / f"out{suffix}"
    clouds.save_cloud(path, X)
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        clouds.save_cloud(path, X + 1.0)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


# ---- class 10: Registration.save / load -------------------------------------------------------

def _saved(tmp_path, reg, edit=None):
    path = tmp_path / "w.npz"
    reg.save(path)
    if edit is not None:
        data = dict(np.load(path))
        edit(data)
        np.savez(path, **data)
    return path


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _del(key):
    return lambda d: d.pop(key)


LOAD_BAD = {
    "missing ctrl": _del("warp.ctrl_nd"),
    "missing type": _del("warp.type"),
    "missing method": _del("method"),
    "missing batch_shape": _del("batch_shape"),
    "unknown tag": _set("warp.type", np.array("Bogus")),
    "unknown method": _set("method", np.array("magic")),
    "wrong format": _set("format", np.array("other/1")),
    "nan weights": lambda d: d["warp.w_nd"].__setitem__((0, 0), np.nan),
    "inf correspondence": lambda d: d["correspondence"].__setitem__((0, 0), np.inf),
    "short weights": lambda d: d.__setitem__("warp.w_nd", d["warp.w_nd"][:3]),
    "2-D inverse": lambda d: d.__setitem__("inverse.ctrl_nd", d["inverse.ctrl_nd"][:, :2]),
    "batch shape lies": _set("batch_shape", np.array([4])),
    "batch shape not a shape": _set("batch_shape", np.array([[2]])),
    "mask mismatch": lambda d: d.__setitem__("source_mask", d["source_mask"][:3]),
    "1-D centres": lambda d: d.__setitem__("warp.ctrl_nd", d["warp.ctrl_nd"][:, 0]),
    "string weights": _set("warp.w_nd", np.array(["a", "b"])),
}


@pytest.mark.parametrize("name", sorted(LOAD_BAD))
def test_registration_load_refuses_inconsistent_files(name, tmp_path, reg):
    path = _saved(tmp_path, reg, LOAD_BAD[name])
    with pytest.raises(ValueError, match="w.npz"):
        tj.Registration.load(path)


RAW_BAD = {"empty": b"", "truncated": None, "text": b"hello", "npy": None}


@pytest.mark.parametrize("name", sorted(RAW_BAD))
def test_registration_load_refuses_broken_files(name, tmp_path, reg):
    path = tmp_path / "w.npz"
    if name == "truncated":
        reg.save(path)
        path.write_bytes(path.read_bytes()[:300])
    elif name == "npy":
        np.save(tmp_path / "w.npy", X)
        os.replace(tmp_path / "w.npy", path)
    else:
        path.write_bytes(RAW_BAD[name])
    with pytest.raises(ValueError, match="w.npz"):
        tj.Registration.load(path)


def test_registration_save_load_round_trip_and_paths(tmp_path, reg):
    reg.save(tmp_path / "plain")  # suffix added, as np.savez does
    back = tj.Registration.load(tmp_path / "plain.npz")
    np.testing.assert_array_equal(np.asarray(back.transform(X)), np.asarray(reg.transform(X)))
    (tmp_path / "folder").mkdir()
    with pytest.raises(IsADirectoryError):
        reg.save(tmp_path / "folder")
    assert not (tmp_path / "folder.npz").exists()
    with pytest.raises(FileNotFoundError):
        tj.Registration.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="folder"):
        tj.Registration.load(tmp_path / "folder")
    with pytest.raises(FileNotFoundError):
        reg.save(tmp_path / "no" / "such" / "dir.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "plain.npz"]


def test_batched_registration_round_trip(tmp_path, batch):
    batch.save(tmp_path / "b.npz")
    back = tj.Registration.load(tmp_path / "b.npz")
    assert back.batch_shape == (2,)
    np.testing.assert_array_equal(np.asarray(back.transform(X)), np.asarray(batch.transform(X)))


# ---- class 11: the command line ----------------------------------------------------------------

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    src, tgt = cli.sample_path("sample_source.ply"), cli.sample_path("sample_target.obj")
    (root / "afile").write_text("x")
    (root / "adir").mkdir()
    (root / "empty.npy").write_bytes(b"")
    np.savez(root / "trunc.npz", points=X)
    (root / "trunc.npz").write_bytes((root / "trunc.npz").read_bytes()[:100])
    np.save(root / "pts.npy", X)
    np.save(root / "poses.npy", POSES)
    np.save(root / "poses3.npy", np.tile(np.eye(3), (3, 1, 1)))
    np.save(root / "cplx.npy", np.zeros((3, 4, 4), complex))
    reg = tj.register(X, Y, n_iter=2)
    reg.save(root / "w.npz")
    data = dict(np.load(root / "w.npz"))
    data["warp.w_nd"][0, 0] = np.nan
    np.savez(root / "wnan.npz", **data)
    tj.register([X, X], Y, batch="sources", n_iter=2).save(root / "wbatch.npz")
    np.savez(root / "nodata.npz", other=X)
    return dict(root=root, src=src, tgt=tgt)


CLI_BAD = [  # argv with {root}/{src}/{tgt} placeholders, expected exit code, text in the message
    (["register", "{root}/empty.npy", "{root}/pts.npy", "--out", "{root}/o1.npz"], 2, "empty"),
    (["register", "{root}/trunc.npz", "{root}/pts.npy", "--out", "{root}/o1.npz"], 2, "trunc.npz"),
    (["register", "{src}", "{tgt}", "--n-points", "1000000000000", "--out", "{root}/o1.npz"], 2,
     "MemoryError"),
    (["register", "{src}", "{tgt}", "--out", "{root}/afile/o.npz"], 2, "is a file"),
    (["register", "{src}", "{tgt}", "--out", "{root}/adir"], 2, "folder"),
    (["register", "{src}", "{tgt}", "--out", "{root}/nodir/o.npz"], 2, "does not exist"),
    (["register", "{src}", "{tgt}", "--out", ""], 2, "empty"),
    (["register", "{src}", "{tgt}", "--out", "{root}/o1.npz", "--plot", "{root}/p.bogus"], 2,
     "--plot"),
    (["register", "{src}", "{tgt}", "--out", "{root}/o1.npz", "--plot", "{root}/adir"], 2, "folder"),
    (["register", "{src}", "{tgt}", "--out", "{root}/o1.npz", "--plot", "{root}/o1.npz"], 2,
     "--plot"),
    (["register", "{root}/missing.ply", "{tgt}", "--out", "{root}/o1.npz"], 2, "no such file"),
    (["register", "{root}/adir", "{tgt}", "--out", "{root}/o1.npz"], 2, "folder"),
    (["register", "{src}", "{tgt}", "--n-points", "0"], 2, "positive"),
    (["register", "{src}", "{tgt}", "--voxel", "-1"], 2, "positive"),
    (["register", "{src}", "{tgt}", "--voxel", "nan"], 2, "positive"),
    (["warp", "{root}/trunc.npz", "{root}/pts.npy", "--out", "{root}/o2.npy"], 2, "trunc.npz"),
    (["warp", "{root}/wnan.npz", "{root}/pts.npy", "--out", "{root}/o2.npy"], 2, "NaN"),
    (["warp", "{root}/wbatch.npz", "{root}/pts.npy", "--out", "{root}/o2.npy"], 2, "batch"),
    (["warp", "{root}/w.npz", "{root}/empty.npy", "--out", "{root}/o2.npy"], 2, "empty.npy"),
    (["warp", "{root}/w.npz", "{root}/poses3.npy", "--out", "{root}/o2.npy"], 2, "3x3"),
    (["warp", "{root}/w.npz", "{root}/cplx.npy", "--out", "{root}/o2.npy"], 2, "complex"),
    (["warp", "{root}/w.npz", "{root}/poses.npy", "--out", "{root}/o2.xyz"], 2, ".npy"),
    (["warp", "{root}/w.npz", "{root}/pts.npy", "--out", "{root}/adir"], 2, "folder"),
    (["warp", "{root}/w.npz", "{root}/pts.npy", "--out", "{root}/afile/o.npy"], 2, "is a file"),
    (["warp", "{root}/w.npz", "{root}/pts.npy", "--out", "{root}/o2.bogus"], 2, "--out"),
    (["warp", "{root}/missing.npz", "{root}/pts.npy", "--out", "{root}/o2.npy"], 2, "no such"),
    (["warp", "{root}/w.npz", "{root}/missing.npy", "--out", "{root}/o2.npy"], 2, "no such"),
    (["demo", "--repeat", "0"], 2, "positive"),
    (["demo", "--n-iter", "-3"], 2, "positive"),
    (["demo", "--data", "{root}/trunc.npz", "--out", "{root}/d.png"], 2, "trunc.npz"),
    (["demo", "--data", "{root}/nodata.npz", "--out", "{root}/d.png"], 2, "source"),
    (["demo", "--data", "{root}/missing.npz"], 2, "no such"),
    (["demo", "--out", "{root}/adir"], 2, "folder"),
    (["toy2d", "--out", "{root}/afile/t.png"], 2, "is a file"),
    (["toy2d", "--out", "{root}/t.txt"], 2, "--out"),
    (["insertion", "--toy", "--out", "{root}/afile"], 2, "is a file"),
    (["erase", "--toy", "--out", "{root}/afile/sub"], 2, "is a file"),
    (["force2", "--toy", "--out", "{root}/afile"], 2, "is a file"),
]


def _argv(argv, files):
    return [a.format(**files) for a in argv]


@pytest.mark.parametrize("argv,code,text", CLI_BAD, ids=[" ".join(c[0][:2]) + f"-{i}"
                                                         for i, c in enumerate(CLI_BAD)])
def test_cli_errors_are_one_line_without_traceback(argv, code, text, files, capsys, monkeypatch):
    monkeypatch.delenv("TPSN_JAX_DEBUG", raising=False)
    before = set(os.listdir(files["root"]))
    try:
        got = cli.main(_argv(argv, files))
    except SystemExit as exit_:  # argparse errors
        got = exit_.code
    err = capsys.readouterr().err
    assert got == code, err
    assert "Traceback" not in err
    assert text in err
    assert set(os.listdir(files["root"])) == before  # nothing written, nothing partial


def test_cli_debug_shows_the_traceback(files, monkeypatch):
    monkeypatch.setenv("TPSN_JAX_DEBUG", "1")
    with pytest.raises(ValueError):
        cli.main(_argv(["register", "{root}/empty.npy", "{root}/pts.npy", "--out",
                        "{root}/o9.npz"], files))


def test_cli_internal_errors_exit_1_without_traceback(files, monkeypatch, capsys):
    monkeypatch.delenv("TPSN_JAX_DEBUG", raising=False)

    def bug(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(clouds, "load_cloud", bug)
    assert cli.main(_argv(["register", "{src}", "{tgt}", "--out", "{root}/o3.npz"], files)) == 1
    err = capsys.readouterr().err
    assert "internal error" in err and "Traceback" not in err and "TPSN_JAX_DEBUG" in err


def test_cli_failing_plot_leaves_no_warp(files, monkeypatch, capsys):
    import tpsn_jax.plot as tp

    def broken(*a, **k):
        raise ValueError("cannot draw")

    monkeypatch.setattr(tp, "plot_registration", broken)
    before = set(os.listdir(files["root"]))
    code = cli.main(_argv(["register", "{src}", "{tgt}", "--n-iter", "2", "--out", "{root}/o4.npz",
                           "--plot", "{root}/o4.png"], files))
    assert code == 2 and "cannot draw" in capsys.readouterr().err
    assert set(os.listdir(files["root"])) == before


def test_cli_register_then_warp_writes_finite_outputs(files, capsys):
    root = files["root"]
    assert cli.main(_argv(["register", "{src}", "{tgt}", "--n-iter", "2", "--out",
                           "{root}/ok"], files)) == 0
    assert (root / "ok.npz").exists()
    assert cli.main(_argv(["warp", "{root}/ok.npz", "{root}/poses.npy", "--out",
                           "{root}/ok_poses.npy"], files)) == 0
    out = np.load(root / "ok_poses.npy")
    assert out.shape == POSES.shape and np.all(np.isfinite(out))
    leftovers = [p for p in os.listdir(root) if p.endswith(".tmp") or p.startswith(".")]
    assert leftovers == []


def test_non_traceable_numpy_warp_is_still_applied():
    """A warp written in NumPy cannot be checked abstractly; it is called as before."""
    out = tj.warp_points(lambda p: np.asarray(p) * 2.0, X)
    np.testing.assert_allclose(np.asarray(out), X * 2.0)
