"""register()'s defaults: unit invariance, robustness on hard clouds, size buckets, warnings.

The clouds come from ``benchmarks/accuracy.py`` (known warp); sizes are small so that each test
runs in seconds.  The 50-1,000-point stream and the timing ratio are ``slow``.
"""

import os
import sys
import time
import warnings

import jax
import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax import clouds
from tpsn_jax._src import anneal

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import accuracy  # noqa: E402

IT = dict(n_iter=8)


def _err(reg, case, scale=1.0):
    return accuracy.rmse_pct(np.asarray(reg.transform(np.float32(case["x"] * scale))) / scale,
                             case)


class _Compiles:
    """Counts XLA backend compiles (jax.monitoring) while active."""

    count = 0
    _installed = False

    def __enter__(self):
        if not _Compiles._installed:
            jax.monitoring.register_event_duration_secs_listener(_Compiles._listen)
            _Compiles._installed = True
        self.start = _Compiles.count
        return self

    @staticmethod
    def _listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            _Compiles.count += 1

    def __exit__(self, *exc):
        self.n = _Compiles.count - self.start
        return False


@pytest.mark.parametrize("family", ["towel", "contour"])
def test_metres_millimetres_and_an_offset_give_the_same_warp(family):
    case = accuracy.make_case(family, 60, 0.0, 0.0, seed=3)
    x, y = np.float32(case["x"]), np.float32(case["y"])
    off = np.float32(np.arange(x.shape[1]) + 5.0)
    reg_m = tj.register(x, y, **IT)
    reg_mm = tj.register(x * 1000 + off, y * 1000 + off, **IT)
    back = (np.asarray(reg_mm.transform(x * 1000 + off)) - off) / 1000
    np.testing.assert_allclose(back, reg_m.transform(x), atol=2e-5 * case["diag"])
    # and the warp did something: well below the unregistered error
    assert _err(reg_m, case) < 0.3 * accuracy.rmse_pct(case["x"], case)


def test_millimetre_towel_is_registered_and_lfd_units_warn():
    case = accuracy.make_case("towel", 80, 0.0, 0.0, seed=4, units="mm")
    x, y = np.float32(case["x"]), np.float32(case["y"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the default path raises no warning
        reg = tj.register(x, y, **IT)
    assert _err(reg, case) < 1.0  # % of the diagonal (unregistered: ~7 %)
    with pytest.warns(UserWarning) as record:
        tj.register(x, y, method="tps-rpm-bij", normalize=False, **IT)
    text = " ".join(str(r.message) for r in record)
    assert "metre-scale" in text and "were matched" in text  # the lfd units: no correspondence


def test_degenerate_and_mismatched_extents_are_reported():
    x = np.random.default_rng(0).uniform(size=(20, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="all one point"):
        tj.register(np.zeros((10, 3), np.float32), np.zeros((12, 3), np.float32))
    with pytest.warns(UserWarning, match="same units"):
        tj.register(x, x * 1000, n_iter=2)


def test_default_register_beats_lfd_defaults_on_hard_clouds():
    # 10 % outliers + 10 % occlusion, the hard setting, on a test-set shape
    for family in ("patch", "contour"):
        case = accuracy.make_case(family, 100, 0.1, 0.1, seed=5)
        x, y = np.float32(case["x"]), np.float32(case["y"])
        ours = _err(tj.register(x, y), case)
        lfd = accuracy.rmse_pct(np.asarray(tj.tps_rpm_bij(x, y).warp(x)), case)
        assert ours < 0.7 * lfd, (family, ours, lfd)


def test_padded_registration_equals_the_exact_size_one():
    case = accuracy.make_case("rope", 70, 0.1, 0.1, seed=6)
    x, y = np.float32(case["x"]), np.float32(case["y"])
    padded = tj.register(x, y, **IT)
    exact = tj.register(x, y, pad=False, **IT)
    assert padded.warp.ctrl_nd.shape[0] == 72  # the source's bucket (clouds.bucket_size: 96)
    assert padded.correspondence.shape == exact.correspondence.shape == (70, len(y))
    np.testing.assert_allclose(padded.transform(x), exact.transform(x), atol=2e-5 * case["diag"])
    np.testing.assert_allclose(padded.correspondence, exact.correspondence, atol=1e-4)


def test_per_iteration_prior_equal_to_the_constant_is_bit_identical():
    x = np.random.default_rng(1).uniform(size=(20, 3)).astype(np.float32)
    y = (x[:17] * 1.1).astype(np.float32)
    res = tj.tps_rpm_bij(x, y, n_iter=5)
    x_nd, y_md, xm, ym, params, counts = anneal.validate_rpm_args(
        x, y, None, None, 5, 1, 0.1, 1e-4, 0.01, 1e-4, None, 0.1, 1e-2, 10)
    core = jax.jit(anneal.tps_rpm_core, static_argnames=("n_iter", "em_iter", "sinkhorn_iters",
                                                         "bidirectional"))
    alt = core(x_nd, y_md, xm, ym, params, None, bidirectional=True,
               prior_t=np.full(5, 0.1, np.float32), **counts)
    np.testing.assert_array_equal(alt.f.w_nd, res.warp.w_nd)  # alt: the core's internal result
    np.testing.assert_array_equal(alt.corr, res.correspondence)


def _stream(sizes, source_n=80, n_iter=2):
    rng = np.random.default_rng(7)
    x = rng.uniform(size=(source_n, 3)).astype(np.float32)
    # once per process, not per size: the scalar conversions of the eager checks
    tj.register(x, x[:20] * 1.01, n_iter=n_iter, sinkhorn_iters=3)
    per_call = []
    for m in sizes:
        y = (rng.uniform(size=(m, 3)) * [1.05, 0.95, 1.0]).astype(np.float32)
        with _Compiles() as c:
            jax.block_until_ready(tj.register(x, y, n_iter=n_iter, sinkhorn_iters=3).warp.w_nd)
        per_call.append((clouds.bucket_size(int(m)), c.n))
    return per_call


def _check_once_per_bucket(per_call):
    seen = set()
    for bucket, n in per_call:
        assert n <= (0 if bucket in seen else 1), per_call
        seen.add(bucket)


def test_new_sizes_within_a_bucket_never_recompile():
    sizes = np.random.default_rng(8).integers(50, 129, 20)  # buckets 64, 96, 128
    _check_once_per_bucket(_stream(sizes))


@pytest.mark.slow
def test_a_stream_of_50_to_1000_points_compiles_once_per_bucket_and_runs_near_exact_speed():
    sizes = np.random.default_rng(9).integers(50, 1001, 20)
    _check_once_per_bucket(_stream(sizes, source_n=300))
    rng = np.random.default_rng(10)
    x = rng.uniform(size=(300, 3)).astype(np.float32)
    y = (rng.uniform(size=(700, 3)) * 1.05).astype(np.float32)

    def timed(**kw):  # the process's CPU time: a fairer measure on a shared machine
        t0 = time.process_time()
        jax.block_until_ready(tj.register(x, y, **kw).warp.w_nd)
        return time.process_time() - t0

    timed(), timed(pad=False)  # compile both
    padded, exact = [], []
    for _ in range(5):  # alternating pairs: a burst of load hits both
        padded.append(timed())
        exact.append(timed(pad=False))
    # source 300 -> 320 (clouds.source_bucket_size), target 700 -> 768 (clouds.bucket_size)
    assert min(padded) < 1.5 * min(exact), (padded, exact)


@pytest.mark.parametrize("units", [1.0, 1000.0])  # metres and millimetres
def test_default_register_is_the_identity_on_itself_and_recovers_a_rigid_motion(units):
    x = tj.datasets.rope_on_table(n_rope=40, n_table=25, seed=0).astype(np.float32) * units
    diag = float(np.linalg.norm(x.max(0) - x.min(0)))
    same = tj.register(x, x)
    assert np.abs(np.asarray(same.transform(x)) - x).max() < 2e-3 * diag
    det = np.linalg.det(np.asarray(same.jacobian(x), np.float64))
    assert det.min() > 0.8 and det.max() < 1.2  # no fold, no shrink
    angle = np.deg2rad(20.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0],
                    [0.0, 0.0, 1.0]], np.float32)
    y = (x - x.mean(0)) @ rot.T + x.mean(0) + np.float32([0.05, -0.03, 0.02]) * units
    moved = tj.register(x, y)
    assert np.abs(np.asarray(moved.transform(x)) - y).max() < 5e-3 * diag
    jac = np.asarray(moved.jacobian(x), np.float64)
    assert np.abs(jac - rot).max() < 0.1 and np.linalg.det(jac).min() > 0.8


def _rotation(d, seed):
    """A proper rotation from the QR of a seeded Gaussian matrix (float64)."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(d, d)))
    q = q * np.sign(np.diag(r))[None, :]
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@pytest.mark.parametrize("d", [2, 3])
def test_weighted_rigid_fit_is_the_float64_kabsch_solution(d):
    rng = np.random.default_rng(d)
    x = rng.normal(size=(40, d))
    rot, trans = _rotation(d, 10 + d), rng.normal(size=d)
    targ = x @ rot.T + trans + 0.01 * rng.normal(size=(40, d))
    wt = rng.uniform(0.1, 1.0, 40)
    wt[:5] = 0.0  # points without a match carry no weight
    # reference: weighted centroids and the SVD of the weighted cross-covariance (Kabsch)
    mx, mt = wt @ x / wt.sum(), wt @ targ / wt.sum()
    u, _, vt = np.linalg.svd(((x - mx) * wt[:, None]).T @ (targ - mt))
    fix = np.ones(d)
    fix[-1] = np.sign(np.linalg.det(u @ vt))
    ref_rot = (vt.T * fix) @ u.T
    got_rot, got_t = anneal.weighted_rigid_fit(np.float32(x), np.float32(targ), np.float32(wt))
    np.testing.assert_allclose(got_rot, ref_rot, atol=1e-5)
    np.testing.assert_allclose(got_t, mt - ref_rot @ mx, atol=1e-5)
    assert abs(np.linalg.det(np.asarray(got_rot, np.float64)) - 1.0) < 1e-5
    # a reflected target still gives a rotation (det +1), never the mirror
    mirror = targ * np.r_[np.ones(d - 1), -1.0]
    r2, _ = anneal.weighted_rigid_fit(np.float32(x), np.float32(mirror), np.float32(wt))
    assert abs(np.linalg.det(np.asarray(r2, np.float64)) - 1.0) < 1e-5


@pytest.mark.parametrize("d", [2, 3])
def test_composing_the_rigid_stage_into_the_spline_is_exact(d):
    from tpsn_jax._src import tps

    rng = np.random.default_rng(20 + d)
    x = rng.uniform(-0.5, 0.5, (30, d))
    rot, trans = _rotation(d, 30 + d), rng.normal(size=d) * 0.1
    xr = x @ rot.T + trans
    w = rng.normal(size=(30, d)) * 0.1
    w -= w.mean(0)  # any weights: the identity does not need the side conditions
    aff = rng.normal(size=(d + 1, d))
    f = tps.ThinPlateSpline(np.float32(xr), np.float32(w), np.float32(aff))
    g = tps.ThinPlateSpline(np.float32(xr), np.float32(w), np.float32(aff))  # any spline
    p = rng.uniform(-0.6, 0.6, (50, d))
    composed = anneal.compose_rigid(f, np.float32(x), np.float32(rot), np.float32(trans))
    np.testing.assert_allclose(composed(np.float32(p)), f(np.float32(p @ rot.T + trans)),
                               atol=2e-5)
    np.testing.assert_array_equal(composed.ctrl_nd, np.float32(x))
    inv = anneal.post_rigid_inverse(g, np.float32(rot), np.float32(trans))
    np.testing.assert_allclose(inv(np.float32(p)), (np.asarray(g(np.float32(p)), np.float64)
                                                    - trans) @ rot, atol=2e-5)


def test_rigid_anneal_recovers_a_rigid_motion_under_outliers_and_occlusion():
    case = accuracy.make_case("towel", 150, 0.0, 0.0, seed=4)  # a 0.5 x 0.35 m sheet
    x = np.float32(case["x"])
    c, s = np.cos(0.5), np.sin(0.5)  # 29 degrees about the vertical
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    y = x[20:] @ rot.T + np.float32([0.03, -0.02, 0.01])  # 20 points occluded
    rng = np.random.default_rng(6)
    y = np.float32(np.concatenate([y, rng.uniform(y.min(0), y.max(0), (15, 3))]))  # outliers
    xm, ym = np.ones(len(x), bool), np.ones(len(y), bool)
    side = float(np.max(np.concatenate([x, y]).max(0) - np.concatenate([x, y]).min(0)))
    temps = np.float32(np.geomspace(0.1, 1e-4, 20) * side ** 2)  # unit-box temperatures
    got_rot, got_t = anneal.rigid_anneal(x, y, xm, ym, temps, np.float32(1e-4), np.float32(1.0),
                                         sinkhorn_iters=10)
    np.testing.assert_allclose(got_rot, rot, atol=0.02)
    np.testing.assert_allclose(got_t, [0.03, -0.02, 0.01], atol=0.01 * case["diag"])


def test_source_buckets_are_finer_than_the_target_buckets():
    from tpsn_jax._src.clouds import source_bucket_size

    sizes = np.arange(1, 3000)
    src = np.array([source_bucket_size(int(n)) for n in sizes])
    assert np.all(src >= sizes) and np.all(np.diff(src) >= 0)
    assert np.all(src % 8 == 0) and (src / sizes)[sizes >= 64].max() <= 1.125
    assert len(set(src[(sizes >= 50) & (sizes <= 1000)])) <= 34  # 8 per octave
    case = accuracy.make_case("rope", 70, 0.1, 0.1, seed=6)
    reg = tj.register(np.float32(case["x"]), np.float32(case["y"]), **IT)
    assert reg.warp.ctrl_nd.shape[0] == source_bucket_size(70) == 72


def test_mixture_log_likelihood_matches_float64_numpy_and_ignores_padding():
    rng = np.random.default_rng(12)
    fx, y = rng.normal(size=(12, 3)), rng.normal(size=(9, 3))
    xm, ym = np.arange(12) < 10, np.arange(9) < 7  # padded rows and columns
    temp, prior = 0.3, 1e-3
    d2 = np.sum((fx[:10, None] - y[None, :7]) ** 2, axis=-1)
    ref = np.sum(np.log(prior + np.exp(-d2 / (2 * temp)).sum(axis=0)))
    got = anneal.mixture_log_likelihood(np.float32(fx), np.float32(y), xm, ym, np.float32(temp),
                                        np.float32(prior))
    np.testing.assert_allclose(float(got), ref, rtol=1e-5)


def _source(family, n, seed):
    rng = np.random.default_rng(seed * 7919 + accuracy.FAMILIES.index(family))
    return accuracy.sample_shape(family, accuracy.shape_params(family, seed), n, rng)


@pytest.mark.parametrize("family", accuracy.FAMILIES)
def test_barr_warp_is_smooth_invertible_on_the_cloud_and_seed_deterministic(family):
    for seed in (0, 1):
        x = _source(family, 80, seed)
        d = x.shape[1]
        warp = accuracy.BarrWarp(x, seed)

        def jacobian(fn, h):  # central differences, float64
            return np.stack([(fn(x + h * e) - fn(x - h * e)) / (2 * h) for e in np.eye(d)], -1)

        jac = jacobian(warp, 1e-5)
        det = np.linalg.det(jac)
        assert det.min() > 0.1, (family, seed, det.min())  # no fold on the cloud
        # smooth: the difference quotients converge (O(h^2)), no kink between the steps
        np.testing.assert_allclose(jacobian(warp, 1e-3), jac, atol=1e-5)
        # the rigid part is a rotation: det(J) is the non-rigid map's
        np.testing.assert_allclose(np.linalg.det(jacobian(warp.deform, 1e-5)), det, rtol=1e-6)
        # the amplitude rule: RMS non-rigid displacement 4-6 % of the source's diagonal
        rms = np.sqrt(np.mean(np.sum(warp.nonrigid(x) ** 2, axis=1))) / accuracy.diagonal(x)
        assert 0.04 - 1e-9 <= rms <= 0.06 + 1e-9
        # the same rigid motion as the first family of the seed
        gauss = accuracy.Warp(x, seed)
        np.testing.assert_array_equal(warp.rot, gauss.rot)
        np.testing.assert_array_equal(warp.t, gauss.t)
        # deterministic in the seed, different across seeds
        np.testing.assert_array_equal(accuracy.BarrWarp(x, seed)(x), warp(x))
        assert np.abs(accuracy.BarrWarp(x, seed + 1)(x) - warp(x)).max() > 1e-3
        if d == 2:
            assert warp.twist == 0.0


def test_barr_bend_alone_maps_the_axis_onto_a_circular_arc():
    # an independent check of the bend: with no taper and twist, axis points s a go to the
    # circle of radius L / B about c + (L / B) b, at the arc angle B s / L (arc length kept)
    x = _source("towel", 60, 0)
    warp = accuracy.BarrWarp(x, 0)
    a, b = warp.frame[0], warp.frame[1]
    s = np.linspace(-0.2, 0.2, 9)
    radius = warp.length / warp.bend
    got = warp._deform(warp.c + s[:, None] * a, (warp.bend, 0.0, 0.0)) - warp.c
    centre = radius * b
    np.testing.assert_allclose(np.linalg.norm(got - centre, axis=1), abs(radius), rtol=1e-12)
    ang = np.arctan2((got - centre) @ a / radius, -(got - centre) @ b / radius)
    np.testing.assert_allclose(ang, s / radius, atol=1e-12)


def test_the_gauss_family_is_unchanged_and_barr_cases_share_everything_but_the_warp():
    g = accuracy.make_case("patch", 90, 0.1, 0.1, seed=2)
    b = accuracy.make_case("patch", 90, 0.1, 0.1, seed=2, warp="barr")
    np.testing.assert_array_equal(g["x"], b["x"])
    assert g["y"].shape == b["y"].shape and not np.allclose(g["truth"], b["truth"])
    ref = accuracy.Warp(g["x"], 2)
    bumps = sum(np.exp(-np.sum((g["x"] - c) ** 2, axis=1) / (2 * ref.width ** 2))[:, None] * v
                for c, v in ref.bumps)
    np.testing.assert_allclose(ref(g["x"]), (g["x"] - ref.c) @ ref.rot.T + ref.c + ref.t + bumps,
                               atol=1e-15)
    np.testing.assert_array_equal(ref(g["x"]), g["truth"])


def test_tied_final_bend_follows_the_density_tied_last_temperature():
    """``tied_bend_final`` against a float64 NumPy reference of the unit box, the median
    nearest-neighbour spacing and ``bend_init * T_final / T_init`` (rtol 1e-4, float32
    distances); padding does not change it; the cap gives ``bend_init / temp_ratio``."""
    setting = dict(accuracy.V5_BASE)

    def ref(x, y):
        pts = np.concatenate([x, y]).astype(float)
        lo, hi = pts.min(0), pts.max(0)
        c, s = 0.5 * (lo + hi), np.max(hi - lo)
        h = 0.0
        for p in ((x - c) / s, (y - c) / s):
            d2 = np.sum((p[:, None] - p[None]) ** 2, axis=-1) + np.diag(np.full(len(p), np.inf))
            h = max(h, np.sqrt(np.median(d2.min(1))))
        t_final = max(setting["temp_spacing"] * h * h, setting["temp_init"] / setting["temp_ratio"])
        return setting["bend_init"] * t_final / max(setting["temp_init"], t_final)

    case = accuracy.build(("towel", "clean", 60, 100, "m"), "barr")  # sparse: above the cap
    x, y = case["x"].astype(np.float32), case["y"].astype(np.float32)
    got = accuracy.tied_bend_final(x, y, None, None, setting)
    np.testing.assert_allclose(got, ref(x, y), rtol=1e-4)
    assert got > setting["bend_init"] / setting["temp_ratio"] * 1.5
    px, py, mx, my = accuracy._padded(case)
    np.testing.assert_allclose(accuracy.tied_bend_final(px, py, mx, my, setting), got, rtol=1e-6)
    dense = accuracy.build(("contour", "clean", 400, 100, "m"), "barr")
    xd, yd = dense["x"].astype(np.float32), dense["y"].astype(np.float32)
    np.testing.assert_allclose(accuracy.tied_bend_final(xd, yd, None, None, setting),
                               setting["bend_init"] / setting["temp_ratio"], rtol=1e-5)


def test_barr_tuning_cases_are_invertible_and_keep_the_cells_of_tuning_set_v2():
    gauss, barr = accuracy.tune_specs("gauss"), accuracy.tune_specs("barr")
    assert gauss == accuracy.case_grid("tune2")
    assert [s[:3] for s in barr] == [s[:3] for s in gauss]
    moved = [s for s in barr if s[3] >= 102]
    assert len(moved) == 16 and all(s[3] >= 100 for s in barr)
    for spec in moved[:2] + [barr[-1]]:
        accuracy.build(spec, "barr")  # raises if not safely invertible
