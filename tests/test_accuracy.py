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
        lfd = accuracy.rmse_pct(np.asarray(tj.tps_rpm_bij(x, y).f(x)), case)
        assert ours < 0.7 * lfd, (family, ours, lfd)


def test_padded_registration_equals_the_exact_size_one():
    case = accuracy.make_case("rope", 70, 0.1, 0.1, seed=6)
    x, y = np.float32(case["x"]), np.float32(case["y"])
    padded = tj.register(x, y, **IT)
    exact = tj.register(x, y, pad=False, **IT)
    assert padded.warp.ctrl_nd.shape[0] == clouds.bucket_size(70)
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
    np.testing.assert_array_equal(alt.f.w_nd, res.f.w_nd)
    np.testing.assert_array_equal(alt.corr, res.corr)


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

    def best(**kw):
        jax.block_until_ready(tj.register(x, y, **kw).warp.w_nd)  # warm
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(tj.register(x, y, **kw).warp.w_nd)
            times.append(time.perf_counter() - t0)
        return min(times)

    assert best() < 1.5 * best(pad=False)


@pytest.mark.parametrize("units", [1.0, 1000.0])  # metres and millimetres
def test_default_register_is_the_identity_on_itself_and_recovers_a_rigid_motion(units):
    from tpsn_jax._src import synthetic

    x = synthetic.rope_on_table(n_rope=40, n_table=25, seed=0).astype(np.float32) * units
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
