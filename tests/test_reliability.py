"""Reliability: a table of bad inputs for every public entry point, degenerate geometry,
input immutability, determinism and in-jit checks (see docs/RELIABILITY.md)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj

RNG = np.random.default_rng(0)
X = RNG.uniform(0.0, 0.3, (12, 3)) + 0.5
Y = X + 0.01
U = np.tile([[0.0, 0.0, 1.0]], (12, 1))
POSES = np.tile(np.eye(4), (6, 1, 1))
POSES[:, :3, 3] = X[:6]
COST = RNG.uniform(size=(5, 6))
Q = RNG.normal(size=(3, 8, 3))


def _nan(a, index=(0, 0)):
    a = np.array(a, float)
    a[index] = np.nan
    return a


def _inf(a):
    a = np.array(a, float)
    a.flat[1] = np.inf
    return a


def _cloud(points, normals=None, sites=None, mask=None, normal_mask=None):
    """A side as a user passes it: the plain array, or a ``tj.Cloud`` when a mask or normals
    come with it (masks and normals live in the cloud).  The cloud is built by its constructor
    (defaults filled in by hand), so the boundary's own checks are what this table pins;
    ``tj.Cloud.create``'s shape checks are pinned in ``tests/test_reliability3.py``."""
    if normals is None and mask is None:
        return points
    shape = np.shape(points)[:-1]
    mask = np.ones(shape, bool) if mask is None else mask
    if normals is None:
        return tj.Cloud(points, mask)
    sites = points if sites is None else sites
    normal_mask = np.ones(np.shape(sites)[:-1], bool) if normal_mask is None else normal_mask
    return tj.Cloud(points, mask, sites, normals, normal_mask)


# entry point -> (callable taking overrides, default keyword arguments)
def _rpm(fn):
    def call(**k):
        src = _cloud(k.pop("x", X), mask=k.pop("src_mask", None))
        tgt = _cloud(k.pop("y", Y), mask=k.pop("tgt_mask", None))
        return fn(src, tgt, **k)
    return call


def _normal(fn, extra=None):
    def call(**k):
        src = _cloud(k.pop("x", X), k.pop("src_normals", U), k.pop("src_sites", X),
                     k.pop("src_mask", None), k.pop("src_normal_mask", None))
        tgt = _cloud(k.pop("y", Y), k.pop("tgt_normals", U), k.pop("tgt_sites", Y),
                     k.pop("tgt_mask", None), k.pop("tgt_normal_mask", None))
        return fn(src, tgt, **dict(extra or {}, **k))
    return call


ENTRY = {
    "fit_tps": lambda **k: tj.fit_tps(k.pop("x", X), k.pop("y", Y), **dict(dict(bend_coef=0.1), **k)),
    "fit_tpsn": lambda **k: tj.fit_tpsn(k.pop("x", X), k.pop("y", Y), k.pop("sites", X),
                                        k.pop("normals", U), k.pop("target_normals", U),
                                        **dict(dict(bend_coef=0.1), **k)),
    "tps_rpm": _rpm(tj.tps_rpm),
    "tps_rpm_bij": _rpm(tj.tps_rpm_bij),
    "tpsn_rpm": _normal(tj.tpsn_rpm),
    "tps_rpm_then_tpsn": _normal(tj.tps_rpm_then_tpsn),
    "tps_rpma": _normal(tj.tps_rpma, dict(eps=0.01)),
}

# How each kind of entry point names its arguments in messages: the fits take arrays x, y;
# the registrations take a source and a target, plain arrays or tj.Cloud (masks and normals are
# cloud fields, named source.mask, target.normals, ...).
_CLOUD_NAMES = dict(xm="source.mask", ym="target.mask", xs="source.sites", xu="source.normals",
                    ys="target.sites", yv="target.normals", xnm="source.normal_mask",
                    ynm="target.normal_mask")
NAMES = {
    "fit": dict(x="x", y="y", dim="same dimension", x1d="x"),
    "rpm": dict(_CLOUD_NAMES, x="source", y="target", dim="target is 3-D but the source is 2-D",
                x1d="source"),
    # the source's 3-D normal sites disagree with its 2-D points before the target is looked at;
    # 1-D points are refused by tj.Cloud.create itself (its argument is "points")
    "normal": dict(_CLOUD_NAMES, x="source.points", y="target.points",
                   dim="source.sites must be (k, 2)", x1d="points"),
}

POINT_CASES = [  # (override, expected exception, text the message must contain)
    (dict(x=_nan(X)), ValueError, "{x} contains NaN"),
    (dict(y=_inf(Y)), ValueError, "{y} contains NaN"),
    (dict(x=np.zeros((0, 3))), ValueError, "{x} is empty"),
    (dict(x=X[:, :2]), ValueError, "{dim}"),
    (dict(x=np.zeros((12, 4)), y=np.zeros((12, 4))), ValueError, "{x} must be (n, d)"),
    (dict(x=X[0]), ValueError, "{x1d} must be (n, d)"),
    (dict(x=X.astype(np.complex64)), TypeError, "{x} must be real"),
    (dict(x=np.array([["a"] * 3] * 12)), TypeError, "{x} must be a real array"),
]
RPM_CASES = POINT_CASES + [
    (dict(src_mask=np.zeros(12, bool)), ValueError, "{xm} is all False"),
    (dict(src_mask=np.ones(11, bool)), ValueError, "{xm} must have shape"),
    (dict(tgt_mask=np.ones(12, float)), TypeError, "{ym} must be boolean"),
    (dict(n_iter=0), ValueError, "n_iter must be a positive integer"),
    (dict(n_iter=2.0), TypeError, "n_iter must be an integer"),
    (dict(em_iter=-1), ValueError, "em_iter"),
    (dict(sinkhorn_iters=0), ValueError, "sinkhorn_iters"),
    (dict(bend_init=0.0), ValueError, "bend_init must be > 0"),
    (dict(bend_final=-1e-3), ValueError, "bend_final must be > 0"),
    (dict(temp_init=0.0), ValueError, "temp_init must be > 0"),
    (dict(temp_final=np.nan), ValueError, "temp_final must be finite"),
    (dict(temp_init=1e-5, temp_final=1e-3), ValueError, "temp_init must be >= temp_final"),
    (dict(bend_init=1e-5, bend_final=1e-3), ValueError, "bend_init must be >= bend_final"),
    (dict(outlier_prior=-0.1), ValueError, "outlier_prior"),
    (dict(outlier_frac=0.0), ValueError, "outlier_frac"),
    (dict(rot_coef=(1.0, 2.0)), ValueError, "rot_coef must be"),
    (dict(rot_coef=-1.0), ValueError, "rot_coef must be finite and >= 0"),
    (dict(temp_init=np.ones(2)), ValueError, "temp_init must be a scalar"),
]
NORMAL_CASES = RPM_CASES + [
    (dict(src_normals=_nan(U)), ValueError, "{xu} contains NaN"),
    (dict(src_normals=np.zeros((12, 3))), ValueError, "{xu} has zero-length"),
    (dict(tgt_normals=U[:5]), ValueError, "{yv} must have shape"),
    (dict(src_sites=X[:, :2]), ValueError, "{xs} must be (k, 3)"),
    (dict(src_sites=np.zeros((0, 3)), src_normals=np.zeros((0, 3))), ValueError, "{xs} is empty"),
    (dict(src_normal_mask=np.ones(3, bool)), ValueError, "{xnm} must have shape"),
    (dict(tgt_normal_mask=np.ones(12, float)), TypeError, "{ynm} must be boolean"),
]
FIT_CASES = POINT_CASES + [
    (dict(y=Y[:5]), ValueError, "y must have one row"),
    (dict(bend_coef=0.0), ValueError, "bend_coef must be > 0"),
    (dict(bend_coef=np.inf), ValueError, "bend_coef must be finite"),
    (dict(weights=-np.ones(12)), ValueError, "weights must be >= 0"),
    (dict(weights=np.zeros(12)), ValueError, "weights are all 0"),
    (dict(weights=np.ones(3)), ValueError, "weights must have shape"),
    (dict(mask=np.zeros(12, bool)), ValueError, "mask is all False"),
    (dict(mask=np.arange(12) < 3), ValueError, "an affine fit in 3-D needs at least 4"),
    (dict(rot_coef=[1.0, 1.0]), ValueError, "rot_coef must be"),
]
TPSN_FIT_CASES = [c for c in FIT_CASES if "affine fit" not in c[2]] + [
    # each normal constrains the linear part, so it counts as one more constraint
    (dict(mask=np.arange(12) < 2, normal_mask=np.arange(12) < 1), ValueError,
     "an affine fit in 3-D needs at least 4"),
    (dict(normals=np.zeros((12, 3))), ValueError, "normals has zero-length"),
    (dict(target_normals=_nan(U)), ValueError, "target_normals contains NaN"),
    (dict(sites=X[:4]), ValueError, "normals must have shape"),
    (dict(normal_coef=-1.0), ValueError, "normal_coef must be >= 0"),
    (dict(normal_weights=np.ones(2)), ValueError, "normal_weights must have shape"),
    (dict(normal_mask=np.ones(2, bool)), ValueError, "normal_mask must have shape"),
]
SPECIFIC = {
    "tpsn_rpm": [(dict(beta_init=1.0, beta_final=0.1), ValueError, "beta_init must be <="),
                 (dict(normal_temp_init=0.01, normal_temp_final=0.1), ValueError, "normal_temp_init"),
                 (dict(normal_outlier_prior=0.0), ValueError, "normal_outlier_prior"),
                 (dict(normal_outlier_frac=-1.0), ValueError, "normal_outlier_frac")],
    "tps_rpm_then_tpsn": [(dict(beta=0.0), ValueError, "beta must be > 0"),
                          (dict(normal_gate=np.nan), ValueError, "normal_gate must be finite")],
    "tps_rpma": [(dict(eps=0.0), ValueError, "eps must be > 0"),
                 (dict(eps=-0.01), ValueError, "eps must be > 0")],
    "tps_rpm": [(dict(log_prior=np.zeros((3, 3))), ValueError, "log_prior must have shape"),
                (dict(log_prior=np.full((12, 12), np.nan)), ValueError, "log_prior must not contain")],
    "tps_rpm_bij": [(dict(log_prior=np.full((12, 12), np.inf)), ValueError, "log_prior")],
}

CASES = []
for name in ENTRY:
    kind = ("fit" if name.startswith("fit") else
            "normal" if name in ("tpsn_rpm", "tps_rpm_then_tpsn", "tps_rpma") else "rpm")
    base = {"fit_tps": FIT_CASES, "fit_tpsn": TPSN_FIT_CASES}.get(
        name, NORMAL_CASES if kind == "normal" else RPM_CASES)
    for override, exc, text in base + SPECIFIC.get(name, []):
        text = text.format(**NAMES[kind])
        CASES.append(pytest.param(name, override, exc, text, id=f"{name}-{text[:28]}"))

W = tj.AffineMap(jnp.eye(3), jnp.zeros(3))
OTHER = [
    ("outlier_sinkhorn", lambda: tj.outlier_sinkhorn(np.zeros(3), row_prior=0.1, col_prior=0.1,
                                                     outlier_frac=0.1), ValueError, "log_p must be"),
    ("outlier_sinkhorn", lambda: tj.outlier_sinkhorn(np.full((3, 2), np.nan), row_prior=0.1,
                                                     col_prior=0.1, outlier_frac=0.1), ValueError, "NaN"),
    ("outlier_sinkhorn", lambda: tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=np.zeros(3),
                                                     col_prior=0.1, outlier_frac=0.1), ValueError,
     "row_prior must be finite and > 0"),
    ("outlier_sinkhorn", lambda: tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=0.1,
                                                     col_prior=np.ones(5), outlier_frac=0.1),
     ValueError, "col_prior must be"),
    ("outlier_sinkhorn", lambda: tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=0.1, col_prior=0.1,
                                                     outlier_frac=0.1, row_mask=np.zeros(3, bool)),
     ValueError, "row_mask is all False"),
    ("outlier_sinkhorn", lambda: tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=0.1, col_prior=0.1,
                                                     outlier_frac=0.1, n_iter=0), ValueError, "n_iter"),
    ("warp_poses", lambda: tj.warp_poses(W, _nan(POSES, (0, 0, 3))), ValueError, "poses contains NaN"),
    ("warp_poses", lambda: tj.warp_poses(W, np.eye(5)), ValueError, "poses must be"),
    ("warp_poses", lambda: tj.warp_poses(W, POSES, orthogonalize="qr"), ValueError, "orthogonalize"),
    ("warp_vectors", lambda: tj.warp_vectors(W, X, U[:3]), ValueError, "same shape"),
    ("warp_vectors", lambda: tj.warp_vectors(W, _nan(X), U), ValueError, "points contains NaN"),
    ("warp_vectors", lambda: tj.warp_vectors(W, np.zeros((3, 5)), np.zeros((3, 5))), ValueError,
     "points must be"),
    ("dtw", lambda: tj.dtw(np.zeros(4)), ValueError, "cost_ab must have 2 dimensions"),
    ("dtw", lambda: tj.dtw(-COST), ValueError, "cost_ab must be >= 0"),
    ("dtw", lambda: tj.dtw(_nan(COST)), ValueError, "cost_ab contains NaN"),
    ("dtw", lambda: tj.dtw(COST, band=0.0), ValueError, "band must be in (0, 1]"),
    ("dtw", lambda: tj.dtw(COST, band="wide"), TypeError, "band must be None or a float"),
    ("dtw", lambda: tj.dtw(COST, len_a=9), ValueError, "len_a must be in [1, 5]"),
    ("dtw", lambda: tj.dtw(COST, len_b=0), ValueError, "len_b must be in [1, 6]"),
    ("dtw", lambda: tj.dtw(np.zeros((0, 4))), ValueError, "non-empty"),
    ("soft_dtw", lambda: tj.soft_dtw(COST, 0.0), ValueError, "gamma must be > 0"),
    ("soft_dtw", lambda: tj.soft_dtw(COST, -1.0), ValueError, "gamma"),
    ("soft_dtw", lambda: tj.soft_dtw(_nan(COST), 0.1), ValueError, "cost_ab contains NaN"),
    ("learn_impedance", lambda: tj.learn_impedance(Q, Q, dt=0.0, kp0=np.eye(3), kv0=np.eye(3)),
     ValueError, "dt must be > 0"),
    ("learn_impedance", lambda: tj.learn_impedance(Q, Q, dt=0.1, sigma=-1.0, kp0=np.eye(3),
                                                   kv0=np.eye(3)), ValueError, "sigma must be >= 0"),
    ("learn_impedance", lambda: tj.learn_impedance(_nan(Q, (0, 0, 0)), Q, dt=0.1, kp0=np.eye(3),
                                                   kv0=np.eye(3)), ValueError, "q_ktp contains NaN"),
    ("learn_impedance", lambda: tj.learn_impedance(Q[0], Q, dt=0.1, kp0=np.eye(3), kv0=np.eye(3)),
     ValueError, "q_ktp must have 3 dimensions"),
    ("learn_impedance", lambda: tj.learn_impedance(Q, Q[:, :4], dt=0.1, kp0=np.eye(3),
                                                   kv0=np.eye(3)), ValueError, "share D and T"),
    ("learn_impedance", lambda: tj.learn_impedance(Q, Q, dt=0.1, kp0=np.eye(2), kv0=np.eye(3)),
     ValueError, "kp0"),
    ("learn_impedance", lambda: tj.learn_impedance(Q[:, :1], Q[:, :1], dt=0.1, kp0=np.eye(3),
                                                   kv0=np.eye(3)), ValueError, "T >= 2"),
    ("learn_impedance", lambda: tj.learn_impedance(Q, Q, dt=0.1, kp0=np.eye(3), kv0=np.eye(3),
                                                   w_p=-1.0), ValueError, "w_p must be >= 0"),
    ("transfer_demos", lambda: tj.transfer_demos(np.stack([X, X]), np.stack([POSES] * 3),
                                                 np.zeros((2, 6, 3)), Y, dt=0.1, kp0=np.eye(3),
                                                 kv0=np.eye(3)), ValueError, "demo_poses must be"),
    ("transfer_demos", lambda: tj.transfer_demos(np.stack([X, _nan(X)]), np.stack([POSES] * 2),
                                                 np.zeros((2, 6, 3)), Y, dt=0.1, kp0=np.eye(3),
                                                 kv0=np.eye(3)), ValueError, "demo_clouds contains"),
    ("transfer_demos", lambda: tj.transfer_demos(np.stack([X, X]), np.stack([POSES] * 2),
                                                 np.zeros((2, 6, 3)), Y[:, :2], dt=0.1,
                                                 kp0=np.eye(3), kv0=np.eye(3)), ValueError,
     "same dimension"),
    ("trajectory_aware_registration", lambda: tj.trajectory_aware_registration(
        np.stack([X, X]), np.zeros((2, 5, 3)), Y, mode="best"), ValueError, "mode must be"),
    ("trajectory_aware_registration", lambda: tj.trajectory_aware_registration(
        np.stack([X, X]), np.zeros((3, 5, 3)), Y), ValueError, "demo_trajectories must be"),
    ("trajectory_aware_registration", lambda: tj.trajectory_aware_registration(
        np.stack([X, X]), np.zeros((2, 5, 3)), Y, n_steps=0), ValueError, "n_steps"),
    ("trajectory_aware_registration", lambda: tj.trajectory_aware_registration(
        np.stack([X, X]), _nan(np.zeros((2, 5, 3)), (0, 0, 0)), Y), ValueError,
     "demo_trajectories contains"),
    ("trajectory_aware_registration", lambda: tj.trajectory_aware_registration(
        np.stack([X, X]), np.zeros((2, 5, 3)), Y, bend_coef=0.0), ValueError, "bend_coef"),
    ("warp_points", lambda: tj.warp_points(W, _nan(X)), ValueError, "points contains NaN"),
    ("warp_points", lambda: tj.warp_points(W, np.zeros((4, 5))), ValueError, "points must be (..., d)"),
    ("warp_points", lambda: tj.warp_points(W, X.astype(np.complex64)), TypeError, "points must be real"),
    ("warp_jacobian", lambda: tj.warp_jacobian(W, _inf(X)), ValueError, "points contains NaN"),
    ("warp_jacobian", lambda: tj.warp_jacobian(W, np.zeros((4, 1))), ValueError, "points must be (..., d)"),
    ("joint_space_gains", lambda: tj.joint_space_gains(np.zeros((4, 6, 7)), np.zeros((4, 5, 5)),
                                                       np.eye(7)), ValueError, "k_trr must have shape"),
    ("joint_space_gains", lambda: tj.joint_space_gains(np.zeros((4, 6, 7)), np.zeros((4, 6, 6)),
                                                       np.eye(6)), ValueError, "k_pd_jj must have shape"),
    ("joint_space_gains", lambda: tj.joint_space_gains(np.zeros((6, 7)), np.zeros((4, 6, 6)),
                                                       np.eye(7)), ValueError, "jac_trj must have 3"),
    ("joint_space_gains", lambda: tj.joint_space_gains(np.full((4, 6, 7), np.nan), np.zeros((4, 6, 6)),
                                                       np.eye(7)), ValueError, "jac_trj contains NaN"),
    ("impedance_torque", lambda: tj.impedance_torque(np.eye(7), np.eye(7), np.zeros(6), np.zeros(7),
                                                     np.zeros(7), np.zeros(7), np.zeros((6, 7)),
                                                     np.zeros(6)), ValueError, "theta_des must have shape"),
    ("impedance_torque", lambda: tj.impedance_torque(np.eye(7), np.eye(7), np.zeros(7), np.zeros(7),
                                                     np.zeros(7), np.zeros(7), np.zeros((6, 5)),
                                                     np.zeros(6)), ValueError, "jac_rj must be (r, 7)"),
    ("impedance_torque", lambda: tj.impedance_torque(np.eye(7), np.eye(7), np.zeros(7), np.zeros(7),
                                                     np.zeros(7), np.zeros(7), np.zeros((6, 7)),
                                                     np.zeros(5)), ValueError, "u_ff_r must have shape"),
    ("impedance_torque", lambda: tj.impedance_torque(np.eye(7), np.full((7, 7), np.inf), np.zeros(7),
                                                     np.zeros(7), np.zeros(7), np.zeros(7),
                                                     np.zeros((6, 7)), np.zeros(6)), ValueError,
     "kv_theta contains NaN"),
]


@pytest.mark.parametrize("name, override, exc, text", CASES)
def test_bad_input_table(name, override, exc, text):
    with pytest.raises(exc) as info:
        ENTRY[name](**override)
    assert text in str(info.value), str(info.value)


@pytest.mark.parametrize("call, exc, text", [pytest.param(c, e, t, id=f"{n}-{t[:28]}")
                                             for n, c, e, t in OTHER])
def test_bad_input_other_entry_points(call, exc, text):
    with pytest.raises(exc) as info:
        call()
    assert text in str(info.value), str(info.value)


def test_the_table_is_large():
    assert len(CASES) + len(OTHER) >= 100


# ---- degenerate but valid input stays finite ------------------------------------------

def _finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(leaf)))) for leaf in jax.tree.leaves(tree))


@pytest.mark.parametrize("case", ["duplicates", "coplanar", "collinear_2d", "single_point",
                                  "all_outliers", "tiny_temperature", "no_target_normals"])
def test_degenerate_inputs_stay_finite(case):
    x, y, kw, mask, tgt_normal_mask = X.copy(), Y.copy(), dict(n_iter=6), None, None
    if case == "duplicates":
        x = np.concatenate([X, X])
        y = np.concatenate([Y, Y])
    elif case == "coplanar":
        x[:, 2] = 0.7
        y[:, 2] = 0.7
    elif case == "collinear_2d":
        t = np.linspace(0, 1, 12)
        x = np.stack([t, 2 * t], 1)
        y = x + 0.01
    elif case == "single_point":
        mask = np.arange(12) == 4
    elif case == "all_outliers":
        y = Y + 100.0
    elif case == "tiny_temperature":
        kw.update(temp_final=1e-12, n_iter=10)
    elif case == "no_target_normals":  # every target normal masked: the normal term has no mass
        tgt_normal_mask = np.zeros(12, bool)
    x, y = x.astype(np.float32), y.astype(np.float32)
    res = tj.tps_rpm_bij(_cloud(x, mask=mask), y, **kw)
    probe = x[:4]
    assert _finite(res) and _finite(res.warp(probe))
    if x.shape[1] == 3:
        nrm = np.tile([[0.0, 0.0, 1.0]], (len(x), 1)).astype(np.float32)
        tpsn = tj.tpsn_rpm(tj.Cloud.create(x, nrm, mask=mask, normal_mask=mask),
                           tj.Cloud.create(y, nrm, normal_mask=tgt_normal_mask), **kw)
        assert _finite(tpsn) and _finite(tpsn.warp(probe))


def _unit_box(x, y):
    """Independent reference of normalize=True's map: centre and largest side of the union's
    bounding box."""
    both = np.concatenate([x, y])
    lo, hi = both.min(0), both.max(0)
    return (lo + hi) / 2, float(np.max(hi - lo))


@pytest.mark.parametrize("scale", [1e-6, 1e4])
def test_normalize_keeps_float32_accurate_at_any_scale(scale):
    x = RNG.uniform(0.0, 0.3, (40, 3)) + 0.5
    y = x + 0.02 * np.sin(5 * x[:, ::-1])
    xs, ys = x * scale, y * scale
    # normalize=True: hyper-parameters in unit-box units, so the same values at every scale
    kw = dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4)
    with jax.enable_x64(True):
        ref = np.asarray(tj.tps_rpm_bij(xs, ys, normalize=True, **kw).warp(jnp.asarray(xs)))
        # the same problem solved by hand in the unit box (no normalisation), mapped back
        c, s = _unit_box(x, y)
        plain = np.asarray(tj.tps_rpm_bij((x - c) / s, (y - c) / s, **kw).warp(
            jnp.asarray((x - c) / s))) * s + c
    np.testing.assert_allclose(ref / scale, plain, atol=1e-9)  # the same problem at every scale
    got = np.asarray(tj.tps_rpm_bij(xs.astype(np.float32), ys.astype(np.float32), normalize=True,
                                    **kw).warp(xs.astype(np.float32)))
    assert np.max(np.abs(got - ref)) / (0.3 * scale) < 1e-4


# ---- nothing a user passes is modified ----------------------------------------------------

def test_inputs_are_never_modified():
    arrays = dict(x=X.copy(), y=Y.copy(), u=U.copy(), mask=np.ones(12, bool), wt=np.ones(12),
                  poses=POSES.copy(), cost=COST.copy(), q=Q.copy())
    before = {k: v.copy() for k, v in arrays.items()}
    a = arrays
    tj.fit_tps(a["x"], a["y"], bend_coef=0.1, weights=a["wt"], mask=a["mask"])
    tj.fit_tpsn(a["x"], a["y"], a["x"], a["u"], a["u"], bend_coef=0.1, weights=a["wt"],
                normal_weights=a["wt"], mask=a["mask"])
    tj.tps_rpm_bij(tj.Cloud.create(a["x"], mask=a["mask"]), a["y"], n_iter=3, normalize=True)
    tj.register(a["x"], a["y"], n_iter=3)
    tj.tpsn_rpm(tj.Cloud.create(a["x"], a["u"], mask=a["mask"]),
                tj.Cloud.create(a["y"], a["u"]), n_iter=3)
    tj.tps_rpm_then_tpsn(tj.Cloud.create(a["x"], a["u"]), tj.Cloud.create(a["y"], a["u"]),
                         n_iter=3)
    tj.tps_rpma(tj.Cloud.create(a["x"], a["u"]), tj.Cloud.create(a["y"], a["u"]), eps=0.01,
                n_iter=3)
    tj.warp_poses(W, a["poses"])
    tj.warp_vectors(W, a["x"], a["u"])
    tj.dtw(a["cost"])
    tj.learn_impedance(a["q"], a["q"], dt=0.1, kp0=np.eye(3), kv0=np.eye(3))
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], before[k])


# ---- determinism and in-jit checks ----------------------------------------------------------

def test_bit_identical_across_runs_and_bounded_under_a_callers_jit():
    x, y = X.astype(np.float32), Y.astype(np.float32)
    a = tj.tps_rpm_bij(x, y)
    b = tj.tps_rpm_bij(x, y)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    c = jax.jit(lambda p, q: tj.tps_rpm_bij(p, q))(x, y)
    # inside a caller's jit XLA may fuse differently: rounding-level differences only
    np.testing.assert_allclose(np.asarray(c.warp(x)), np.asarray(a.warp(x)), atol=1e-4)


def test_checked_reports_non_finite_values_from_inside_jit():
    run = jax.jit(tj.checked(lambda x, y: tj.tps_rpm_bij(x, y, n_iter=3).warp(x)))
    err, out = run(X.astype(np.float32), Y.astype(np.float32))
    assert err.get() is None and np.all(np.isfinite(np.asarray(out)))
    err, _ = run(_nan(X).astype(np.float32), Y.astype(np.float32))
    assert "contains NaN or inf" in err.get()
    with pytest.raises(Exception, match="NaN or inf"):
        err.throw()
