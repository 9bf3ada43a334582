"""Large clouds: farthest-point subsets registered, the full clouds warped."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax._src import synthetic


def _fps_loop(points, count):
    """Independent reference: recompute every distance to the chosen set each step."""
    chosen = [0]
    for _ in range(count - 1):
        best, best_d = None, -1.0
        for i, p in enumerate(points):
            d = min(float(np.sum((p - points[j]) ** 2)) for j in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return np.array(chosen)


def test_farthest_point_indices_match_a_plain_loop():
    pts = np.random.default_rng(0).uniform(size=(60, 3))
    np.testing.assert_array_equal(tj.farthest_point_indices(pts, 12), _fps_loop(pts, 12))
    idx = tj.farthest_point_indices(pts, 100)
    assert sorted(idx.tolist()) == list(range(60))  # all points when count >= n


def test_subsampled_registration_warps_the_full_cloud_close_to_the_truth():
    rng = np.random.default_rng(1)
    x = rng.uniform(0.0, 0.3, size=(600, 3)) + [0.5, -0.15, 0.7]
    truth = synthetic.smooth_warp(x, seed=3)
    y = truth[rng.permutation(600)[:560]] + 0.001 * rng.normal(size=(560, 3))
    rmse = lambda w: np.sqrt(np.mean(np.sum((np.asarray(w) - truth) ** 2, axis=1)))
    with jax.enable_x64(True):
        raw = tj.tps_rpm_bij(x, y, max_points=120, n_iter=12, refine=0)
        xi, yi = np.asarray(raw.source_index), np.asarray(raw.target_index)
        assert len(xi) == 120 and len(yi) == 120
        assert raw.correspondence.shape == (120, 120)  # between the subsets
        # without the refit the result is exactly tps_rpm_bij of the subsets
        plain = tj.tps_rpm_bij(x[xi], y[yi], n_iter=12)
        np.testing.assert_allclose(raw.warp(jnp.asarray(x)), plain.warp(jnp.asarray(x)),
                                   atol=1e-12)
        np.testing.assert_allclose(raw.correspondence, plain.correspondence, atol=1e-12)
        sub = tj.tps_rpm_bij(x, y, max_points=120, n_iter=12, refine=3)  # 3 full-cloud refits
        warped = np.asarray(sub.warp(jnp.asarray(x)))
        np.testing.assert_array_equal(sub.warp.ctrl_nd, x[np.asarray(sub.source_index)])
    # measured: 38 mm before, 19 mm from the subsets alone, 1.8 mm after the refits
    # (the dense registration of all 600 points: 2.3 mm)
    assert np.all(np.isfinite(warped))
    assert rmse(warped) < 0.1 * rmse(x) and rmse(warped) < 0.5 * rmse(raw.warp(x))


def test_small_clouds_are_used_whole_and_bad_input_is_rejected():
    x = np.random.default_rng(2).uniform(size=(30, 3))
    y = x + 0.01
    sub = tj.tps_rpm_bij(x, y, max_points=50, n_iter=4)  # whole clouds: no refit
    xi, yi = np.asarray(sub.source_index), np.asarray(sub.target_index)
    np.testing.assert_allclose(sub.warp(x), tj.tps_rpm_bij(x[xi], y[yi], n_iter=4).warp(x),
                               atol=1e-6)
    assert sorted(xi.tolist()) == list(range(30))
    assert tj.tps_rpm_bij(x, y, n_iter=4).source_index is None  # no max_points: no subsets
    with pytest.raises(ValueError, match="max_points"):
        tj.tps_rpm_bij(x, y, max_points=3)
    # a padded cloud: the subsets are drawn from its valid points only
    padded = tj.tps_rpm_bij(tj.Cloud.create(x, mask=np.arange(30) < 20), y, max_points=10,
                            n_iter=4)
    whole = tj.tps_rpm_bij(x[:20], y, max_points=10, n_iter=4)
    np.testing.assert_array_equal(padded.source_index, whole.source_index)
    assert np.all(np.asarray(padded.source_index) < 20)
    np.testing.assert_allclose(padded.warp(x), whole.warp(x), rtol=1e-6, atol=1e-6)
    holes = np.arange(30) % 3 != 1  # a mask with holes: the indices address the caller's rows
    sparse = tj.tps_rpm_bij(tj.Cloud.create(x, mask=holes), y, max_points=10, n_iter=4)
    xi = np.asarray(sparse.source_index)
    assert len(xi) == 10 and holes[xi].all()
    np.testing.assert_array_equal(sparse.warp.ctrl_nd, x[xi].astype(sparse.warp.ctrl_nd.dtype))
    with pytest.raises(ValueError, match="source contains NaN"):
        tj.tps_rpm_bij(np.full((30, 3), np.nan), y, max_points=10)
    with pytest.raises(ValueError, match="refine"):
        tj.tps_rpm_bij(x, y, max_points=10, refine=-1)
    with pytest.raises(ValueError, match="count"):
        tj.farthest_point_indices(x, 0)
