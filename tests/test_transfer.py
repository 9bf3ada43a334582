import jax
import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax._src import synthetic

KP0, KV0 = np.eye(3) * 300.0, np.eye(3) * 30.0
CONFIG = tj.TransferConfig(n_iter=8)


@pytest.fixture(scope="module")
def demos():
    d = synthetic.demo_set(n_demos=3, t_len=120, dt=0.05, n_points=60, seed=2)
    return {k: (v.astype(np.float32) if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def _run(d, **kw):
    return tj.transfer_demos(d["clouds"], d["poses"], d["forces"], d["test_cloud"], dt=d["dt"],
                             kp0=KP0, kv0=KV0, config=CONFIG, **kw)


def test_pipeline_outputs(demos):
    res = _run(demos)
    k, t = demos["poses"].shape[:2]
    assert res.aligned_poses.shape == (k, t, 4, 4) and res.mean_poses.shape == (t, 4, 4)
    assert int(res.reference) == int(np.argmin(np.asarray(res.registration_cost)))
    assert float(res.dtw_cost[int(res.reference)]) == 0.0
    np.testing.assert_array_equal(res.alignment[int(res.reference)], np.arange(t))
    rot = np.asarray(res.mean_poses[:, :3, :3])
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.tile(np.eye(3), (t, 1, 1)), atol=1e-5)
    for gain in (res.impedance.kp, res.impedance.kv):
        g = np.asarray(gain, np.float64)
        assert np.all(np.isfinite(g)) and np.all(np.linalg.eigvalsh(g) >= -1e-3)
    assert np.all(np.diff(np.asarray(res.alignment), axis=1) >= 0)  # monotone time warps


def test_batched_pipeline_equals_the_stages_run_one_by_one(demos):
    with jax.enable_x64(True):  # float64, so that rounding is not amplified by the annealing
        d = {k: (v.astype(np.float64) if isinstance(v, np.ndarray) else v) for k, v in demos.items()}
        res = _run(d)
        for k in range(d["poses"].shape[0]):
            reg = tj.tps_rpm_bij(d["clouds"][k], d["test_cloud"], n_iter=8)
            np.testing.assert_allclose(res.registration_cost[k], reg.total_cost, rtol=1e-9)
            warped = tj.warp_poses(reg.warp, d["poses"][k])
            np.testing.assert_allclose(res.warped_poses[k], warped, atol=1e-9)
            forces = tj.warp_vectors(reg.warp, d["poses"][k][:, :3, 3], d["forces"][k])
            np.testing.assert_allclose(res.aligned_forces[k], np.asarray(forces)[res.alignment[k]],
                                       atol=1e-8)


def test_identical_demos_align_trivially(demos):
    # float64: in float32 the batch elements may differ by rounding (~2e-5 m), which the DTW
    # cost (sums of norms, velocities divided by dt) adds up to ~1e-2
    with jax.enable_x64(True):
        same = {key: (np.repeat(v[:1], 3, axis=0).astype(np.float64)
                      if key in ("clouds", "poses", "forces") else v) for key, v in demos.items()}
        same["test_cloud"] = same["test_cloud"].astype(np.float64)
        res = _run(same)
    t = same["poses"].shape[1]
    np.testing.assert_array_equal(np.asarray(res.alignment), np.tile(np.arange(t), (3, 1)))
    np.testing.assert_allclose(res.dtw_cost, 0.0, atol=1e-6)
    np.testing.assert_allclose(res.mean_poses, res.warped_poses[0], atol=1e-5)
    np.testing.assert_allclose(res.mean_forces, res.aligned_forces[0], atol=1e-5)


def test_bad_input(demos):
    with pytest.raises(ValueError, match="demo_poses"):
        tj.transfer_demos(demos["clouds"], demos["poses"][:2], demos["forces"], demos["test_cloud"],
                          dt=0.05, kp0=KP0, kv0=KV0)
    with pytest.raises(ValueError, match="demo_forces"):
        tj.transfer_demos(demos["clouds"], demos["poses"], demos["forces"][:, :5],
                          demos["test_cloud"], dt=0.05, kp0=KP0, kv0=KV0)
    with pytest.raises(ValueError, match="dt"):
        tj.transfer_demos(demos["clouds"], demos["poses"], demos["forces"], demos["test_cloud"],
                          dt=0.0, kp0=KP0, kv0=KV0)
