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
        raw = tj.tps_rpm_bij_subsampled(x, y, max_points=120, n_iter=12, refine=0)
        assert len(raw.x_index) == 120 and len(raw.y_index) == 120
        # without the refit the result is exactly tps_rpm_bij of the subsets
        plain = tj.tps_rpm_bij(x[raw.x_index], y[raw.y_index], n_iter=12)
        np.testing.assert_allclose(raw.result.f(jnp.asarray(x)), plain.f(jnp.asarray(x)),
                                   atol=1e-12)
        sub = tj.tps_rpm_bij_subsampled(x, y, max_points=120, n_iter=12)  # 3 full-cloud refits
        warped = np.asarray(sub.result.f(jnp.asarray(x)))
        np.testing.assert_array_equal(sub.result.f.ctrl_nd, x[sub.x_index])  # subset centres
    # measured: 38 mm before, 19 mm from the subsets alone, 1.8 mm after the refits
    # (the dense registration of all 600 points: 2.3 mm)
    assert np.all(np.isfinite(warped))
    assert rmse(warped) < 0.1 * rmse(x) and rmse(warped) < 0.5 * rmse(raw.result.f(x))


def test_small_clouds_are_used_whole_and_bad_input_is_rejected():
    x = np.random.default_rng(2).uniform(size=(30, 3))
    y = x + 0.01
    sub = tj.tps_rpm_bij_subsampled(x, y, max_points=50, n_iter=4)  # whole clouds: no refit
    np.testing.assert_allclose(sub.result.f(x), tj.tps_rpm_bij(x[sub.x_index], y[sub.y_index],
                                                               n_iter=4).f(x), atol=1e-6)
    assert sorted(sub.x_index.tolist()) == list(range(30))
    with pytest.raises(ValueError, match="max_points"):
        tj.tps_rpm_bij_subsampled(x, y, max_points=3)
    with pytest.raises(TypeError, match="x_mask"):
        tj.tps_rpm_bij_subsampled(x, y, x_mask=np.ones(30, bool))
    with pytest.raises(ValueError, match="x contains NaN"):
        tj.tps_rpm_bij_subsampled(np.full((30, 3), np.nan), y)
    with pytest.raises(ValueError, match="refine"):
        tj.tps_rpm_bij_subsampled(x, y, refine=-1)
    with pytest.raises(ValueError, match="count"):
        tj.farthest_point_indices(x, 0)
